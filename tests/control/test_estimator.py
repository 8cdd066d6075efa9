import math

import numpy as np
import pytest

from control.estimator import DeadReckoning, move_world_kernel, odometry_kernel, quat_to_matrix, rot_z
from control.kinematics import HOME_Q, forward


def _quat(roll, pitch, yaw):
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array([sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
                     cr * cp * sy - sr * sp * cy, cr * cp * cy + sr * sp * sy])


def test_leg_odometry_recovers_the_body_position_from_fixed_feet():
    feet_body0 = forward(HOME_Q)
    pos0 = np.array([0.3, -0.1, 0.14])
    feet_world = pos0 + feet_body0
    est = DeadReckoning(feet_world.copy())
    stance = np.ones(4, dtype=bool)
    est.update(feet_body0, _quat(0, 0, 0), stance)
    assert np.allclose(est.pos, pos0, atol=1e-12)
    # the body moves and tilts; the feet stay where they are in the world
    R = quat_to_matrix(_quat(0.05, -0.08, 0.0))
    pos1 = pos0 + np.array([0.02, 0.01, -0.005])
    feet_body1 = (feet_world - pos1) @ R
    est.update(feet_body1, _quat(0.05, -0.08, 0.0), stance)
    assert np.allclose(est.pos, pos1, atol=1e-12)
    assert np.all(est.slip_m < 1e-12)
    # one foot slides 1 cm: the residual shows it
    feet_body2 = feet_body1.copy()
    feet_body2[2] += R.T @ np.array([0.01, 0.0, 0.0])
    est.update(feet_body2, _quat(0.05, -0.08, 0.0), stance)
    assert est.slip_m.max() > 0.005


def test_odometry_kernel_agrees_with_a_numpy_reference():
    rng = np.random.default_rng(7)
    for _ in range(50):
        R = quat_to_matrix(_quat(*rng.uniform(-0.2, 0.2, 3)))
        feet_body = forward(HOME_Q + rng.uniform(-0.2, 0.2, 12))
        q = HOME_Q + rng.uniform(-0.3, 0.3, 12)
        stance = rng.uniform(size=4) > 0.3
        stance[0] = True
        anchor = rng.normal(0, 0.1, (4, 3))
        shank0 = rng.uniform(-1, 1, (4, 2))
        r = 0.01
        fw, sh, pos, slip = anchor.copy(), np.zeros((4, 2)), np.zeros(3), np.zeros(4)
        odometry_kernel(feet_body, R, q, stance, anchor, shank0, r, fw, sh, pos, slip)
        # reference: roll the stance feet, then average foot − R · foot_body
        roll = math.atan2(R[2, 1], R[2, 2])
        pitch = math.asin(-R[2, 0])
        yaw = math.atan2(R[1, 0], R[0, 0])
        sh_ref = np.stack([roll + q[0::3], pitch + q[1::3] + q[2::3]], axis=1)
        d = r * np.stack([sh_ref[:, 1] - shank0[:, 1], -(sh_ref[:, 0] - shank0[:, 0])], axis=1)
        Rz = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
        fw_ref = anchor.copy()
        fw_ref[stance, :2] = anchor[stance, :2] + d[stance] @ Rz.T
        cand = fw_ref - feet_body @ R.T
        pos_ref = cand[stance].mean(axis=0)
        assert np.allclose(sh, sh_ref, atol=1e-12)
        assert np.allclose(fw, fw_ref, atol=1e-12)
        assert np.allclose(pos, pos_ref, atol=1e-12)
        assert np.allclose(slip[stance], np.linalg.norm(cand - pos_ref, axis=1)[stance], atol=1e-12)


def test_a_correction_blends_in_and_moves_the_footholds_with_it():
    feet_body = forward(HOME_Q)
    est = DeadReckoning(np.array([0.0, 0.0, 0.14]) + feet_body)
    stance = np.ones(4, dtype=bool)
    est.update(feet_body, _quat(0, 0, 0), stance, t_s=0.0)
    est.correct([0.02, -0.01, 0.0], 0.0, t_s=0.0, blend_s=0.2)
    est.update(feet_body, _quat(0, 0, 0), stance, t_s=0.1)
    assert np.allclose(est.pos[:2], [0.01, -0.005], atol=1e-9)      # half-way
    est.update(feet_body, _quat(0, 0, 0), stance, t_s=0.3)
    assert np.allclose(est.pos[:2], [0.02, -0.01], atol=1e-9)


