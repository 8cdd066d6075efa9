import numpy as np
import pytest

from firmware_iface import (
    CommandRejected, DriverClosed, DriverDisconnected, DriverTimeout, Fault, JointCommand,
    RobotDriver, RobotState,
)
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
