"""Static-crawl gait sequencer: which leg swings, in which phase, and when the body is stable.

One step of the crawl is: LOAD (the last leg's load ramps back on; the planner replans from the
new footholds meanwhile) → SHIFT (all four feet down, the COG moves into the next support
triangle) → UNLOAD (body still, the swing leg's load ramps off) →
WAIT (body still, lift-off held until the measured COM margin is met; if it is not, the COG
shifts again deeper into the triangle, twice at most, then the crawl stops) → SWING → REACH (lowering
until contact, for late touch-downs) → next step's SHIFT. "Body stable" is UNLOAD and WAIT: all
four feet down and the shift finished, the moments the capture scheduler may take a picture.

A reflex step (begin_reflex) puts a stance leg that lost its ground through the same phases out of
the gait order: the leg due to swing reloads (LOAD), the reflex leg shifts, swings and touches
down, and the order resumes with the leg that was due.
"""
from __future__ import annotations

import enum

import numpy as np

from firmware_iface.messages import LEG_NAMES, N_LEGS


class Phase(enum.Enum):
    STAND = "stand"      # before the first step (rise, settle, first plan)
    LOAD = "load"
    SHIFT = "shift"
    UNLOAD = "unload"
    WAIT = "wait"
    SWING = "swing"
    REACH = "reach"
    STOP = "stop"        # finished or refused to go on: standing still on four feet


STABLE_PHASES = (Phase.UNLOAD, Phase.WAIT)
FOUR_FEET = (Phase.STAND, Phase.LOAD, Phase.SHIFT, Phase.UNLOAD, Phase.WAIT, Phase.STOP)


def leg_indices(order) -> tuple:
    """Leg names (e.g. ('HR', 'FR', 'HL', 'FL')) to indices in FL, FR, HL, HR order."""
    idx = tuple(LEG_NAMES.index(n) for n in order)
    if sorted(idx) != list(range(N_LEGS)):
        raise ValueError(f"leg order {order!r} must be a permutation of {LEG_NAMES}")
    return idx


