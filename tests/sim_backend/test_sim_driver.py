"""The simulated servo behaves like LittleDog's on-board PD at the vendor's gains."""
import numpy as np
import pybullet as pb
import pytest

from control.kinematics import HOME_Q
from firmware_iface import JointCommand
from firmware_iface.messages import N_JOINTS
from firmware_iface.robot import BODY
from runtime.clock import SimClock
from sim_backend.driver import SimDriver
from sim_backend.terrain import flat_course
from sim_backend.world import SimWorld

KP = np.tile([7.5, 7.5, 6.7], 4)
KD = np.full(N_JOINTS, 0.32)


@pytest.fixture
def bench():
    """Robot on a stand (fixed base), feet in the air: the servo sees only its own links."""
    world = SimWorld(flat_course(0.01), fixed_base=True)
    world.reset_robot(HOME_Q, (0, 0, 0.4))
    driver = SimDriver(world).open()
    yield world, driver, SimClock(0.002, driver.advance)
    world.close()


def test_rotor_inertia_is_on_the_joint_axis(bench):
    world, _, _ = bench
    knee = world.joint_ids[2]
    inertia = pb.getDynamicsInfo(world.robot, knee, physicsClientId=world.client)[2]
    assert inertia[1] == pytest.approx(1e-7 * 126 ** 2, rel=0.05)   # reflected rotor dominates


def test_pd_step_response(bench):
    world, driver, clock = bench
    target = HOME_Q.copy()
    target[2::3] += np.where(target[2::3] < 0, 0.3, -0.3)    # 0.3 rad knee step on every leg
    cmd = JointCommand(q=target, kp=KP, kd=KD)
    q0 = driver.read().q[2::3]
    trace = []
    for k in range(1, 251):                                    # 0.5 s at 500 Hz
        driver.write(cmd)
        clock.sleep_until(k * 0.002)
        trace.append(driver.read().q[2::3])
    trace = np.array(trace)
    frac = (trace - q0) / (target[2::3] - q0)
    t90 = (np.argmax(frac >= 0.9, axis=0) + 1) * 0.002
    assert (t90 < 0.2).all(), t90
    assert frac.max() < 1.05                                   # < 5 % overshoot
    assert np.abs(trace[-1] - target[2::3]).max() < 0.01


def test_standing_hold_under_gravity():
    """Standing on flat ground with gravity-compensation feed-forward: joint error < 0.01 rad."""
    from runtime import config
    from runtime.commands.run import run_standup

    cfg = config.override(config.load(None), control__hold_s=1.0)
    s = run_standup(cfg)
    assert s["standup"]["stood"]
    assert s["standup"]["hold_joint_error_max_rad"] < 0.01
    assert abs(s["standup"]["hold_body_height_m"] - cfg.gait.body_height_m) < 0.01
    assert s["safety"]["mode"] == "run"
    assert s["driver"]["rejected_commands"] == 0


def test_lockstep_advances_exactly_one_period_per_tick(bench):
    world, driver, clock = bench
    for k in range(1, 101):
        clock.sleep_until(k * 0.002)
    assert world.steps == 200 and world.t == pytest.approx(0.2, abs=1e-12)


def test_imu_at_rest_reads_gravity():
    world = SimWorld(flat_course(0.01))
    try:
        from control.standup import REST_Q
        world.reset_robot(REST_Q, (0, 0, world.rest_height(REST_Q)))
        d = SimDriver(world).open()
        world.set_servo(REST_Q, np.zeros(12), KP, KD, np.zeros(12))
        for _ in range(50):
            d.advance(0.01)
        s = d.read()
        assert s.imu_accel[2] == pytest.approx(9.81, abs=0.3)
        assert s.foot_contact.all()
        assert s.foot_force[:, 2].sum() == pytest.approx(BODY.total_mass_kg * 9.81, rel=0.25)
    finally:
        world.close()


def _foot_contacts_per_link(w):
    """The per-foot query the world used before (one getContactPoints per foot link)."""
    force = np.zeros((4, 3))
    for i, link in enumerate(w.foot_links):
        for cp in pb.getContactPoints(w.robot, w.terrain_id, linkIndexA=link, physicsClientId=w.client):
            force[i] += cp[9] * np.asarray(cp[7])
            force[i] += cp[10] * np.asarray(cp[11]) + cp[12] * np.asarray(cp[13])
    return force[:, 2] > 0.05, force


