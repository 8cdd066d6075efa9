"""CAN: MIT-mode packing byte for byte, and CanDriver against the emulated actuator nodes on
python-can's virtual bus (socketcan vcan0 where the machine has it)."""
import os
import uuid

import numpy as np
import pytest

can = pytest.importorskip("can")

from firmware_iface import can_protocol as cp  # noqa: E402
from firmware_iface.can_driver import CanDriver  # noqa: E402
from firmware_iface.errors import DriverOpenError, DriverTimeout  # noqa: E402
from firmware_iface.messages import Fault, JointCommand, JointLimits  # noqa: E402
from runtime import app, config  # noqa: E402
from runtime.clock import SimClock  # noqa: E402

R = cp.MitRanges()
LIMITS = JointLimits.littledog()


# -- pure packing ---------------------------------------------------------------------------------
@pytest.mark.parametrize("values, hexbytes", [
    ((0.0, 0.0, 0.0, 0.0, 0.0), "8000800000000800"),
    ((1.0, -2.0, 7.5, 0.32, 0.25), "8a3d73326628f8ff"),
    ((-99, -99, -1, -1, -99), "0000000000000000"),          # clamped to the spans
    ((99, 99, 999, 99, 99), "fffffffffffffffb"),            # never reads as a mode frame
])
def test_mit_command_golden_bytes(values, hexbytes):
    assert cp.pack_command(*values, R).hex() == hexbytes


def test_mit_mode_frames_and_reply_golden_bytes():
    assert cp.ENTER_MOTOR_MODE.hex() == "fffffffffffffffc"
    assert cp.EXIT_MOTOR_MODE.hex() == "fffffffffffffffd"
    assert cp.SET_ZERO.hex() == "fffffffffffffffe"
    assert cp.pack_reply(3, 1.0, -2.0, 0.25, R).hex() == "038a3d7338ff"
    nid, p, v, t = cp.unpack_reply(bytes.fromhex("038a3d7338ff"), R)
    assert nid == 3 and abs(p - 1.0) < 4e-4 and abs(v + 2.0) < 0.01 and abs(t - 0.25) < 1e-3


def test_sensor_frames_golden_bytes():
    assert cp.pack_foot([1.0, -2.0, 6.5], True, 7).hex() == "640038ff8a020107"
    f, contact, counter = cp.unpack_foot(bytes.fromhex("640038ff8a020107"))
    assert np.allclose(f, [1.0, -2.0, 6.5]) and contact and counter == 7
    q, g, a = cp.pack_imu([0, 0, 0.70710678, 0.70710678], [0.1, -0.2, 0.3], [0, 0, 9.81])
    assert (q.hex(), g.hex(), a.hex()) == ("00000000825a825a", "640038ff2c01", "00000000d503")
    assert np.allclose(cp.unpack_quat(q), [0, 0, 0.7071, 0.7071], atol=1e-4)
    assert np.allclose(cp.unpack_vec3(a, cp.ACCEL_MS2), [0, 0, 9.81])


def test_mit_round_trip_within_one_quantum():
    rng = np.random.default_rng(0)
    spans = R.spans
    for _ in range(2000):
        vals = [rng.uniform(lo, hi) for lo, hi in spans]
        back = cp.unpack_command(cp.pack_command(*vals, R), R)
        for (lo, hi), bits, x, y in zip(spans, (16, 12, 12, 12, 12), vals, back):
            assert abs(x - y) <= 0.5 * (hi - lo) / ((1 << bits) - 1) + 1e-12


@pytest.mark.parametrize("bad", [b"", b"\x01" * 5, b"\x01" * 7])
def test_wrong_lengths_are_frame_errors(bad):
    with pytest.raises(cp.CanFrameError):
        cp.unpack_reply(bad, R)
    with pytest.raises(cp.CanFrameError):
        cp.unpack_command(bad, R)


def test_bad_id_configuration_is_refused():
    with pytest.raises(ValueError, match="distinct"):
        cp.CanIds(joint_ids=tuple(range(1, 13)), foot_ids=(1, 0x22, 0x23, 0x24)).check()
    with pytest.raises(ValueError, match="11-bit"):
        cp.CanIds(imu_id=0x7FF).check()
    with pytest.raises(config.ConfigError, match="can_"):
        app.can_ids(config.override(config.load(None), driver__can_imu_id=0x22))


