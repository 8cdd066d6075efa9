"""Safety supervisor between the controller and the driver.

It decides, every tick, whether the controller's command may go out. A bad, stale or missing
reading holds the last good setpoint for a short grace period, then goes limp; a tilted body (a
fall) goes limp at once; a latched firmware fault (watchdog, disarm, e-stop: LATCHING_FAULTS)
goes limp at once and for good, recorded in `latched`: only a new run (the service's restart,
whose start-up arms the hub explicitly) drives the motors again. Whatever happens, the command
sent is finite and inside the joint limits.
"""
from __future__ import annotations

import enum
import logging
import math

import numpy as np

from firmware_iface.messages import (LATCHING_FAULTS, N_JOINTS, Fault, JointCommand, JointLimits,
                                     RobotState, fault_names)

log = logging.getLogger(__name__)


class Mode(enum.Enum):
    RUN = "run"
    HOLD = "hold"
    LIMP = "limp"


def tilt_rad(quat_xyzw: np.ndarray) -> tuple[float, float]:
    """Body roll and pitch (rad) from an orientation quaternion."""
    x, y, z, w = quat_xyzw
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    return roll, pitch


class Supervisor:
    def __init__(self, limits: JointLimits, max_tilt_rad: float, hold_ticks: int = 50,
                 limp_kd: float = 0.05):
        self.limits = limits
        self.max_tilt_rad = max_tilt_rad
        self.hold_ticks = hold_ticks
        self.limp_kd = limp_kd
        self.mode = Mode.RUN
        self.reason = ""
        self.faults = 0
        self.latched = Fault.NONE       # the firmware fault that stopped this run, if any
        self._bad_streak = 0
        self._last_good_q: np.ndarray | None = None
        self._last_cmd: JointCommand | None = None

    def reading_ok(self, state: RobotState | None) -> bool:
        """Update the mode from a reading (None = missing). True when the controller may run."""
        if state is not None and state.faults & LATCHING_FAULTS:
            if not self.latched:
                self.latched = Fault(state.faults & LATCHING_FAULTS)
                self.faults += 1
                log.error("safety: firmware fault %s; the controller stops for this run",
                          fault_names(self.latched))
                self._enter(Mode.LIMP, f"firmware fault {fault_names(self.latched)}: motors in "
                                       "the firmware's safe output until re-armed")
            if np.isfinite(state.q).all():
                self._last_good_q = state.q.copy()     # limp where the robot is now
            return False
        if self.latched:
            return False
        if state is None or state.faults & (Fault.BAD_READING | Fault.STALE):
            self.faults += 1
            self._bad_streak += 1
            what = "stale sensor" if state is not None and state.faults & Fault.STALE else \
                "bad or missing reading"
            if self._bad_streak > self.hold_ticks:
                self._enter(Mode.LIMP, f"{what}s for too long")
            elif self.mode == Mode.RUN:
                self._enter(Mode.HOLD, what)
            return False
        self._bad_streak = 0
        self._last_good_q = state.q.copy()
        roll, pitch = tilt_rad(state.imu_quat_xyzw)
        if max(abs(roll), abs(pitch)) > self.max_tilt_rad:
            self._enter(Mode.LIMP, f"body tilt roll {math.degrees(roll):.0f}° pitch "
                                   f"{math.degrees(pitch):.0f}° beyond the limit")
        if self.mode == Mode.HOLD:
            self._enter(Mode.RUN, "readings good again")
        return self.mode == Mode.RUN

    def _enter(self, mode: Mode, reason: str) -> None:
        if mode != self.mode and self.mode != Mode.LIMP:
            log.warning("safety: %s -> %s (%s)", self.mode.value, mode.value, reason)
            self.mode = mode
            self.reason = reason

    def accept(self, cmd: JointCommand) -> JointCommand:
        """The controller's command, remembered as the setpoint to hold if readings go bad."""
        self._last_cmd = cmd
        return cmd

    def fallback(self) -> JointCommand:
        """The command to send when the controller may not run: hold, or limp."""
        lim = self.limits
        if self.mode == Mode.HOLD and self._last_cmd is not None:
            c = self._last_cmd
            return JointCommand(q=c.q.copy(), qd=np.zeros(N_JOINTS), kp=c.kp.copy(),
                                kd=c.kd.copy(), tau_ff=c.tau_ff.copy())
        q = self._last_good_q if self._last_good_q is not None else 0.5 * (lim.q_min + lim.q_max)
        q = np.clip(np.nan_to_num(q, nan=0.0), lim.q_min, lim.q_max)
        return JointCommand.limp(q, kd=self.limp_kd)

    def rejected(self, reason: str) -> None:
        self.faults += 1
        self._enter(Mode.LIMP, f"command rejected by the driver: {reason}")
