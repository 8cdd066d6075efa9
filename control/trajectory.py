"""Smooth interpolation primitives shared by body, foot and joint trajectories."""
from __future__ import annotations

import numpy as np


def min_jerk(s: float) -> tuple[float, float]:
    """Minimum-jerk blend of phase s ∈ [0, 1]: (position fraction, d fraction / d s)."""
    s = min(max(s, 0.0), 1.0)
    return (10 * s**3 - 15 * s**4 + 6 * s**5, 30 * s**2 - 60 * s**3 + 30 * s**4)


def blend(a: np.ndarray, b: np.ndarray, s: float, duration_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-jerk move from a to b at phase s over duration_s: (value, rate per second)."""
    f, df = min_jerk(s)
    return a + (b - a) * f, (b - a) * df / duration_s