# -- against the emulated nodes -------------------------------------------------------------------
class Nodes:
    """Emulated actuator nodes + sensors on a virtual bus, stepped in lockstep with the host."""

    def __init__(self, interface="virtual", channel=None):
        self.channel = channel or f"rockstep-{uuid.uuid4().hex[:8]}"
        cfg = config.load(None)
        bus = can.Bus(interface=interface, channel=self.channel, receive_own_messages=False)
        self.emu = app.build_emulator(cfg, serial=False, can_bus=bus)
        self.clock = SimClock(0.002, self.emu.advance)
        self.k = 0

    def tick(self, n=1):
        for _ in range(n):
            self.k += 1
            self.clock.sleep_until(self.k * 0.002)

    def close(self):
        self.emu.close()


@pytest.fixture
def nodes():
    n = Nodes()
    yield n
    n.close()


def hold(state, kp=2.0):
    return JointCommand(q=np.clip(state.q, LIMITS.q_min, LIMITS.q_max), kp=np.full(12, kp),
                        kd=np.full(12, 0.1))


def test_read_arm_command_and_sensors(nodes):
    with CanDriver("virtual", nodes.channel, clock=nodes.clock, read_timeout_s=0.01) as d:
        for _ in range(100):                  # let the resting robot settle onto its feet
            nodes.tick()
            s = d.read()
            d.write(hold(s))
        nodes.tick()
        s = d.read()
        truth_q, _ = nodes.emu.world.joint_state()
        assert np.abs(s.q - truth_q).max() < 1e-3          # 16-bit position over ±12.5 rad
        assert s.faults & Fault.DISARMED
        assert s.foot_contact.all() and s.foot_force[:, 2].sum() > 15       # resting on its feet
        assert abs(np.linalg.norm(s.imu_quat_xyzw) - 1) < 1e-6 and 9.0 < s.imu_accel[2] < 10.5
        assert nodes.emu.core.commands == 0   # disarmed: writes were harmless polls
        d.arm()
        nodes.tick()
        s = d.read()
        assert not s.faults and nodes.emu.core.armed.all()
        target = hold(s, kp=5.0)
        target.q[2::3] += np.where(target.q[2::3] < 0, 0.2, -0.2)     # unfold every knee 0.2 rad
        knee0 = s.q[2::3].copy()
        for _ in range(150):
            d.write(target)
            nodes.tick()
            s = d.read()
        assert nodes.emu.core.commands == 150       # 12 frames per cycle, one command
        assert np.allclose(nodes.emu.core.kp, 5.0, atol=0.02)
        assert np.abs(nodes.emu.core.q_d - target.q).max() < 4e-4          # one 16-bit quantum
        moved = (s.q[2::3] - knee0) * np.sign(target.q[2::3] - knee0)
        assert (moved > 0.03).all()           # the knees push against the body's weight
        assert s.t_s == pytest.approx(nodes.clock.now())
        assert d.bus_stats.error_frames == 0 and d.bus_stats.malformed == 0


def test_node_watchdog_latches_until_enter_motor_mode(nodes):
    d = CanDriver("virtual", nodes.channel, clock=nodes.clock, read_timeout_s=0.01).open()
    try:
        nodes.tick()
        d.arm()
        nodes.tick()
        s = d.read()
        for _ in range(10):
            d.write(hold(s))
            nodes.tick()
            s = d.read()
        core = nodes.emu.core
        nodes.tick(60)                          # 120 ms without a command frame
        assert len(core.trips) == 1 and not core.armed.any()
        trip = core.trips[0]
        assert trip["latency_s"] <= core.watchdog_s + nodes.emu.cycle_s + 1e-9
        assert np.all(nodes.emu.world.kp == 0) and np.allclose(nodes.emu.world.kd, 0.1)
        n = core.commands
        for _ in range(20):                     # commands keep coming: still latched
            d.write(hold(s))
            nodes.tick()
            s = d.read()
        assert core.commands == n + 20 and not core.armed.any() and core.faults & Fault.WATCHDOG
        d.arm()
        nodes.tick()
        d.read()
        assert core.armed.all() and not core.faults
    finally:
        d.close()


def test_bus_errors_are_counted_and_surfaced(nodes):
    with CanDriver("virtual", nodes.channel, clock=nodes.clock, read_timeout_s=0.01) as d:
        noise = can.Bus(interface="virtual", channel=nodes.channel)
        try:
            nodes.tick()
            s0 = d.read()
            assert not s0.faults & Fault.COMMS
            noise.send(can.Message(arbitration_id=0, is_error_frame=True, data=b""))
            noise.send(can.Message(arbitration_id=0, data=b"\x01\x02\x03", is_extended_id=False))
            noise.send(can.Message(arbitration_id=0x21, data=b"\x01", is_extended_id=False))
            noise.send(can.Message(arbitration_id=0x555, data=b"\x00", is_extended_id=False))
            d.write(hold(s0))
            nodes.tick()
            s = d.read()
            st = d.bus_stats
            assert st.error_frames == 1 and st.malformed == 2 and st.unexpected == 1
            assert s.faults & Fault.COMMS
            d.write(hold(s))
            nodes.tick()
            assert not d.read().faults & Fault.COMMS       # surfaced once, still counted
        finally:
            noise.shutdown()


