"""Per-tick timing statistics in preallocated arrays (no allocation inside the tick).

lateness: wake-up time past the deadline; compute: supervisor + controller; io: driver read + write.
"""
from __future__ import annotations

import numpy as np


class TickStats:
    def __init__(self, capacity: int):
        self.lateness_s = np.zeros(capacity)
        self.compute_s = np.zeros(capacity)
        self.io_s = np.zeros(capacity)
        self.capacity = capacity
        self.n = 0
        self.missed = 0

    def record(self, lateness_s: float, compute_s: float, io_s: float = 0.0) -> None:
        i = self.n % self.capacity
        self.lateness_s[i] = lateness_s
        self.compute_s[i] = compute_s
        self.io_s[i] = io_s
        self.n += 1

    def _view(self, a: np.ndarray) -> np.ndarray:
        return a[: min(self.n, self.capacity)]

    def summary(self) -> dict:
        lat, comp, io = (self._view(a) for a in (self.lateness_s, self.compute_s, self.io_s))
        if lat.size == 0:
            lat = comp = io = np.zeros(1)
        p = lambda a, q: float(np.percentile(a, q))  # noqa: E731
        return {
            "ticks": self.n,
            "missed": self.missed,
            "lateness_p50_s": p(lat, 50), "lateness_p99_s": p(lat, 99), "lateness_max_s": float(lat.max()),
            "compute_p50_s": p(comp, 50), "compute_p99_s": p(comp, 99), "compute_max_s": float(comp.max()),
            "io_p50_s": p(io, 50), "io_p99_s": p(io, 99),
        }
