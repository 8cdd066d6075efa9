import logging
from collections import Counter

import numpy as np
import pytest

from firmware_iface import (
    CommandRejected, DriverClosed, DriverDisconnected, DriverOpenError, DriverTimeout, Fault,
    JointCommand, RobotDriver, RobotState,
)
from firmware_iface import driver as driver_mod
from firmware_iface.messages import N_JOINTS, JointLimits


class FakeTransport(RobotDriver):
    """A transport that records what reached it; readings are queued by the test."""

    def __init__(self):
        super().__init__(read_timeout_s=0.01)
        self.sent: list[JointCommand] = []
        self.readings: list = []

    def _open(self):
        pass

    def _close(self):
        pass

    def _read(self, timeout_s):
        item = self.readings.pop(0) if self.readings else None
        if isinstance(item, Exception):
            raise item
        return item

    def _write(self, cmd):
        self.sent.append(cmd)


def good_cmd():
    lim = JointLimits.littledog()
    return JointCommand(q=0.5 * (lim.q_min + lim.q_max), kp=np.full(N_JOINTS, 7.5),
                        kd=np.full(N_JOINTS, 0.3))


def test_closed_driver_refuses():
    d = FakeTransport()
    with pytest.raises(DriverClosed):
        d.write(good_cmd())


@pytest.mark.parametrize("field, value", [
    ("q", np.nan), ("qd", np.inf), ("kp", -np.inf), ("kd", np.nan), ("tau_ff", np.nan),
])
def test_non_finite_command_never_reaches_transport(field, value):
    with FakeTransport() as d:
        cmd = good_cmd()
        getattr(cmd, field)[4] = value
        with pytest.raises(CommandRejected) as e:
            d.write(cmd)
        assert e.value.field == field and e.value.joints == (4,)
        assert d.sent == [] and d.health.rejected_commands == 1


@pytest.mark.parametrize("field, value", [
    ("q", 5.0), ("qd", 100.0), ("kp", 500.0), ("kp", -1.0), ("kd", 10.0), ("tau_ff", 3.0),
])
def test_out_of_limit_command_is_rejected(field, value):
    with FakeTransport() as d:
        cmd = good_cmd()
        getattr(cmd, field)[7] = value
        with pytest.raises(CommandRejected, match=field):
            d.write(cmd)
        assert d.sent == []


def test_wrong_shape_is_rejected():
    with FakeTransport() as d:
        cmd = good_cmd()
        cmd.q = np.zeros(11)
        with pytest.raises(CommandRejected, match="shape"):
            d.write(cmd)


def test_good_command_goes_through_and_counts():
    with FakeTransport() as d:
        d.write(good_cmd())
        d.write(good_cmd())
        assert len(d.sent) == 2 and d.health.writes == 2


def test_bad_readings_are_flagged_not_raised():
    with FakeTransport() as d:
        nan = RobotState()
        nan.q[3] = np.nan
        wild = RobotState()
        wild.q[0] = 2.0        # hip roll range is ±0.6 rad
        d.readings = [RobotState(), nan, wild]
        assert d.read().faults == Fault.NONE
        assert d.read().faults & Fault.BAD_READING
        assert d.read().faults & Fault.BAD_READING
        assert d.health.bad_readings == 2 and d.health.reads == 3


def test_timeout_and_disconnect_are_typed_and_counted():
    with FakeTransport() as d:
        with pytest.raises(DriverTimeout) as e:
            d.read()
        assert e.value.timeout_s == pytest.approx(0.01)
        d.readings = [DriverDisconnected("pty closed")]
        with pytest.raises(DriverDisconnected):
            d.read()
        assert d.health.read_timeouts == 1 and d.health.disconnects == 1


# -- the base owns arming, latching, stats and the reconnect policy ------------------------------

class FakeTime:
    """The base's clock, moved by the test: the reconnect policy's timing without sleeping."""

    def __init__(self):
        self.t = 100.0

    def perf_counter(self):
        return self.t


class MemoryLink(RobotDriver):
    """An in-memory link with actuators that need arming, implementing only the backend hooks
    (connect, drop, link_up, arm, disarm, read, write, stats, count): the arming, latching,
    stats and reconnect behaviour below all comes from RobotDriver."""

    needs_arm = True
    link_name = "mem0"

    def __init__(self, reconnect_s=0.2):
        super().__init__(read_timeout_s=0.01, reconnect_s=reconnect_s)
        self.up = False
        self.plugged = True
        self.sent: list = []           # what reached the actuators
        self.events: Counter = Counter()

    def _connect(self):
        if not self.plugged:
            raise DriverOpenError("mem0: no such device")
        self.up = True

    def _drop(self):
        self.up = False

    def _link_up(self):
        return self.up

    def _arm(self, timeout_s):
        self.sent.append("arm")

    def _disarm(self):
        self.sent.append("disarm")

    def _read(self, timeout_s):
        if not self.plugged:
            raise self._lost("cable out")
        return RobotState()

    def _write(self, cmd):
        if not self.plugged:
            raise self._lost("cable out")
        if self.armed:
            self.sent.append(cmd)

    def _stats(self):
        return {"link": dict(self.events)}

    def _count(self, event):
        self.events[event] += 1


