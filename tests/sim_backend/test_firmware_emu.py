"""The emulated hub's safety logic in lockstep (sim time): what feeds the watchdog, when it
trips, and that the fault stays latched until an explicit Arm."""
import os

import numpy as np
import pytest

from firmware_iface import protocol as P
from firmware_iface.messages import Fault, JointCommand, JointLimits
from runtime import app, config


@pytest.fixture
def hub():
    emu = app.build_emulator(config.load(None))
    host = os.open(emu.serial.link.path, os.O_RDWR | os.O_NOCTTY)
    os.set_blocking(host, False)
    yield emu, host
    os.close(host)
    emu.close()


def send(host, msg, seq):
    os.write(host, P.encode(msg, seq))


def run_to(emu, t_s, host=None, decoder=None, got=None):
    """Lockstep to t_s; with a host fd, read what the hub sends as it goes (the pty buffer
    is small and the hub drops telemetry nobody reads)."""
    while emu.world.t < t_s - 1e-9:
        emu.advance(emu.cycle_s)
        if host is not None:
            try:
                got += decoder.feed(os.read(host, 1 << 16))
            except BlockingIOError:
                pass


def command(q):
    lim = JointLimits.littledog()
    return JointCommand(q=np.clip(q, lim.q_min, lim.q_max), kp=np.full(12, 3.0),
                        kd=np.full(12, 0.2))


def test_only_command_frames_feed_the_watchdog(hub):
    emu, host = hub
    core = emu.core
    q, _ = emu.world.joint_state()
    send(host, P.Hello(role="host"), 0)
    send(host, P.Arm(), 0)
    run_to(emu, 0.010)
    send(host, command(q), 1)
    run_to(emu, 0.020)
    t_cmd = core.last_cmd_t.max()
    seq = 2
    # Pings and duplicates of the old command every 5 ms (and the hub's own telemetry): none
    # of them may keep the motors alive.
    while emu.world.t < t_cmd + 0.15:
        send(host, P.Ping(seq), seq)
        seq += 1
        send(host, command(q), 1)                      # the same seq again: a duplicate
        run_to(emu, emu.world.t + 0.005)
    trip, = core.trips
    assert trip["last_command_t_s"] == t_cmd
    assert core.watchdog_s <= trip["latency_s"] < core.watchdog_s + emu.cycle_s + 1e-9
    assert emu.serial.stale_commands > 0 and emu.serial.rx_counts["Ping"] > 10
    assert core.faults == Fault.WATCHDOG | Fault.DISARMED
    assert np.all(emu.world.kp == 0) and np.allclose(emu.world.kd, core.damping_kd)


def test_latched_until_arm_and_fault_report_sent(hub):
    emu, host = hub
    core = emu.core
    q, _ = emu.world.joint_state()
    send(host, P.Arm(), 0)
    send(host, command(q), 1)
    got = []
    run_to(emu, 0.2, host, P.FrameDecoder(), got)      # no more commands: trips at 0.1 s
    assert core.faults & Fault.WATCHDOG
    reports = [m for _, m in got if isinstance(m, P.FaultReport)]
    assert len(reports) == 1 and reports[0].faults & Fault.WATCHDOG
    assert "no command for 100" in reports[0].reason
    for k in range(20):                                # fresh commands, no Arm: not applied
        send(host, command(q), 2 + k)
        run_to(emu, emu.world.t + 0.002)
    assert not core.armed.any() and np.all(emu.world.kp == 0)
    assert core.ignored_disarmed == 20
    send(host, P.Arm(), 30)
    send(host, command(q), 31)
    run_to(emu, emu.world.t + 0.004)
    assert core.armed.all() and not core.faults and np.allclose(emu.world.kp, 3.0)


def test_torque_off_action(hub):
    emu, host = hub
    emu.core.fault_action = "off"
    send(host, P.Arm(), 0)
    run_to(emu, 0.15)
    assert emu.core.trips and np.all(emu.world.kp == 0) and np.all(emu.world.kd == 0)


