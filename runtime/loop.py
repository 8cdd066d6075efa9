"""The fixed-rate control loop: read → supervise → control → write, at absolute deadlines.

Lateness is how far past its deadline a tick woke (wall clock only; lockstep ticks are never late).
Compute is the supervisor and controller's wall time; io is the driver's read and write. A tick that ends
past the next deadline counts as missed, and the schedule skips ahead instead of bunching up.
A tick's CPU is its own thread's CPU time from the wake-up to the end of the per-tick hook (what load
on a shared machine does not add to): a tick over one period of it is the code's, not the host's.

Python's cyclic garbage collector does not run inside a tick: automatic collection is off while the
loop runs (objects alive at its start are frozen), and the young generation is collected between
ticks, after the hook, when the count of new objects calls for it; older generations wait for the
end of the run (a young collection takes ~0.1-0.3 ms, an older one 1-2 ms and more: a missed period).
"""
from __future__ import annotations

import gc
import logging
import sys
import threading
import time
from collections import Counter
from typing import Callable, Protocol

import numpy as np

from firmware_iface.driver import RobotDriver
from firmware_iface.errors import CommandRejected, DriverError, DriverTimeout
from firmware_iface.messages import JointCommand, RobotState
from runtime.clock import Clock
from runtime.safety import Mode, Supervisor
from runtime.stats import TickStats

log = logging.getLogger(__name__)

MISS_CAUSES = ("wake-up", "catch-up", "read", "compute", "write", "hook")
CPU_PARTS = ("read", "compute", "write", "hook")   # wall time of each, in a tick over its CPU budget


class LoopStats(TickStats):
    """TickStats, and for every tick that ran into a later period (its missed deadlines) where
    its time went: woken late by the OS or the GIL (wake-up), the simulator's catch-up in the
    clock's idle hook ending past the deadline (catch-up), the driver read, the supervisor and
    controller (compute), the write, and the per-tick hook (perception, telemetry, evaluation)."""

    def __init__(self, capacity: int, miss_capacity: int = 1 << 14, period_s: float = 0.002):
        super().__init__(capacity)
        self.misses = np.zeros((miss_capacity, 2 + len(MISS_CAUSES)))   # tick, behind, causes
        self.n_miss = 0
        self.others: Counter = Counter()     # (cause, thread, where) seen at overrunning ticks
        self.period_s = period_s
        self.cpu_s = np.zeros(capacity)      # each tick's own thread CPU time
        self.over = np.zeros((miss_capacity, 3 + len(CPU_PARTS)))  # tick, cpu, to command, wall parts
        self.n_over = 0                      # ticks whose own CPU time exceeded one period
        self.gc_young = 0                    # young collections between ticks
        self.gc_s = 0.0                      # ... their total and largest time
        self.gc_max_s = 0.0

    def record_others(self, cause: str) -> None:
        """What the process's other threads were running just after an overrunning tick (the
        innermost Python frame of each): a diagnostic, off unless ControlLoop.trace_misses."""
        me = threading.get_ident()
        names = {t.ident: t.name for t in threading.enumerate()}
        for ident, frame in sys._current_frames().items():
            if ident != me:
                code = frame.f_code
                where = "/".join(code.co_filename.split("/")[-2:]) + ":" + code.co_name
                self.others[(cause, names.get(ident, "?"), where)] += 1

    def record_miss(self, tick: int, behind: int, parts: tuple) -> None:
        i = self.n_miss % self.misses.shape[0]
        self.misses[i, 0] = tick
        self.misses[i, 1] = behind
        self.misses[i, 2:] = parts
        self.n_miss += 1

    def record_cpu(self, tick: int, cpu_s: float, to_command_s: float, parts: tuple) -> None:
        """A tick's own CPU time: all of it, and the part up to its command (read and controller;
        the rest is the write and the hook), and its parts' wall times."""
        self.cpu_s[tick % self.capacity] = cpu_s
        if cpu_s > self.period_s:
            i = self.n_over % self.over.shape[0]
            self.over[i, 0], self.over[i, 1], self.over[i, 2] = tick, cpu_s, to_command_s
            self.over[i, 3:] = parts
            self.n_over += 1

    def cpu_summary(self) -> dict:
        """The ticks' own CPU time: percentiles, the largest, how many exceeded one period, and
        for those (at most 20, the largest first) the tick, its CPU time, the CPU time up to its
        command (read + controller) and its parts' wall time (preemption adds to those, not to
        the CPU times)."""
        c = self._view(self.cpu_s)
        if c.size == 0:
            c = np.zeros(1)
        rows = self.over[:min(self.n_over, self.over.shape[0])]
        worst = rows[np.argsort(-rows[:, 1])[:20]]
        return {"tick_cpu_p50_s": float(np.percentile(c, 50)),
                "tick_cpu_p99_s": float(np.percentile(c, 99)),
                "tick_cpu_max_s": float(c.max()),
                "ticks_over_period": self.n_over,
                "over_period": [{"tick": int(r[0]), "cpu_s": float(r[1]), "cpu_to_command_s": float(r[2]),
                                 **{k: float(v) for k, v in zip(CPU_PARTS, r[3:])}} for r in worst],
                "gc_young": self.gc_young, "gc_total_s": self.gc_s, "gc_max_s": self.gc_max_s}

    def miss_attribution(self) -> dict:
        """Per cause, the overrunning ticks it dominated, the deadlines they missed, and its
        median time (s) in those ticks (NaN where it dominated none)."""
        rows = self.misses[:min(self.n_miss, self.misses.shape[0])]
        out = {"ticks": int(rows.shape[0]), "missed": int(rows[:, 1].sum()), "by_cause": {},
               "median_s": {}}
        if rows.shape[0] == 0:
            return out
        top = np.argmax(rows[:, 2:], axis=1)
        for k, cause in enumerate(MISS_CAUSES):
            sel = top == k
            out["by_cause"][cause] = {"ticks": int(sel.sum()), "missed": int(rows[sel, 1].sum())}
            out["median_s"][cause] = float(np.median(rows[sel, 2 + k])) if sel.any() else float("nan")
        return out

    def summary(self) -> dict:
        out = {**super().summary(), **self.cpu_summary(), "missed_by": self.miss_attribution()}
        if self.others:
            out["missed_by"]["other_threads"] = [
                {"cause": c, "thread": t, "where": w, "ticks": n}
                for (c, t, w), n in self.others.most_common(12)]
        return out