@pytest.fixture
def clock(monkeypatch):
    t = FakeTime()
    monkeypatch.setattr(driver_mod, "time", t)
    return t


def test_a_backend_of_hooks_gets_arming_and_latching_from_the_base(clock, caplog):
    caplog.set_level(logging.INFO)
    with MemoryLink() as d:
        assert d.events["connects"] == 1 and not d.armed
        assert d.read().faults == Fault.DISARMED          # disarmed from the connect on
        d.write(good_cmd())
        assert d.sent == [] and d.health.writes == 1       # a disarmed link sends no command
        d.arm()
        assert d.armed and d.sent == ["arm"] and d.read().faults == Fault.NONE
        d.write(good_cmd())
        assert len(d.sent) == 2 and d.events["arms"] == 1
        # a firmware fault latches: counted once per armed period, every reading carries it
        d._latch(Fault.WATCHDOG, "no command for 60 ms")
        d._latch(Fault.ESTOP, "e-stop pressed")
        assert not d.armed and d.health.firmware_faults == 1
        # the hub is told too, once: it must not hold the last stiff setpoint meanwhile
        assert d.sent[-1] == "disarm" and d.sent.count("disarm") == 1
        assert d.read().faults == Fault.WATCHDOG | Fault.ESTOP | Fault.DISARMED
        d.arm()
        assert d.read().faults == Fault.NONE and d.latched == Fault.NONE
        d.disarm()
        assert d.sent[-1] == "disarm" and d.read().faults == Fault.DISARMED
    assert not d.up and d.sent[-1] == "disarm"             # close disarms, then drops the link
    lines = [r.getMessage() for r in caplog.records if r.name == __name__]
    assert lines == ["mem0 armed", "mem0 latched WATCHDOG (no command for 60 ms): disarmed "
                     "until arm()", "mem0 armed"]


def test_a_backend_of_hooks_gets_the_reconnect_policy_from_the_base(clock, caplog):
    d = MemoryLink(reconnect_s=0.2).open()
    d.arm()
    d.plugged = False
    with pytest.raises(DriverDisconnected, match="^mem0: cable out$") as e:
        d.read()
    assert not e.value.still_down and not d.connected and not d.armed
    # one unplug is one disconnect, however many calls are refused while it lasts
    for _ in range(5):
        clock.t += 0.03
        with pytest.raises(DriverDisconnected, match="disconnected, retrying") as e:
            d.write(good_cmd())
        assert e.value.still_down
    assert d.events["reconnect_attempts"] == 0             # not before reconnect_s has passed
    clock.t += 0.1                                         # 0.25 s since the unplug
    with pytest.raises(DriverDisconnected, match=r"mem0: disconnected \(mem0: no such device\)"):
        d.read()
    assert d.events["reconnect_attempts"] == 1
    with pytest.raises(DriverDisconnected, match="retrying"):
        d.read()                                           # the failed try restarted the wait
    d.plugged = True
    clock.t += 0.2
    s = d.read()
    assert d.connected and s.faults == Fault.DISARMED      # back, but disarmed until arm()
    assert d.health.disconnects == 1 and d.health.transport_errors == 0
    assert d.events == Counter(connects=1, arms=1, disconnects=1, reconnect_attempts=2,
                               reconnects=1)
    assert d.stats() == {"health": d.health.as_dict(), "link": dict(d.events)}
    assert d.stats()["health"]["reads"] == 1
    d.disarm()
    d.close()
    warnings = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert warnings == ["mem0 lost: cable out", "mem0 reconnected; disarmed until arm()"]


def test_disarm_with_the_link_down_sends_nothing(clock):
    with MemoryLink() as d:
        d.plugged = False
        with pytest.raises(DriverDisconnected):
            d.read()
        d.disarm()
        assert d.sent == [] and not d.armed


def test_serial_and_can_keep_no_copy_of_the_policy():
    from firmware_iface.can_driver import CanDriver
    from firmware_iface.serial_driver import SerialDriver

    policy = ("arm", "disarm", "stats", "read", "write", "connected", "_ensure_connected",
              "_lost", "_latch", "_open", "_close")
    for cls in (SerialDriver, CanDriver):
        assert [name for name in policy if name in vars(cls)] == []
        assert {"_connect", "_drop", "_link_up", "_arm", "_disarm", "_stats"} <= set(vars(cls))
