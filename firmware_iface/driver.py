"""RobotDriver: the one interface the control loop talks to the robot through.

The base does the shared work — open state, timeouts, validation of readings and commands, health
counters — and asks each backend for transport only (`_open`, `_close`, `_read`, `_write`).
No NaN, inf or out-of-limit setpoint ever reaches a transport.
"""
from __future__ import annotations

import abc
import logging
from dataclasses import asdict, dataclass

import numpy as np

from firmware_iface.errors import (
    CommandRejected,
    DriverDisconnected,
    DriverError,
    DriverTimeout,
)
from firmware_iface.lifecycle import Openable
from firmware_iface.messages import N_JOINTS, N_LEGS, Fault, JointCommand, JointLimits, RobotState

log = logging.getLogger(__name__)

# Readings this far outside the mechanical range mean a broken encoder or a garbled frame.
READING_SLACK_RAD = 0.2


@dataclass
class DriverHealth:
    """Counters a bench engineer reads first when something goes wrong."""

    reads: int = 0
    writes: int = 0
    read_timeouts: int = 0
    bad_readings: int = 0
    stale_readings: int = 0         # readings with an IMU or foot sample past its freshness limit
    firmware_faults: int = 0        # latched firmware faults (watchdog, disarm, e-stop) while armed
    rejected_commands: int = 0
    transport_errors: int = 0
    disconnects: int = 0        # transitions from connected to lost, not refused calls

    def as_dict(self) -> dict:
        return asdict(self)


class RobotDriver(Openable, abc.ABC):
    """Base of every robot transport (simulation, serial motor hub, CAN actuators)."""

    def __init__(self, limits: JointLimits | None = None, read_timeout_s: float = 0.05):
        if not read_timeout_s > 0:
            raise ValueError(f"read_timeout_s must be > 0, got {read_timeout_s!r}")
        self.limits = limits or JointLimits.littledog()
        self.read_timeout_s = float(read_timeout_s)
        self.health = DriverHealth()
        self._is_open = False

    # -- public API ---------------------------------------------------------------------------
    def arm(self) -> None:
        """Enable torque: at start-up and after a latched firmware fault. Transports without an
        arming step (the simulator) are always armed; arming is always an explicit act."""

    def read(self, timeout_s: float | None = None) -> RobotState:
        """Newest sensor snapshot. Bad values are flagged as Fault.BAD_READING, never raised."""
        self._require_open()
        timeout = self.read_timeout_s if timeout_s is None else timeout_s
        try:
            state = self._read(timeout)
        except DriverDisconnected as e:
            if not e.still_down:
                self.health.disconnects += 1
            raise
        except DriverError:
            self.health.transport_errors += 1
            raise
        if state is None:
            self.health.read_timeouts += 1
            raise DriverTimeout(f"no reading within {timeout * 1e3:.1f} ms", timeout)
        self.health.reads += 1
        if not self._reading_ok(state):
            self.health.bad_readings += 1
            state.faults |= Fault.BAD_READING
        return state

    def write(self, cmd: JointCommand) -> None:
        """Validate then send. Raises CommandRejected (and sends nothing) on a bad setpoint."""
        self._require_open()
        try:
            self.validate_command(cmd)
        except CommandRejected:
            self.health.rejected_commands += 1
            raise
        try:
            self._write(cmd)
        except DriverDisconnected as e:
            if not e.still_down:
                self.health.disconnects += 1
            raise
        except DriverError:
            self.health.transport_errors += 1
            raise
        self.health.writes += 1

    def validate_command(self, cmd: JointCommand) -> None:
        lim = self.limits
        for name in ("q", "qd", "kp", "kd", "tau_ff"):
            v = np.asarray(getattr(cmd, name))
            if v.shape != (N_JOINTS,):
                raise CommandRejected(f"{name} has shape {v.shape}, expected ({N_JOINTS},)", name, ())
            bad = ~np.isfinite(v)
            if bad.any():
                raise CommandRejected(f"{name} is not finite at joints {_idx(bad)}", name, _idx(bad))
        checks = (
            ("q", (cmd.q < lim.q_min) | (cmd.q > lim.q_max), "outside the joint range"),
            ("qd", np.abs(cmd.qd) > lim.qd_max, "above the velocity limit"),
            ("kp", (cmd.kp < 0) | (cmd.kp > lim.kp_max), "outside [0, kp_max]"),
            ("kd", (cmd.kd < 0) | (cmd.kd > lim.kd_max), "outside [0, kd_max]"),
            ("tau_ff", np.abs(cmd.tau_ff) > lim.tau_max, "above the torque limit"),
        )
        for name, bad, what in checks:
            if bad.any():
                raise CommandRejected(f"{name} {what} at joints {_idx(bad)}", name, _idx(bad))

    def _reading_ok(self, s: RobotState) -> bool:
        arrays = (s.q, s.qd, s.tau, s.foot_force, s.imu_quat_xyzw, s.imu_gyro, s.imu_accel)
        shapes = ((N_JOINTS,), (N_JOINTS,), (N_JOINTS,), (N_LEGS, 3), (4,), (3,), (3,))
        for a, shape in zip(arrays, shapes):
            a = np.asarray(a)
            if a.shape != shape or not np.isfinite(a).all():
                return False
        lo = self.limits.q_min - READING_SLACK_RAD
        hi = self.limits.q_max + READING_SLACK_RAD
        return bool(np.all((s.q >= lo) & (s.q <= hi)))

    # -- backend hooks ------------------------------------------------------------------------
    @abc.abstractmethod
    def _open(self) -> None: ...

    @abc.abstractmethod
    def _close(self) -> None: ...

    @abc.abstractmethod
    def _read(self, timeout_s: float) -> RobotState | None:
        """Return the newest state, or None when nothing arrived within timeout_s."""

    @abc.abstractmethod
    def _write(self, cmd: JointCommand) -> None: ...


def _idx(mask: np.ndarray) -> tuple[int, ...]:
    return tuple(int(i) for i in np.flatnonzero(mask))
