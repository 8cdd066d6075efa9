import numpy as np
import pytest

from control.kinematics import (HOME_Q, com_body, com_feet_gain, fk_jac_kernel, forward,
                                geometry_array, ik_kernel, inverse, jacobian, leg_command_kernel,
                                stance_torques)
from firmware_iface.messages import JointLimits


def _workspace_samples(n=400, seed=0):
    rng = np.random.default_rng(seed)
    q = np.tile(HOME_Q, (n, 1))
    q[:, 0::3] += rng.uniform(-0.45, 0.45, (n, 4))     # hip roll
    q[:, 1::3] += rng.uniform(-0.7, 0.7, (n, 4))       # hip pitch
    q[:, 2::3] *= rng.uniform(0.45, 1.5, (n, 4))       # knee bend, same sense as home
    return q


def test_ik_round_trips_fk_across_the_workspace():
    worst = 0.0
    for q in _workspace_samples():
        feet = forward(q)
        q2, ok = inverse(feet)
        assert ok.all()
        worst = max(worst, float(np.abs(forward(q2) - feet).max()))
        assert np.allclose(q2, q, atol=1e-9)
    assert worst < 1e-12


def test_numba_kernels_agree_with_the_numpy_reference():
    g = geometry_array()
    feet, J = np.zeros((4, 3)), np.zeros((4, 3, 3))
    q2, ok = np.zeros(12), np.zeros(4, dtype=np.bool_)
    for q in _workspace_samples(100, seed=1):
        fk_jac_kernel(q, g, feet, J)
        assert np.allclose(feet, forward(q), atol=1e-14)
        assert np.allclose(J, jacobian(q), atol=1e-14)
        ik_kernel(feet, g, q2, ok)
        ref, ref_ok = inverse(feet)
        assert np.allclose(q2, ref, atol=1e-12) and (ok == ref_ok).all()


def test_jacobian_matches_finite_differences():
    q = _workspace_samples(1, seed=2)[0]
    J = jacobian(q)
    h = 1e-7
    for k in range(12):
        dq = np.zeros(12)
        dq[k] = h
        d = (forward(q + dq) - forward(q - dq)) / (2 * h)
        assert np.allclose(d[k // 3], J[k // 3, :, k % 3], atol=1e-7)


def test_leg_command_kernel_gives_ik_velocity_and_clamped_gravity_torque():
    lim = JointLimits.littledog()
    g = geometry_array()
    feet = forward(HOME_Q)
    vel = np.tile([0.05, 0.0, -0.02], (4, 1))
    force = np.tile([0.0, 0.0, 6.7], (4, 1))
    q, qd, tau = np.zeros(12), np.zeros(12), np.zeros(12)
    J, tmp, ok = np.zeros((4, 3, 3)), np.zeros((4, 3)), np.zeros(4, dtype=np.bool_)
    n = leg_command_kernel(feet, vel, force, g, lim.q_min, lim.q_max, lim.tau_max, lim.hip_motor_tau_max,
                           q, qd, tau, J, tmp, ok)
    assert n == 0 and ok.all()
    assert np.allclose(q, HOME_Q, atol=1e-12)
    assert np.allclose(np.einsum("lij,lj->li", jacobian(q), qd.reshape(4, 3)), vel, atol=1e-12)
    assert np.allclose(tau, stance_torques(q, force), atol=1e-12)
    # a force far beyond the motors is clamped to the torque limit and counted
    n = leg_command_kernel(feet, vel, force * 50, g, lim.q_min, lim.q_max, lim.tau_max,
                           lim.hip_motor_tau_max, q, qd, tau, J, tmp, ok)
    assert n > 0 and (np.abs(tau) <= lim.tau_max + 1e-12).all()
    # the hips' differential pair: each motor within its limit, and the kernel agrees with the
    # limits' own (numpy) clip of the unclamped torques
    m = lim.hip_motor_tau_max
    a, b = 0.5 * (tau[1::3] + tau[0::3]), 0.5 * (tau[1::3] - tau[0::3])
    assert (np.abs(a) <= m + 1e-12).all() and (np.abs(b) <= m + 1e-12).all()
    ref, sat = lim.clip_torque(stance_torques(q, force * 50))
    assert np.allclose(tau, ref, atol=1e-12) and sat.any()


def test_hip_pitch_draws_on_both_motors_when_roll_is_unloaded():
    lim = JointLimits.littledog()
    tau = np.zeros(12)
    tau[1], tau[3], tau[4], tau[2] = 1.3, 0.5, 1.2, 1.5       # FL pitch alone; FR roll + pitch
    out, sat = lim.clip_torque(tau)
    assert out[1] == 1.3 and not sat[:2].any()                  # both FL motors at 0.65
    assert out[2] == 1.0 and sat[2]                             # the knee has its own limit
    # FR: a = 0.85, b = 0.35 → a saturates at 0.7: roll 0.35, pitch 1.05
    assert np.allclose(out[3:5], [0.35, 1.05]) and sat[3] and sat[4]


def test_com_moves_with_the_body_less_the_trailing_legs():
    feet = forward(HOME_Q)
    d = np.array([0.01, 0.0, 0.0])
    moved = com_body(feet - d) + d      # body moved by d, feet fixed in the world
    gain = com_feet_gain()
    assert 0.0 < gain < 0.2
    assert np.allclose(moved - com_body(feet), d * (1 - gain), atol=1e-12)
