"""Report pictures drawn with OpenCV (no plotting dependency on the robot): the map against the
truth, and the estimated path against the true path (the paper's Fig. 10)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from perception.lab.terrain_eval import colourise


def _truth_grid(terrain, shape, cell_m, origin_xy) -> np.ndarray:
    X, Y = np.meshgrid(origin_xy[0] + cell_m * np.arange(shape[0]),
                       origin_xy[1] + cell_m * np.arange(shape[1]), indexing="ij")
    return terrain.height_at(X, Y)


def map_vs_truth(path: Path, heights: np.ndarray, measured: np.ndarray, terrain, cell_m: float,
                 origin_xy, scale: int = 2) -> Path:
    """Three panels: true heights, the robot's map (measured + filled; grey = unknown, with the
    filled cells outlined), and the error on known cells."""
    truth = _truth_grid(terrain, heights.shape, cell_m, origin_xy)
    lo, hi = float(np.nanmin(truth)), float(np.nanmax(truth))
    filled = np.isfinite(heights) & ~np.isfinite(measured)
    err = np.abs(heights - truth)
    panels = [colourise(truth, lo, hi, scale=scale, label="true height"),
              colourise(heights, lo, hi, scale=scale, outline=filled,
                        label="onboard map (blue outline: filled by Fill-Terrain)"),
              colourise(err, 0.0, 0.02, scale=scale, label="|map - truth|, 0..2 cm")]
    img = np.vstack([np.pad(p, ((0, 4), (0, 0), (0, 0)), constant_values=255) for p in panels])
    cv2.imwrite(str(path), img)
    return path


def path_figure(path: Path, terrain, est_xy: np.ndarray, true_xy: np.ndarray, cell_m: float,
                origin_xy, shape, scale: int = 2) -> Path:
    """The true path (white) and the estimated path (red) over the true height map; jumps in the
    estimate are where an ICP correction was blended in."""
    truth = _truth_grid(terrain, shape, cell_m, origin_xy)
    img = colourise(truth, float(np.nanmin(truth)), float(np.nanmax(truth)), scale=scale,
                    label="path: true (white) and estimated (red)")
    h = img.shape[0]

    def px(xy):
        u = (np.asarray(xy)[:, 0] - origin_xy[0]) / cell_m * scale
        v = h - 1 - (np.asarray(xy)[:, 1] - origin_xy[1]) / cell_m * scale
        return np.stack([u, v], axis=1).round().astype(np.int32)

    if len(true_xy) > 1:
        cv2.polylines(img, [px(true_xy)], False, (255, 255, 255), 2, cv2.LINE_AA)
    if len(est_xy) > 1:
        cv2.polylines(img, [px(est_xy)], False, (40, 40, 230), 1, cv2.LINE_AA)
    cv2.imwrite(str(path), img)
    return path


def _canvas(w: int, h: int, title: str) -> np.ndarray:
    img = np.full((h, w, 3), 255, np.uint8)
    cv2.putText(img, title, (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def histogram(path: Path, values_s: np.ndarray, title: str, bins: int = 40,
              w: int = 640, h: int = 300) -> Path:
    """A histogram of durations in µs, log-count bars, with p50 / p99 / max in the title."""
    v = np.asarray(values_s, float) * 1e6
    v = v[np.isfinite(v)]
    if v.size == 0:
        v = np.zeros(1)
    p50, p99, vmax = np.percentile(v, 50), np.percentile(v, 99), v.max()
    img = _canvas(w, h, f"{title}: p50 {p50:.0f} us, p99 {p99:.0f} us, max {vmax:.0f} us (n={v.size})")
    hi = max(np.percentile(v, 99.9), 1e-9)
    counts, edges = np.histogram(np.clip(v, 0, hi), bins=bins, range=(0, hi))
    x0, y0, x1, y1 = 50, 30, w - 10, h - 30
    logc = np.log10(counts + 1)
    top = max(logc.max(), 1e-9)
    bw = (x1 - x0) / bins
    for i, c in enumerate(logc):
        bh = int((y1 - y0) * c / top)
        cv2.rectangle(img, (int(x0 + i * bw), y1 - bh), (int(x0 + (i + 1) * bw) - 1, y1), (180, 110, 40), -1)
    cv2.line(img, (x0, y1), (x1, y1), (0, 0, 0), 1)
    for frac in (0.0, 0.5, 1.0):
        x = int(x0 + frac * (x1 - x0))
        cv2.putText(img, f"{frac * hi:.0f}", (x - 10, y1 + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    cv2.putText(img, "log count", (2, y0 + 10), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1)
    cv2.imwrite(str(path), img)
    return path


def stage_bars(path: Path, stages: dict, title: str, w: int = 640) -> Path:
    """Horizontal bars of each stage's p50 (filled) and p95 (outline), in ms."""
    names = list(stages)
    h = 40 + 22 * max(len(names), 1)
    img = _canvas(w, h, title)
    top = max([v["p95_s"] for v in stages.values()] + [1e-9]) * 1e3
    x0, x1 = 170, w - 70
    for i, name in enumerate(names):
        y = 34 + 22 * i
        p50, p95 = stages[name]["p50_s"] * 1e3, stages[name]["p95_s"] * 1e3
        cv2.putText(img, name, (6, y + 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
        cv2.rectangle(img, (x0, y + 2), (int(x0 + (x1 - x0) * p50 / top), y + 16), (60, 160, 60), -1)
        cv2.rectangle(img, (x0, y + 2), (int(x0 + (x1 - x0) * p95 / top), y + 16), (0, 90, 0), 1)
        cv2.putText(img, f"{p50:.1f}/{p95:.1f}", (x1 + 4, y + 13), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1)
    cv2.imwrite(str(path), img)
    return path


def footholds_on_cost(path: Path, cost: np.ndarray, feet_xy: np.ndarray, cell_m: float, origin_xy,
                      scale: int = 2) -> Path:
    """Stance footholds (red dots) over the cost map (0 dark .. 1 bright; grey unknown)."""
    img = colourise(cost, 0.0, 1.0, scale=scale, label="footholds over the cost map")
    h = img.shape[0]
    for x, y in np.asarray(feet_xy).reshape(-1, 2):
        u = int(round((x - origin_xy[0]) / cell_m * scale))
        v = int(round(h - 1 - (y - origin_xy[1]) / cell_m * scale))
        cv2.circle(img, (u, v), 2, (30, 30, 230), -1)
    cv2.imwrite(str(path), img)
    return path
