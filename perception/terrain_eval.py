"""Evaluation helpers for terrain modelling (Table I, Fig. 7): metrics, paired t-test, images.

Pure functions on arrays; the `rockstep eval-terrain` command does the walking, I/O and reporting.
"""
from __future__ import annotations

import math

import cv2
import numpy as np


def rmse(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> float:
    """Root mean squared error over mask (NaN if the mask is empty)."""
    m = mask & np.isfinite(truth)
    if not m.any():
        return float("nan")
    d = pred[m] - truth[m]
    return float(np.sqrt(np.mean(d * d)))


def _betacf(a: float, b: float, x: float) -> float:
    # Continued fraction of the incomplete beta function (modified Lentz).
    tiny = 1e-300
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 300):
        m2 = 2 * m
        aa = m * (b - m) * x / ((qam + m2) * (a + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        h *= d * c
        aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        de = d * c
        h *= de
        if abs(de - 1.0) < 1e-14:
            break
    return h


def _betainc(a: float, b: float, x: float) -> float:
    """Regularised incomplete beta I_x(a, b)."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    lbt = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log(1 - x)
    if x < (a + 1) / (a + b + 2):
        return math.exp(lbt) * _betacf(a, b, x) / a
    return 1.0 - math.exp(lbt) * _betacf(b, a, 1 - x) / b


def paired_t_test(a, b) -> tuple[float, float]:
    """Two-sided paired t-test of mean(a - b) = 0: (t, p). Runtime deps exclude scipy."""
    d = np.asarray(a, float) - np.asarray(b, float)
    n = d.size
    if n < 2:
        return float("nan"), float("nan")
    sd = d.std(ddof=1)
    if sd == 0:
        return (0.0, 1.0) if d.mean() == 0 else (math.copysign(math.inf, d.mean()), 0.0)
    t = d.mean() / (sd / math.sqrt(n))
    dof = n - 1
    p = _betainc(dof / 2.0, 0.5, dof / (dof + t * t))
    return float(t), float(p)


def colourise(H: np.ndarray, lo: float, hi: float, *, scale: int = 3,
              outline: np.ndarray | None = None, label: str = "") -> np.ndarray:
    """A BGR image of H[ix, iy] (x to the right, y up), viridis, NaN grey, +inf white, with the
    boundary of `outline` (a bool mask) drawn in blue and an optional label."""
    Hd = np.asarray(H, float)
    finite = np.isfinite(Hd)
    v = np.zeros(Hd.shape, np.uint8)
    if hi > lo:
        v[finite] = np.clip((Hd[finite] - lo) / (hi - lo) * 255.0, 0, 255).astype(np.uint8)
    img = cv2.applyColorMap(v.T[::-1].copy(), cv2.COLORMAP_VIRIDIS)
    img[np.isnan(Hd).T[::-1]] = (128, 128, 128)
    img[np.isposinf(Hd).T[::-1]] = (255, 255, 255)
    img = cv2.resize(img, (Hd.shape[0] * scale, Hd.shape[1] * scale), interpolation=cv2.INTER_NEAREST)
    if outline is not None and outline.any():
        m = cv2.resize(outline.T[::-1].astype(np.uint8), (img.shape[1], img.shape[0]),
                       interpolation=cv2.INTER_NEAREST)
        contours, _ = cv2.findContours(m, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(img, contours, -1, (255, 60, 0), 1)
    if label:
        cv2.rectangle(img, (0, 0), (img.shape[1], 18), (255, 255, 255), -1)
        cv2.putText(img, label, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    return img