def _sink_feet(emu, depth_m=0.01):
    """The robot's feet pressed 1 cm into the ground and held there at full stiffness: the
    first contact step reads about 1 800 N on a foot, beyond the serial wire's 1 000 N."""
    from control.standup import REST_Q

    lim = JointLimits.littledog()
    emu.world.reset_robot(REST_Q, (0.0, 0.0, emu.world.rest_height(REST_Q) - depth_m))
    emu.core.arm(emu.world.t)
    return JointCommand(q=REST_Q.copy(), kp=lim.kp_max.copy(), kd=lim.kd_max.copy())


def test_foot_into_the_ground_is_saturated_and_counted_not_fatal(hub):
    emu, host = hub
    cmd = _sink_feet(emu)
    decoder, got, truth = P.FrameDecoder(), [], []
    for _ in range(20):
        emu.core.command(emu.world.t, cmd)
        run_to(emu, emu.world.t + emu.cycle_s, host, decoder, got)
        truth.append(np.abs(emu.core.sensors.read().foot_force).max())
    states = [m for _, m in got if hasattr(m, "foot_force")]
    assert max(truth) > 1000.0                       # the physics read past the wire's range
    assert emu.cycles == 20 and len(states) >= 10 and decoder.stats.rejected == 0
    assert max(np.abs(s.foot_force).max() for s in states) == 1000.0
    sat = emu.serial.stats()["saturated"]
    assert sat["readings"] >= 1 and sat["values"]["foot_force"] >= 1 and sat["non_finite"] == 0
    assert emu.summary()["serial"]["saturated"] == sat


def test_can_readings_saturate_to_the_can_ranges():
    import can

    from firmware_iface import can_protocol as cp

    cfg = config.override(config.load(None), driver__can_interface="virtual",
                          driver__can_channel="h17c-sat")
    bus = can.Bus(interface="virtual", channel="h17c-sat")
    host = can.Bus(interface="virtual", channel="h17c-sat")
    emu = app.build_emulator(cfg, serial=False, can_bus=bus)
    try:
        cmd = _sink_feet(emu)
        for _ in range(5):
            emu.core.command(emu.world.t, cmd)
            emu.advance(emu.cycle_s)
        forces = []
        while (m := host.recv(timeout=0.0)) is not None:
            if m.arbitration_id in cp.CanIds().foot_ids:
                forces.append(np.abs(cp.unpack_foot(bytes(m.data))[0]).max())
        assert max(forces) == pytest.approx(327.67)          # int16 of 0.01 N, full scale
        sat = emu.summary()["can"]["saturated"]
        assert sat["readings"] >= 1 and sat["values"]["foot_force"] >= 1
    finally:
        host.shutdown()
        emu.close()


def test_saturator_clips_to_float32_inside_the_wire_and_replaces_non_finite():
    from firmware_iface.messages import RobotState
    from sim_backend.firmware_emu import Saturator

    sat = Saturator.serial()
    s = RobotState()
    s.q[0], s.qd[1], s.foot_force[2, 2], s.imu_gyro[0] = 7.0, np.nan, -5000.0, np.inf
    s.imu_quat_xyzw = np.array([0.0, 0.0, 0.0, 3.0])
    (_, out), = P.FrameDecoder().feed(P.encode(sat(s), 0))     # encodes; the host accepts it
    assert out.q[0] <= 2 * np.pi and out.q[0] == np.float32(out.q[0]) and out.q[0] > 6.2831
    assert out.qd[1] == 0.0 and out.imu_gyro[0] == 0.0 and out.foot_force[2, 2] == -1000.0
    assert np.allclose(out.imu_quat_xyzw, [0, 0, 0, 1])
    assert out.faults & Fault.BAD_READING
    assert sat.stats() == {"readings": 1, "non_finite": 2,
                           "values": {"q": 1, "qd": 1, "foot_force": 1, "imu_gyro": 1,
                                      "imu_quat_xyzw": 1}}
    assert sat(RobotState()).faults == Fault.NONE and sat.readings == 1   # in range: untouched