def test_a_sliding_stance_foot_is_re_anchored_and_does_not_drag_the_estimate():
    feet_body0 = forward(HOME_Q)
    pos0 = np.array([0.3, -0.1, 0.14])
    feet_world = pos0 + feet_body0
    est = DeadReckoning(feet_world.copy())
    stance = np.ones(4, dtype=bool)
    est.update(feet_body0, _quat(0, 0, 0), stance)
    # the body stays put while the hind-left foot slides 3 cm backward and 1 cm down, in 1 mm steps
    slid = feet_world.copy()
    for k in range(1, 31):
        slid[2] = feet_world[2] + np.array([-0.001 * k, 0.0, -0.001 * k / 3])
        est.update(slid - pos0, _quat(0, 0, 0), stance)
    assert est.reanchors >= 4
    assert np.linalg.norm(est.pos - pos0) < 0.003        # the mean alone would be off 7.9 mm
    assert np.linalg.norm(est.feet_world[2] - slid[2]) < 0.006


def test_a_calibration_scales_progress_and_removes_the_heading_drift():
    feet_body0 = forward(HOME_Q)
    feet_world = np.array([0.0, 0.0, 0.14]) + feet_body0
    stance = np.ones(4, dtype=bool)
    est = DeadReckoning(feet_world.copy())
    est.update(feet_body0, _quat(0, 0, 0), stance, t_s=0.0)
    est.set_calibration(1.05, math.radians(0.5))
    # the body walks 10 cm in x in 20 updates over 2 s; the feet stay put in the true world
    for k in range(1, 21):
        pos = np.array([0.005 * k, 0.0, 0.14])
        est.update(feet_world - pos, _quat(0, 0, 0), stance, t_s=0.1 * k)
    yaw = math.atan2(est.R[1, 0], est.R[0, 0])
    assert math.degrees(yaw) == pytest.approx(-1.0, abs=1e-9)        # -0.5 deg/s for 2 s
    # progress 1.05 x 10 cm along the turning heading: the x advance stays ~10.5 cm
    assert np.linalg.norm(est.pos[:2]) == pytest.approx(0.105, abs=2e-4)
    assert est.pos[2] == pytest.approx(0.14, abs=1e-9)
    # the footholds moved with the estimate: a standing body stays where it is
    p = est.pos.copy()
    est.update(feet_world - np.array([0.1, 0.0, 0.14]), _quat(0, 0, 0), stance, t_s=2.1)
    assert np.allclose(est.pos, p, atol=1e-9)


def test_no_calibration_and_a_correction_are_not_progress():
    feet_body = forward(HOME_Q)
    est = DeadReckoning(np.array([0.0, 0.0, 0.14]) + feet_body)
    stance = np.ones(4, dtype=bool)
    est.update(feet_body, _quat(0, 0, 0), stance, t_s=0.0)
    est.set_calibration(1.2, 0.0)
    est.correct([0.02, -0.01, 0.0], 0.0, t_s=0.0, blend_s=0.2)
    for t in (0.1, 0.2, 0.3):
        est.update(feet_body, _quat(0, 0, 0), stance, t_s=t)
    # the correction's 2.2 cm are not scaled by 1.2
    assert np.allclose(est.pos[:2], [0.02, -0.01], atol=1e-9)


def test_move_world_kernel_agrees_with_a_numpy_reference():
    rng = np.random.default_rng(3)
    for _ in range(200):
        feet, anchor = rng.normal(0, 0.3, (4, 3)), rng.normal(0, 0.3, (4, 3))
        pos, shift = rng.normal(0, 0.5, 3), rng.normal(0, 1e-3, 3)
        dyaw = float(rng.normal(0, 0.05))
        R = quat_to_matrix(_quat(*rng.uniform(-0.3, 0.3, 3)))
        Rz = rot_z(dyaw)
        # reference: turn about the body position, then shift; the body moves with the world
        feet_ref = (feet - pos) @ Rz.T + pos + shift
        anchor_ref = (anchor - pos) @ Rz.T + pos + shift
        for move_body in (False, True):
            f, a, p, r = feet.copy(), anchor.copy(), pos.copy(), R.copy()
            move_world_kernel(f, a, p, shift, dyaw, r, move_body)
            assert np.allclose(f, feet_ref, atol=1e-14) and np.allclose(a, anchor_ref, atol=1e-14)
            assert np.allclose(p, pos + shift if move_body else pos, atol=1e-15)
            assert np.allclose(r, Rz @ R if move_body else R, atol=1e-15)