def test_foot_contacts_from_one_query_equal_the_per_foot_queries_bit_for_bit():
    from sim_backend.terrain import build_course
    w = SimWorld(build_course("rocks", 2, 0.04, 0.01))
    try:
        w.reset_robot(HOME_Q, (0.0, 0.0, 0.2))
        w.set_servo(np.array(HOME_Q, float), np.zeros(N_JOINTS), np.full(N_JOINTS, 3.0),
                    np.full(N_JOINTS, 0.1), np.zeros(N_JOINTS))
        touching = 0
        for k in range(600):                      # a drop onto rocks, a bounce, a stand
            w.step(1)
            flags, force = w.foot_contacts()
            ref_flags, ref_force = _foot_contacts_per_link(w)
            assert np.array_equal(flags, ref_flags) and np.array_equal(force, ref_force), k
            touching += int(flags.sum())
        assert touching > 1000
    finally:
        w.close()


def _clip_torque_numpy(lim, tau):
    """JointLimits.clip_torque's rule in numpy arrays: the reference of the float version."""
    out = np.clip(tau, -lim.tau_max, lim.tau_max)
    sat = out != tau
    m = lim.hip_motor_tau_max
    r, p = out[0::3], out[1::3]
    a, b = 0.5 * (p + r), 0.5 * (p - r)
    ac, bc = np.clip(a, -m, m), np.clip(b, -m, m)
    hit = (ac != a) | (bc != b)
    if hit.any():
        out[0::3], out[1::3] = ac - bc, ac + bc
        sat[0::3] |= hit
        sat[1::3] |= hit
    return out, sat


def test_servo_motor_torques_equal_clip_torque_bit_for_bit(bench):
    """The servo's plain-float clip gives the numpy rule's torques and saturation flags
    exactly, also where a hip motor saturates and every roll and pitch is rebuilt."""
    world = bench[0]
    lim = world.limits
    assert lim.hip_motor_tau_max > 0.0
    rng = np.random.default_rng(3)
    kinds = {"none": 0, "joint": 0, "hip": 0}
    for k in range(3000):
        tau = rng.normal(0.0, 1.0, N_JOINTS) * rng.choice([0.05, 0.3, 1.0, 3.0])
        ref, ref_sat = _clip_torque_numpy(lim, tau)
        out, sat = lim.clip_torque_floats(tau.tolist())
        np.testing.assert_array_equal(np.array(out), ref)
        np.testing.assert_array_equal(np.array(sat), ref_sat)
        np.testing.assert_array_equal(lim.clip_torque(tau)[0], ref)
        clipped = np.clip(tau, -lim.tau_max, lim.tau_max)
        kinds["hip" if not np.array_equal(clipped, ref) else "joint" if ref_sat.any() else "none"] += 1
    assert min(kinds.values()) > 10, kinds


def test_sim_driver_arms_disarms_and_reports_through_the_base(bench):
    """The simulator has no arming step (armed from the open), but the base's disarm makes its
    servos limp and its readings carry DISARMED until arm(), as a hub's do."""
    from firmware_iface import Fault

    world, driver, clock = bench
    cmd = JointCommand(q=HOME_Q.copy(), kp=KP, kd=KD)
    driver.write(cmd)
    assert driver.armed and driver.read().faults == Fault.NONE
    assert np.array_equal(world.kp, KP)
    driver.disarm()
    driver.write(cmd)
    assert driver.read().faults == Fault.DISARMED
    assert np.all(world.kp == 0) and np.all(world.kd == 0) and np.all(world.tau_ff == 0)
    driver.arm()
    driver.write(cmd)
    assert driver.read().faults == Fault.NONE and np.array_equal(world.kd, KD)
    stats = driver.stats()
    assert list(stats) == ["health"] and stats["health"]["writes"] == 3
    assert stats["health"]["reads"] == 3 and stats["health"]["firmware_faults"] == 0
