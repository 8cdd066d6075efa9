"""Real-time set-up of the service: CPU placement, SCHED_FIFO, mlockall, gc freeze, timer slack.

Every step is optional, and one that is not permitted (an unprivileged laptop, a container, a
one-core board) logs one warning and is skipped, so the same command runs anywhere. Each step
returns and records a one-word outcome ("ok", "off", "skipped") for STATUS and the logs.

Scheduling, affinity and timer slack are per thread on Linux: `setup_control_thread` runs inside
the control thread, so only that thread gets SCHED_FIFO and its core; `setup_process` moves the
main thread (and the threads it starts afterwards, which inherit it) to the other cores.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import gc
import logging
import os
import resource
import sys
import threading

from runtime.config import ConfigError, ServiceConfig

log = logging.getLogger(__name__)

MCL_CURRENT, MCL_FUTURE = 1, 2
PR_SET_TIMERSLACK, PR_GET_TIMERSLACK = 29, 30
# The GIL hand-over interval bounds how long a helper thread (telemetry writer) can delay the
# control thread once it wakes; CPython's default is 5 ms, more than two control periods.
SWITCH_INTERVAL_S = 0.0005

CAP_IPC_LOCK = 14      # exempts from RLIMIT_MEMLOCK

_libc = None


def has_capability(cap: int) -> bool:
    """Whether the process holds `cap` in its effective set (Linux /proc/self/status CapEff)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("CapEff:"):
                    return bool(int(line.split()[1], 16) >> cap & 1)
    except (OSError, ValueError):
        pass
    return False


def libc():
    global _libc
    if _libc is None:
        _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    return _libc


# After stop_timeout_s the service still sends limp commands, stops its worker and writes its
# summary: systemd's SIGKILL must not come before that.
STOP_MARGIN_S = 1.0


def check_config(svc: ServiceConfig, unit_paths=None) -> None:
    """Cross-key checks of [service] that the section's ranges cannot express, and the stop
    timeout against the systemd unit's TimeoutStopSec (installed, else shipped)."""
    from runtime import sdnotify
    if svc.loop_cpu >= 0 and svc.loop_cpu == svc.worker_cpu:
        raise ConfigError(f"[service] worker_cpu: {svc.worker_cpu} must differ from loop_cpu "
                          "(the perception worker would steal the control loop's core)")
    found = sdnotify.unit_timeout_stop_s(sdnotify.UNIT_PATHS if unit_paths is None else unit_paths)
    if found is not None and svc.stop_timeout_s + STOP_MARGIN_S > found[0]:
        raise ConfigError(f"[service] stop_timeout_s: {svc.stop_timeout_s} s (+ {STOP_MARGIN_S} s "
                          f"to go limp and exit) is beyond TimeoutStopSec={found[0]:g}s of "
                          f"{found[1]}: systemd would kill the controller before it is limp")


