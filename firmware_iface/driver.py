"""RobotDriver: the one interface the control loop talks to the robot through.

The base does the shared work — open state, timeouts, validation of readings and commands, health
counters, arming and disarming, latched firmware faults, `stats()` and the reconnect policy — and
asks each backend for transport only: `_read` and `_write`, and where the transport has a link
that can go away, `_connect`, `_drop` and `_link_up`; where its actuators need arming, `_arm` and
`_disarm`. No NaN, inf or out-of-limit setpoint ever reaches a transport.

Reconnect policy: a backend that loses its link reports it through `_lost(why)` (one
DriverDisconnected, counted once); every later call is refused as `still_down` until
`reconnect_s` has passed, then the base reconnects on the next call. A reconnected driver is
disarmed: it stays so until `arm()`, as after a latched firmware fault (`_latch`).
"""
from __future__ import annotations

import abc
import contextlib
import logging
import time
from dataclasses import asdict, dataclass

import numpy as np

from firmware_iface.errors import (
    CommandRejected,
    DriverDisconnected,
    DriverError,
    DriverOpenError,
    DriverTimeout,
)
from firmware_iface.lifecycle import Openable
from firmware_iface.messages import (N_JOINTS, N_LEGS, Fault, JointCommand, JointLimits, RobotState,
                                     fault_names)

log = logging.getLogger(__name__)

# Readings this far outside the mechanical range mean a broken encoder or a garbled frame.
READING_SLACK_RAD = 0.2


class Counters:
    """Base of a driver's counter dataclasses; `stats()` reports each as a plain dict."""

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class DriverHealth(Counters):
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


