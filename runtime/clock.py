"""Clocks of the control loop: WallClock (absolute real-time deadlines) and SimClock (lockstep).

WallClock sleeps to just before each absolute deadline and spins the rest, so lateness does not
accumulate. SimClock has no wall time at all: reaching a deadline advances the simulation to it.
"""
from __future__ import annotations

import abc
import time
from typing import Callable


class Clock(abc.ABC):
    @abc.abstractmethod
    def now(self) -> float: ...

    @abc.abstractmethod
    def sleep_until(self, deadline_s: float) -> None: ...

    @property
    def realtime(self) -> bool:
        return False


class WallClock(Clock):
    """Real time. An optional idle hook runs first in each wait (a simulator catching up to the
    deadline runs there, so its cost shows as lateness if it cannot keep up, not as compute)."""

    def __init__(self, spin_s: float = 0.0003, idle: Callable[[float], None] | None = None):
        self.spin_s = spin_s
        self.idle = idle
        self.idle_end_s = 0.0        # when the last idle hook returned (perf_counter)

    def now(self) -> float:
        return time.perf_counter()

    def sleep_until(self, deadline_s: float) -> None:
        if self.idle is not None:
            self.idle(deadline_s)
            self.idle_end_s = time.perf_counter()
        remaining = deadline_s - time.perf_counter()
        if remaining > self.spin_s:
            time.sleep(remaining - self.spin_s)
        while time.perf_counter() < deadline_s:
            pass

    @property
    def realtime(self) -> bool:
        return True


class SimClock(Clock):
    """Lockstep time, counted in whole periods so that it never drifts: now() is ticks × period,
    and reaching a deadline advances every hook by exactly the whole periods up to it."""

    def __init__(self, period_s: float, advance: Callable[[float], None] | None = None):
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s!r}")
        self.period_s = float(period_s)
        self.ticks = 0
        self._hooks: list[Callable[[float], None]] = [advance] if advance else []

    def add_hook(self, advance: Callable[[float], None]) -> None:
        self._hooks.append(advance)

    def now(self) -> float:
        return self.ticks * self.period_s

    def sleep_until(self, deadline_s: float) -> None:
        n = int(round(deadline_s / self.period_s)) - self.ticks
        if n > 0:
            for hook in self._hooks:
                hook(n * self.period_s)
            self.ticks += n