def test_silent_nodes_time_out_instead_of_returning_stale_joints(nodes):
    with CanDriver("virtual", nodes.channel, clock=nodes.clock, read_timeout_s=0.005) as d:
        nodes.emu.can.silent = True
        nodes.tick()
        with pytest.raises(DriverTimeout):
            d.read()
        assert d.bus_stats.missing_replies == 12 and d.health.read_timeouts == 1


def test_missing_backend_breaks_only_this_driver():
    with pytest.raises(DriverOpenError, match="cannot open CAN"):
        CanDriver("socketcan", "rockstep-no-such-if").open()


@pytest.mark.skipif(not os.path.exists("/sys/class/net/vcan0"), reason="no vcan0 on this machine")
def test_socketcan_vcan0_round_trip():
    n = Nodes(interface="socketcan", channel="vcan0")
    try:
        with CanDriver("socketcan", "vcan0", clock=n.clock, read_timeout_s=0.05) as d:
            n.tick()
            s = d.read()
            d.arm()
            n.tick()
            s = d.read()
            d.write(hold(s))
            n.tick()
            assert not d.read().faults and n.emu.core.commands == 1
    finally:
        n.close()


def test_failed_send_is_a_disconnect_and_the_bus_reopens_disarmed(nodes):
    from firmware_iface.errors import DriverDisconnected

    d = CanDriver("virtual", nodes.channel, clock=nodes.clock, read_timeout_s=0.01,
                  reconnect_s=0.0).open()
    try:
        nodes.tick()
        d.arm()
        nodes.tick()
        s = d.read()
        d._bus.shutdown()                       # the interface went away under the driver
        with pytest.raises(DriverDisconnected):
            d.write(hold(s))
        assert d.bus_stats.send_errors == 1 and not d.armed
        with pytest.raises(DriverTimeout):
            d.read()                            # reopens the bus; the nodes answer next cycle
        nodes.tick()
        s = d.read()                            # readings again, but disarmed
        assert d.bus_stats.reopens == 1 and s.faults & Fault.DISARMED and s.faults & Fault.COMMS
        n = nodes.emu.core.commands
        d.write(hold(s))                        # a poll with exit-motor-mode, not a command
        nodes.tick()
        assert nodes.emu.core.commands == n and not nodes.emu.core.armed.any()
    finally:
        d.close()


def test_real_time_nodes_in_a_thread():
    """The emulator's real-time loop serving CAN, the driver on the wall clock."""
    import threading

    from runtime.clock import WallClock

    channel = f"rt-{uuid.uuid4().hex[:8]}"
    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    emu = app.build_emulator(config.load(None), serial=False, can_bus=bus)
    t = threading.Thread(target=emu.run, daemon=True)
    t.start()
    clock = WallClock(0.0)
    try:
        with CanDriver("virtual", channel, clock=clock, read_timeout_s=0.05) as d:
            d.read()
            d.arm()
            ok = 0
            for k in range(100):
                clock.sleep_until(clock.now() + 0.004)
                try:
                    s = d.read()
                except DriverTimeout:
                    continue
                d.write(hold(s))
                ok += 1
            assert ok > 90 and emu.core.armed.all() and emu.core.commands > 80
            assert s.t_s == pytest.approx(clock.now(), abs=0.05)
    finally:
        emu.stop()
        t.join(5)
        emu.close()


def _silence(nodes, arb_ids):
    """Fault injection on the emulated bus: frames on these ids are no longer sent."""
    send = nodes.emu.can._send

    def filtered(arb_id, data):
        if arb_id not in arb_ids:
            send(arb_id, data)
    nodes.emu.can._send = filtered