def test_random_hostile_commands_in_lockstep_never_stop_the_hub(hub):
    """1 s of sim time under the fuzz's hostile patterns, every frame through the wire."""
    from runtime.commands.firmware_sim import HostileCommands

    emu, host = hub
    gen = HostileCommands(JointLimits.littledog(), seed=3)
    decoder, got, seq = P.FrameDecoder(), [], 0
    send(host, P.Arm(), seq)
    while emu.world.t < 1.0:
        if emu.core.faults:
            seq += 1
            send(host, P.Arm(), seq)
        seq += 1
        send(host, gen.next(), seq)
        run_to(emu, emu.world.t + 0.002, host, decoder, got)
    states = [m for _, m in got if hasattr(m, "foot_force")]
    assert emu.cycles == 1000 and len(gen.counts) >= 2
    assert emu.core.commands >= 450 and emu.core.clamped > 0     # it did press the hub's limits
    assert decoder.stats.rejected == 0 and len(states) >= 450
    assert all(np.abs(s.foot_force).max() <= 1000.0 for s in states)


def test_fuzz_cli_runs_the_emulator_against_hostile_commands(tmp_path):
    import json
    import subprocess
    import sys
    from pathlib import Path

    report = tmp_path / "fuzz.json"
    root = Path(__file__).resolve().parents[2]
    p = subprocess.run([sys.executable, "-m", "runtime.cli", "--log-level", "WARNING",
                        "firmware-sim", "--pty", "--fuzz-s", "2", "--report", str(report)],
                       cwd=root, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert "emulator ran throughout" in p.stderr and "saturated readings" in p.stderr
    out = json.loads(report.read_text())
    assert out["fuzz"]["emulator_error"] is None and out["fuzz"]["commands"] > 100
    assert out["fuzz"]["robot_resets"] == out["resets"] == 0         # 2 s: still on the terrain
    assert out["commands"] > 100 and "saturated" in out["serial"]
    bad = subprocess.run([sys.executable, "-m", "runtime.cli", "firmware-sim", "--pty",
                          "--fuzz-s", "3", "--duration", "1"],
                         cwd=root, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--fuzz-s: needs --pty" in bad.stderr


def test_link_never_replaces_or_deletes_what_it_did_not_make(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    from sim_backend.firmware_emu import PtyLink

    f = tmp_path / "notes.txt"
    f.write_text("keep me\n")
    other = tmp_path / "ttyUSB-hub"
    other.symlink_to("/dev/null")                 # e.g. a udev name for a real port
    for taken in (f, other, tmp_path):
        with pytest.raises(FileExistsError, match=f"--link {taken}: exists as a"):
            PtyLink(str(taken))
    assert f.read_text() == "keep me\n" and os.readlink(other) == "/dev/null"
    root = Path(__file__).resolve().parents[2]
    p = subprocess.run([sys.executable, "-m", "runtime.cli", "firmware-sim", "--pty", "--link",
                        str(f), "--duration", "0.5"], cwd=root, capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 2 and "exists as a file" in p.stderr
    assert "Traceback" not in p.stderr and f.read_text() == "keep me\n"

    # Absent, or left dangling by an emulator that died: taken, kept across a replug, and
    # removed at exit only while it is still ours.
    stale = tmp_path / "hub"
    stale.symlink_to("/dev/pts/999999")
    link = PtyLink(str(stale))
    assert os.readlink(stale) == link.path
    link.unplug()
    assert not os.path.lexists(stale)
    link.replug()
    assert os.readlink(stale) == link.path
    stale.unlink()
    stale.write_text("someone else's now\n")
    link.close()
    assert stale.read_text() == "someone else's now\n"
    link.replug()                                  # the pty comes back, without the link
    assert link.connected and link.link is None and stale.read_text() == "someone else's now\n"
    link.close()