class Sequencer:
    def __init__(self, order, unload_s: float, swing_s: float, wait_max_s: float,
                 reach_max_s: float, max_reshifts: int = 2):
        self.order = leg_indices(order)
        self.unload_s = unload_s
        self.swing_s = swing_s
        self.wait_max_s = wait_max_s
        self.reach_max_s = reach_max_s
        self.phase = Phase.STAND
        self.t_phase = 0.0
        self.index = 0            # position in the order of the leg that swings next
        self.steps = 0            # completed steps
        self.shift_s = 0.0
        self.wait_timeouts = 0
        self.max_reshifts = max_reshifts
        self.reshifts = 0              # in this step
        self.reshifts_total = 0
        self.late_touchdowns = 0
        self.missed_touchdowns = 0
        self.early_touchdowns = 0
        self.reason = ""
        self.reflex_leg: int | None = None   # a stance leg stepping out of the order
        self.reflex_steps = 0
        self._last_leg: int | None = None    # the leg that touched down last
        # where a step's time goes: seconds spent in each phase once walking (phase value ->
        # s), and in LOAD beyond the load ramp (held for a plan, a map or a foot's ground)
        self.phase_time_s: dict[str, float] = {}
        self.load_extra_s = 0.0

    # -- queries ------------------------------------------------------------------------------
    @property
    def leg(self) -> int:
        """The leg that swings (or will swing next)."""
        if self.reflex_leg is not None:
            return self.reflex_leg
        return self.order[self.index]

    @property
    def last_leg(self) -> int:
        """The leg that swung last (the one loading during LOAD)."""
        if self._last_leg is not None:
            return self._last_leg
        return self.order[(self.index - 1) % N_LEGS]

    @property
    def swinging(self) -> bool:
        return self.phase in (Phase.SWING, Phase.REACH)

    @property
    def stable(self) -> bool:
        return self.phase in STABLE_PHASES

    def stance_mask(self) -> np.ndarray:
        m = np.ones(N_LEGS, dtype=bool)
        if self.swinging:
            m[self.leg] = False
        return m

    def ready_for_step(self, t_s: float) -> bool:
        """True when the controller should start the next step's shift (begin_step)."""
        return self.phase == Phase.LOAD and t_s - self.t_phase >= self.unload_s

    def elapsed(self, t_s: float) -> float:
        return t_s - self.t_phase

    # -- transitions ----------------------------------------------------------------------------
    def _enter(self, phase: Phase, t_s: float) -> None:
        if self.phase not in (Phase.STAND, Phase.STOP):
            dt = t_s - self.t_phase
            key = self.phase.value
            self.phase_time_s[key] = self.phase_time_s.get(key, 0.0) + dt
            if self.phase == Phase.LOAD:
                self.load_extra_s += max(0.0, dt - self.unload_s)
        self.phase = phase
        self.t_phase = t_s

    def begin_step(self, t_s: float, shift_s: float) -> None:
        """Start a step's COG shift lasting shift_s."""
        self.shift_s = shift_s
        self.reshifts = 0
        self._enter(Phase.SHIFT, t_s)

    def abort_swing(self, t_s: float) -> None:
        """Give up the swing's path: lower the foot until contact (REACH)."""
        if self.phase == Phase.SWING:
            self._enter(Phase.REACH, t_s)

    def begin_reflex(self, leg: int, t_s: float) -> None:
        """From WAIT: the leg due to swing reloads (LOAD), then `leg` steps out of the order."""
        self._last_leg = self.leg
        self.reflex_leg = leg
        self.reflex_steps += 1
        self._enter(Phase.LOAD, t_s)

    def stop(self, t_s: float, reason: str) -> None:
        self.reason = reason
        self._enter(Phase.STOP, t_s)

    def update(self, t_s: float, margin_ok: bool = True, contact: bool = False,
               swing_descending: bool = False) -> Phase | None:
        """Advance on time and events; returns the phase entered, or None if unchanged.

        margin_ok: the measured COM margin allows lift-off. contact: the swing foot feels ground.
        swing_descending: the swing foot is on its way down (an earlier contact is a collision,
        not a touch-down).
        """
        dt = t_s - self.t_phase
        ph = self.phase
        if ph == Phase.SHIFT and dt >= self.shift_s:
            self._enter(Phase.UNLOAD, t_s)
        elif ph == Phase.UNLOAD and dt >= self.unload_s:
            self._enter(Phase.WAIT, t_s)
        elif ph == Phase.WAIT:
            if margin_ok or dt >= self.wait_max_s:
                if not margin_ok:
                    self.wait_timeouts += 1
                    if self.reshifts < self.max_reshifts:
                        # shift again (the controller aims deeper into the triangle)
                        self.reshifts += 1
                        self.reshifts_total += 1
                        self._enter(Phase.SHIFT, t_s)
                        return Phase.SHIFT
                    self.stop(t_s, "the measured COM margin was not met before lift-off")
                    return Phase.STOP
                self._enter(Phase.SWING, t_s)
        elif ph == Phase.SWING:
            if contact and swing_descending:
                self.early_touchdowns += 1
                return self._touchdown(t_s)
            if dt >= self.swing_s:
                if contact:
                    return self._touchdown(t_s)
                self.late_touchdowns += 1
                self._enter(Phase.REACH, t_s)
        elif ph == Phase.REACH:
            if contact:
                return self._touchdown(t_s)
            if dt >= self.reach_max_s:
                self.missed_touchdowns += 1
                return self._touchdown(t_s)
        else:
            return None
        return self.phase if self.t_phase == t_s else None

    def _touchdown(self, t_s: float) -> Phase:
        self.steps += 1
        self._last_leg = self.leg
        if self.reflex_leg is not None:
            self.reflex_leg = None          # the leg that was due swings next
        else:
            self.index = (self.index + 1) % N_LEGS
        self._enter(Phase.LOAD, t_s)
        return Phase.LOAD
