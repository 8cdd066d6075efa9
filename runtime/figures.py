"""Report pictures drawn with OpenCV (no plotting dependency on the robot): the map against the
truth, and the estimated path against the true path (the paper's Fig. 10)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from perception.terrain_eval import colourise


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
