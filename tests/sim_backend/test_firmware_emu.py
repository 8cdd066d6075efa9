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