class RobotDriver(Openable, abc.ABC):
    """Base of every robot transport (simulation, serial motor hub, CAN actuators)."""

    # Actuators that take commands only after an explicit arm (a motor hub, MIT-mode nodes) start
    # disarmed and are disarmed again by every (re)connect; a transport without an arming step
    # (the simulator) follows commands from the moment it is open.
    needs_arm = False
    link_name = "driver"        # what the link is called in log lines and errors (a port, a bus)

    # The words of the base's log lines and errors. Fields: {name} (`link_name`), {why} (what
    # happened), {error} (a failed reconnect's DriverOpenError), {faults} (latched fault names).
    # A backend names its link and its acts in its own words; None: no log line.
    TEXT = {
        "retrying": "{name}: disconnected, retrying",
        "reconnect_failed": "{name}: disconnected ({error})",
        "reconnected": "{name} reconnected; disarmed until arm()",
        "lost": "{name} lost: {why}",
        "lost_error": "{name}: {why}",
        "latched": "{name} latched {faults} ({why}): disarmed until arm()",
        "armed": "{name} armed",
    }

    def __init__(self, limits: JointLimits | None = None, read_timeout_s: float = 0.05,
                 reconnect_s: float = 0.2):
        if not read_timeout_s > 0:
            raise ValueError(f"read_timeout_s must be > 0, got {read_timeout_s!r}")
        self.limits = limits or JointLimits.littledog()
        self.read_timeout_s = float(read_timeout_s)
        self.reconnect_s = float(reconnect_s)
        self.health = DriverHealth()
        self.armed = not self.needs_arm
        self.latched = Fault.NONE         # firmware fault bits seen since the last arm()
        self._is_open = False
        self._next_retry = 0.0
        # the backend's own logger, so that its lines keep its module's name
        self._log = logging.getLogger(type(self).__module__)

    # -- public API ---------------------------------------------------------------------------
    def arm(self, timeout_s: float = 0.5) -> None:
        """Enable torque: at start-up, after a reconnect and after a latched firmware fault.
        Clears the latched faults once the transport confirms (within timeout_s where it waits
        for a confirmation); arming is always an explicit act."""
        self._require_open()
        self._ensure_connected()
        self._arm(timeout_s)
        self.armed = True
        self.latched = Fault.NONE
        self._count("arms")
        self._say(self._log.info, "armed")

    def disarm(self) -> None:
        """Stop taking commands, and tell the actuators so if the link is up."""
        self._require_open()
        self.armed = False
        if self._link_up():
            self._disarm()

    @property
    def connected(self) -> bool:
        return self._link_up()

    def stats(self) -> dict:
        """Health counters, and the transport's own sections (`_stats`)."""
        return {"health": self.health.as_dict(), **self._stats()}

    def read(self, timeout_s: float | None = None) -> RobotState:
        """Newest sensor snapshot. Bad values are flagged as Fault.BAD_READING, never raised;
        a disarmed driver's readings carry Fault.DISARMED and the latched fault bits."""
        self._require_open()
        timeout = self.read_timeout_s if timeout_s is None else timeout_s
        with self._counting_errors():
            self._ensure_connected()
            state = self._read(timeout)
        if state is None:
            self.health.read_timeouts += 1
            raise DriverTimeout(f"no reading within {timeout * 1e3:.1f} ms", timeout)
        self.health.reads += 1
        if not self.armed:
            state.faults |= Fault.DISARMED
        state.faults |= self.latched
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
        with self._counting_errors():
            self._ensure_connected()
            self._write(cmd)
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

    @contextlib.contextmanager
    def _counting_errors(self):
        try:
            yield
        except DriverDisconnected as e:
            if not e.still_down:
                self.health.disconnects += 1
            raise
        except DriverError:
            self.health.transport_errors += 1
            raise

    # -- link policy, for backends ------------------------------------------------------------
    def _open(self) -> None:
        self.armed = not self.needs_arm
        try:
            self._connect()
        except DriverDisconnected as e:     # the link went away while it was being set up
            raise DriverOpenError(str(e)) from None
        self._count("connects")

    def _close(self) -> None:
        if self._link_up():
            try:
                self._disarm()              # a safe stop is worth trying, not worth failing on
            except DriverError:
                pass
        self._go_down()

    def _go_down(self) -> None:
        """Release the link without a word (the backend's `_drop`); disarmed."""
        if self.needs_arm:
            self.armed = False
        self._drop()

    def _lost(self, why: str) -> DriverDisconnected:
        """The link went away: release it, wait reconnect_s before the next try; the error to
        raise (counted once by read/write, unlike the refusals that follow it)."""
        self._go_down()
        self._count("disconnects")
        self._next_retry = time.perf_counter() + self.reconnect_s
        self._say(self._log.error, "lost", why=why)
        return DriverDisconnected(self._text("lost_error", why=why))

    def _ensure_connected(self) -> None:
        """Reconnect a lost link if reconnect_s has passed, disarmed; refuse the call if not."""
        if self._link_up():
            return
        now = time.perf_counter()
        if now < self._next_retry:
            raise DriverDisconnected(self._text("retrying"), still_down=True)
        self._next_retry = now + self.reconnect_s
        self._count("reconnect_attempts")
        if self.needs_arm:
            self.armed = False
        try:
            self._connect()
        except DriverOpenError as e:
            raise DriverDisconnected(self._text("reconnect_failed", error=e),
                                     still_down=True) from None
        self._count("reconnects")
        self._say(self._log.warning, "reconnected")

    def _latch(self, faults: Fault, why: str) -> None:
        """The firmware latched `faults` (or the host inferred it did): disarmed until arm(),
        and every reading carries the bits. Counted and logged once per armed period."""
        was_armed = self.armed
        if was_armed:
            self.health.firmware_faults += 1
            self._say(self._log.error, "latched", why=why, faults=fault_names(faults))
        self.armed = False
        self.latched |= faults
        if was_armed and self._link_up():
            # the host no longer sends commands, so the hub must not keep holding the last stiff
            # setpoint until its own watchdog: host and hub agree that the robot is disarmed
            try:
                self._disarm()
            except DriverError as e:
                self._log.warning("%s: could not send the disarm after a latched fault: %s",
                                  self.link_name, e)

    def _text(self, what: str, **fields) -> str:
        return self.TEXT[what].format(name=self.link_name, **fields)

    def _say(self, log_at, what: str, **fields) -> None:
        if self.TEXT.get(what) is not None:
            log_at("%s", self._text(what, **fields))

    # -- backend hooks ------------------------------------------------------------------------
    @abc.abstractmethod
    def _read(self, timeout_s: float) -> RobotState | None:
        """Return the newest state, or None when nothing arrived within timeout_s."""

    @abc.abstractmethod
    def _write(self, cmd: JointCommand) -> None:
        """Send a validated command; a disarmed driver's transport decides what (if anything)
        its actuators get instead."""

    def _connect(self) -> None:
        """Bring the link up (DriverOpenError if it cannot be); called by open and reconnect."""
        raise DriverOpenError(f"{self.link_name}: this transport cannot reconnect")

    def _drop(self) -> None:
        """Release the link's resources quietly; the base has already marked it disarmed."""

    def _link_up(self) -> bool:
        return True

    def _arm(self, timeout_s: float) -> None:
        """Ask the actuators to take commands; raise (ArmRefused) if they do not confirm."""

    def _disarm(self) -> None:
        """Tell the actuators to stop taking commands (called only with the link up)."""

    def _stats(self) -> dict:
        """The transport's own counter sections, beside the base's "health"."""
        return {}

    def _count(self, event: str) -> None:
        """A link event the backend may count: connects, disconnects, reconnect_attempts,
        reconnects, arms."""


def _idx(mask: np.ndarray) -> tuple[int, ...]:
    return tuple(int(i) for i in np.flatnonzero(mask))