class RealTime:
    """Applies the [service] real-time settings and remembers what each step achieved."""

    def __init__(self, svc: ServiceConfig):
        self.svc = svc
        self.outcome: dict[str, str] = {}
        # The cores the process may use, taken before any pinning: threads inherit their
        # creator's (narrowed) mask, so asking later from the control thread would be wrong.
        try:
            self.allowed = set(os.sched_getaffinity(0))
        except OSError:
            self.allowed = set(range(os.cpu_count() or 1))

    def _skip(self, step: str, why: str) -> str:
        log.warning("real-time: %s skipped: %s", step, why)
        self.outcome[step] = "skipped"
        return "skipped"

    def _ok(self, step: str, what: str) -> str:
        log.info("real-time: %s", what)
        self.outcome[step] = "ok"
        return "ok"

    # -- CPU placement --------------------------------------------------------------------------
    def cpus(self) -> tuple[set[int] | None, set[int] | None]:
        """(loop cores, other cores), None where not pinned, limited to the cores we may use."""
        allowed = self.allowed
        svc = self.svc
        loop = {svc.loop_cpu} if svc.loop_cpu >= 0 else None
        if svc.worker_cpu >= 0:
            other = {svc.worker_cpu}
        elif loop is not None:
            other = set(allowed) - loop
        else:
            other = None
        if loop is not None and not loop <= allowed:
            return None, None
        if other is not None and not (other and other <= allowed):
            other = None
        return loop, other

    def worker_cpus(self) -> set[int] | None:
        """The cores a perception worker (or any helper process) should be pinned to."""
        return self.cpus()[1]

    def pin(self, step: str, cpus: set[int] | None, pid: int = 0) -> str:
        """Pin the calling thread (pid 0) or a process to `cpus`."""
        svc = self.svc
        if svc.loop_cpu < 0 and svc.worker_cpu < 0:
            self.outcome[step] = "off"
            return "off"
        if cpus is None:
            return self._skip(step, f"loop_cpu {svc.loop_cpu} / worker_cpu {svc.worker_cpu} do not "
                                    f"fit the cores available {sorted(self.allowed)}")
        try:
            os.sched_setaffinity(pid, cpus)
        except OSError as e:
            return self._skip(step, f"sched_setaffinity({sorted(cpus)}): {e.strerror}")
        return self._ok(step, f"{step} on cores {sorted(cpus)}")

    # -- per-process steps ----------------------------------------------------------------------
    def setup_process(self) -> dict[str, str]:
        """Main thread: move off the loop's core, shorten the GIL hand-over."""
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        loop, other = self.cpus()
        if self.svc.loop_cpu < 0:
            # an unpinned loop thread inherits the main thread's mask: leave it whole
            self.outcome["main affinity"] = "off"
        else:
            self.pin("main affinity", other if loop is not None else None)
        return self.outcome

    def lock_memory(self) -> str:
        """mlockall(MCL_CURRENT | MCL_FUTURE), only where future allocations cannot then fail."""
        step = "mlockall"
        if not self.svc.mlock:
            self.outcome[step] = "off"
            return "off"
        soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
        # With MCL_FUTURE and a finite limit, any later mmap beyond it fails (numpy would raise
        # MemoryError mid-run), so a finite limit is a reason to skip, not to try.
        if soft != resource.RLIM_INFINITY and not has_capability(CAP_IPC_LOCK):
            return self._skip(step, f"RLIMIT_MEMLOCK is {soft} bytes; the unit sets "
                                    "LimitMEMLOCK=infinity")
        if libc().mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
            return self._skip(step, os.strerror(ctypes.get_errno()))
        return self._ok(step, "memory locked (mlockall current + future)")

    def freeze_gc(self) -> str:
        step = "gc freeze"
        if not self.svc.gc_freeze:
            self.outcome[step] = "off"
            return "off"
        gc.collect()
        gc.freeze()
        return self._ok(step, f"gc frozen with {gc.get_freeze_count()} objects")

    # -- control-thread steps -------------------------------------------------------------------
    def setup_control_thread(self) -> dict[str, str]:
        """Call from inside the control thread, before its loop starts."""
        loop, _ = self.cpus()
        if self.svc.loop_cpu < 0:
            self.outcome["loop affinity"] = "off"
        else:
            self.pin("loop affinity", loop)
        self.set_timer_slack()
        self.set_fifo()
        return self.outcome

    def set_timer_slack(self) -> str:
        step = "timer slack"
        ns = self.svc.timer_slack_ns
        if ns == 0:
            self.outcome[step] = "off"
            return "off"
        if libc().prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(ns), 0, 0, 0) != 0:
            return self._skip(step, os.strerror(ctypes.get_errno()))
        return self._ok(step, f"timer slack {ns} ns")

    def set_fifo(self) -> str:
        step = "SCHED_FIFO"
        prio = self.svc.rt_priority
        if prio == 0:
            self.outcome[step] = "off"
            return "off"
        try:
            # RESET_ON_FORK: a process started from the control thread (a perception worker)
            # must not inherit its real-time priority
            os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(prio))
        except OSError as e:
            soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
            return self._skip(step, f"priority {prio}: {e.strerror} (RLIMIT_RTPRIO {soft}; the "
                                    "unit sets LimitRTPRIO; with it, EPERM means the kernel's RT "
                                    "group scheduling gives this cgroup no real-time budget)")
        return self._ok(step, f"control thread SCHED_FIFO priority {prio}")

    def summary(self) -> str:
        return ", ".join(f"{k} {v}" for k, v in self.outcome.items())


class HelperThreads:
    """SCHED_FIFO one level below the calling (control) thread for this process's threads whose
    names start with `prefix` (the crawl's planner thread), polled from the control thread.

    The control thread's RESET_ON_FORK leaves the threads it starts at the normal scheduler, on
    its core. There a planner thread holding the GIL when the FIFO tick wakes is a priority
    inversion: the tick waits for the GIL, and the planner, to hand it over, waits behind every
    other process on that core. One level below, the planner still never preempts the tick, but
    runs (and releases the GIL) as soon as the tick waits. Nothing happens while the calling
    thread is not SCHED_FIFO (rt_priority 0, or not permitted)."""

    def __init__(self, prefix: str, every_ticks: int = 250):
        self.prefix = prefix
        self.every_ticks = every_ticks
        self.raised: dict[int, int] = {}          # native thread id -> priority given
        self._calls = 0

    def poll(self) -> int:
        """Cheap enough for a tick: looks every `every_ticks` calls until a thread was raised."""
        self._calls += 1
        if self.raised or (self._calls - 1) % self.every_ticks:
            return 0
        return self.raise_now()

    def raise_now(self) -> int:
        if os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK != os.SCHED_FIFO:
            return 0
        prio = os.sched_getparam(0).sched_priority - 1
        if prio < 1:
            return 0
        n = 0
        for t in threading.enumerate():
            tid = t.native_id
            if not t.name.startswith(self.prefix) or tid is None or tid in self.raised:
                continue
            try:
                os.sched_setscheduler(tid, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(prio))
            except OSError as e:
                log.warning("thread %s left at the normal scheduler: %s", t.name, e.strerror)
                self.raised[tid] = 0
                continue
            self.raised[tid] = prio
            n += 1
            log.info("thread %s: SCHED_FIFO priority %d (below the control thread)", t.name, prio)
        return n


def timer_slack_ns() -> int:
    """The calling thread's timer slack (for tests and diagnostics)."""
    return int(libc().prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0))