def _roll_run(nodes, silence_imu: bool):
    """The host holds the resting robot; at 0.1 s the body starts to roll, to 90° over 0.1 s,
    with the IMU silenced at the same moment or not. Per tick: (t, stale, mode)."""
    from runtime.loop import ControlLoop
    from runtime.safety import Supervisor

    d = CanDriver("virtual", nodes.channel, clock=nodes.clock, read_timeout_s=0.01,
                  imu_stale_s=0.03, foot_stale_s=0.03).open()
    nodes.tick()
    d.arm()
    nodes.tick()
    q0 = d.read().q
    d.write(hold(JointCommand(q=q0)))          # every node answers it: the first tick reads

    class Hold:
        done = False

        def step(self, state, t_s):
            return hold(state)

    sup = Supervisor(d.limits, max_tilt_rad=np.radians(35), hold_ticks=50)
    loop = ControlLoop(nodes.clock, d, Hold(), sup, 500.0, 4096)
    world = nodes.emu.world
    rows = []

    def on_tick(i, state, cmd):
        t = i * 0.002
        if t >= 0.1:
            if silence_imu and not rows[-1][3]:
                _silence(nodes, {0x30, 0x31, 0x32})
            roll = np.radians(90) * min(1.0, (t - 0.1) / 0.1)   # evaluation: the true roll
            pos = world.base_pose().pos
            world.reset_robot(np.clip(q0, LIMITS.q_min, LIMITS.q_max), (pos[0], pos[1], 0.1),
                              (np.sin(roll / 2), 0.0, 0.0, np.cos(roll / 2)))
        stale = state is not None and bool(state.faults & Fault.STALE)
        rows.append((t, stale, sup.mode, t >= 0.1))
    loop.on_tick = on_tick
    try:
        loop.run(0.4)
    finally:
        d.close()
    return rows, sup, d


def test_a_silent_imu_while_the_robot_rolls_over_is_a_stale_fault_within_0_1_s(nodes):
    """Before: the last quaternion was used as fresh (host tilt 0°, true roll 90°, no fault)."""
    rows, sup, d = _roll_run(nodes, silence_imu=True)
    t_stale = next(t for t, stale, _, _ in rows if stale)
    t_left_run = next(t for t, _, mode, _ in rows if mode.value != "run")
    assert 0.1 + 0.03 <= t_stale <= 0.1 + 0.03 + 0.006      # the limit, within a tick or two
    assert t_left_run == t_stale and t_left_run - 0.1 < 0.1
    assert sup.mode.value == "limp" and "stale" in sup.reason   # 0.1 s of stale readings
    assert d.health.stale_readings > 100
    from runtime.safety import tilt_rad
    assert abs(tilt_rad(d.quat)[0]) < np.radians(5)         # the host still has the old attitude


def test_the_same_roll_with_the_imu_talking_trips_the_fall_detector(nodes):
    rows, sup, d = _roll_run(nodes, silence_imu=False)
    assert not any(stale for _, stale, _, _ in rows)
    t_limp = next(t for t, _, mode, _ in rows if mode.value == "limp")
    assert t_limp - 0.1 < 0.1 and "tilt" in sup.reason


def test_a_silent_foot_sensor_is_stale(nodes):
    with CanDriver("virtual", nodes.channel, clock=nodes.clock, read_timeout_s=0.01,
                   foot_stale_s=0.02) as d:
        nodes.tick()
        s = d.read()
        assert not s.faults & Fault.STALE
        _silence(nodes, {0x23})                 # HL's foot
        faults = []
        for _ in range(20):
            d.write(hold(s))
            nodes.tick()
            s = d.read()
            faults.append(bool(s.faults & Fault.STALE))
        # stale once its last frame is over 20 ms old: from the 11th 2 ms tick on
        assert faults.index(True) in (9, 10, 11) and all(faults[faults.index(True):])


def test_a_command_gap_near_the_node_watchdog_is_a_latched_fault(nodes):
    """MIT replies carry no fault bits: a host stalled past the nodes' timeout must not go on
    commanding nodes that left motor mode (before: the supervisor stayed in run)."""
    from runtime.safety import Supervisor
    d = CanDriver("virtual", nodes.channel, clock=nodes.clock, read_timeout_s=0.01,
                  node_watchdog_s=0.1).open()
    try:
        nodes.tick()
        d.arm()
        nodes.tick()
        s = d.read()
        sup = Supervisor(d.limits, max_tilt_rad=1.0)
        for _ in range(10):
            assert sup.reading_ok(s)
            d.write(hold(s))
            nodes.tick()
            s = d.read()
        nodes.tick(60)                          # the host stalls 120 ms: the nodes trip
        assert len(nodes.emu.core.trips) == 1
        d.write(hold(s))                        # the first command after the stall
        nodes.tick()
        s = d.read()
        assert s.faults & Fault.WATCHDOG and s.faults & Fault.DISARMED
        assert not sup.reading_ok(s) and sup.mode.value == "limp" and sup.latched
        assert d.health.firmware_faults == 1 and not d.armed
        n = nodes.emu.core.commands
        d.write(hold(s))                        # a poll, not a command
        nodes.tick()
        assert nodes.emu.core.commands == n and d.read().faults & Fault.WATCHDOG
        d.arm()
        nodes.tick()
        assert not d.read().faults and nodes.emu.core.armed.all()
    finally:
        d.close()
