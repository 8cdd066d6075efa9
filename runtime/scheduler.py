"""Capture scheduler: asks the camera for a picture only when the body is stable, at most every
`min_interval_s` (the paper's 2 Hz), and only when the perception worker can take it."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass
class SchedulerStats:
    triggered: int = 0
    skipped_unstable: int = 0
    skipped_busy: int = 0


class CaptureScheduler:
    def __init__(self, min_interval_s: float = 0.5):
        if not min_interval_s > 0:
            raise ValueError(f"min_interval_s must be > 0, got {min_interval_s!r}")
        self.min_interval_s = min_interval_s
        self.last_capture_s: float | None = None
        self.stats = SchedulerStats()

    def due(self, t_s: float) -> bool:
        return self.last_capture_s is None or t_s - self.last_capture_s >= self.min_interval_s - 1e-9

    def should_capture(self, t_s: float, body_stable: bool, worker_free: bool) -> bool:
        """True when a picture should be taken now; the caller then calls captured(t_s)."""
        if not self.due(t_s):
            return False
        if not body_stable:
            self.stats.skipped_unstable += 1
            return False
        if not worker_free:
            self.stats.skipped_busy += 1
            return False
        return True

    def captured(self, t_s: float) -> None:
        self.last_capture_s = t_s
        self.stats.triggered += 1