class RateLimitedLog:
    """Logs the first occurrence at once, then at most one line per interval with the count of
    those suppressed: an unplugged port must not flood the journal from a 500 Hz loop."""

    def __init__(self, logger: logging.Logger, interval_s: float = 1.0):
        self.logger, self.interval_s = logger, interval_s
        self._next: dict[str, float] = {}
        self._held: dict[str, int] = {}

    def error(self, key: str, msg: str, *args) -> None:
        now = time.monotonic()
        if now < self._next.get(key, 0.0):
            self._held[key] = self._held.get(key, 0) + 1
            return
        held = self._held.pop(key, 0)
        self.logger.error(msg + (f" ({held} more since the last report)" if held else ""), *args)
        self._next[key] = now + self.interval_s


class Controller(Protocol):
    done: bool

    def step(self, state: RobotState, t_s: float) -> JointCommand: ...


class ControlLoop:
    trace_misses = False      # diagnostic: note what the other threads run at each overrun
    gc_young_objects = 700    # collect the young generation between ticks past this count (gc's default)
    gc_slack_s = 0.0008       # ... on the wall clock only with this long left before the next deadline
    gc_force_factor = 8       # ... and regardless past this many times the count

    def __init__(self, clock: Clock, driver: RobotDriver, controller: Controller,
                 supervisor: Supervisor, rate_hz: float = 500.0, stats_capacity: int = 1 << 20,
                 on_tick: Callable[[int, RobotState | None, JointCommand], None] | None = None):
        self.clock = clock
        self.driver = driver
        self.controller = controller
        self.supervisor = supervisor
        self.period_s = 1.0 / rate_hz
        self.stats = LoopStats(stats_capacity, period_s=self.period_s)
        self.on_tick = on_tick
        self.read_timeouts = 0
        self.driver_errors = 0
        self.ticks = 0
        self.wall_s = 0.0
        self._stop = False
        self._prepared = False
        self._errors = RateLimitedLog(log)

    def stop(self) -> None:
        """Ask the loop to end after the current tick (safe from a signal handler)."""
        self._stop = True

    def decide(self, state: RobotState | None) -> JointCommand:
        sup = self.supervisor
        if sup.reading_ok(state):
            try:
                return sup.accept(self.controller.step(state, state.t_s))
            except Exception as e:  # a controller bug must not leave the motors on a stale setpoint
                log.exception("controller failed")
                sup.rejected(f"controller raised {type(e).__name__}: {e}")
        return sup.fallback()

    def send(self, cmd: JointCommand) -> JointCommand:
        try:
            self.driver.write(cmd)
        except CommandRejected as e:
            self.supervisor.rejected(str(e))
            cmd = self.supervisor.fallback()
            self.driver.write(cmd)
        except DriverError as e:
            self.driver_errors += 1
            self._errors.error("write", "driver write failed: %s", e)
        return cmd

    def prepare(self) -> None:
        """Collect and freeze start-up garbage now (it can take a while), e.g. before arming the
        motors, so that the first command follows the arm within the firmware's watchdog."""
        if not self._prepared:
            gc.collect()
            gc.freeze()      # start-up objects never get scanned again
            self._prepared = True

    def collect_young(self, next_deadline: float) -> None:
        """Between ticks: the young generation's collection when its count calls for it and (on
        the wall clock) there is time for it before the next deadline."""
        n = gc.get_count()[0]
        if n < self.gc_young_objects:
            return
        if self.clock.realtime and n < self.gc_force_factor * self.gc_young_objects and \
                next_deadline - self.clock.now() < self.gc_slack_s:
            return
        g0 = time.perf_counter()
        gc.collect(0)
        took = time.perf_counter() - g0
        st = self.stats
        st.gc_young += 1
        st.gc_s += took
        st.gc_max_s = max(st.gc_max_s, took)

    def run(self, duration_s: float | None = None) -> TickStats:
        clock, period = self.clock, self.period_s
        self.prepare()
        gc_was_enabled = gc.isenabled()
        gc.disable()                 # collected between ticks (collect_young), never inside one
        thread_time = time.thread_time
        wall0 = time.perf_counter()
        t0 = clock.now()
        k = 0
        n_max = None if duration_s is None else int(round(duration_s / period))
        try:
            while not self._stop and (n_max is None or self.ticks < n_max):
                k += 1
                deadline = t0 + k * period
                clock.sleep_until(deadline)
                cpu0 = thread_time()
                c0 = time.perf_counter()
                lateness = c0 - deadline if clock.realtime else 0.0
                try:
                    state = self.driver.read()
                except DriverTimeout:
                    self.read_timeouts += 1
                    state = None
                except DriverError as e:
                    self.driver_errors += 1
                    self._errors.error("read", "driver read failed: %s", e)
                    state = None
                c1 = time.perf_counter()
                cmd = self.decide(state)
                c2 = time.perf_counter()
                cpu_cmd = thread_time() - cpu0
                cmd = self.send(cmd)
                c3 = time.perf_counter()
                self.stats.record(lateness, c2 - c1, (c1 - c0) + (c3 - c2))
                if self.on_tick is not None:
                    self.on_tick(self.ticks, state, cmd)
                cpu = thread_time() - cpu0
                self.stats.record_cpu(self.ticks, cpu, cpu_cmd, (c1 - c0, c2 - c1, c3 - c2,
                                                        time.perf_counter() - c3))
                self.ticks += 1
                if clock.realtime:
                    c4 = clock.now()
                    behind = int((c4 - t0) / period) - k
                    if behind > 0:
                        self.stats.missed += behind
                        k += behind
                        # the catch-up's own overrun counts as late wake-up's part, not twice
                        over = min(max(getattr(clock, "idle_end_s", deadline) - deadline, 0.0), lateness)
                        parts = (lateness - over, over, c1 - c0, c2 - c1, c3 - c2, c4 - c3)
                        self.stats.record_miss(self.ticks - 1, behind, parts)
                        if self.trace_misses:
                            self.stats.record_others(MISS_CAUSES[int(np.argmax(parts))])
                if getattr(self.controller, "done", False) and self.supervisor.mode != Mode.HOLD:
                    break
                self.collect_young(t0 + (k + 1) * period)
        finally:
            self.wall_s = time.perf_counter() - wall0
            if gc_was_enabled:
                gc.enable()
            gc.unfreeze()
            self._prepared = False
        return self.stats
