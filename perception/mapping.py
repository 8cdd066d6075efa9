"""Offline mapping runs: carry a camera along a crawl trajectory, dead-reckon with drift, fuse.

Pure computation for evaluation and replay. The frame source is a callable (a simulated camera
at the true pose, or a log); the mapper sees only the clouds and the drifting guess.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from perception.clouds import FrameClouds
from perception.heightmap import FrameStats, HeightMap, TerrainMapper


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def pose(xyz, rpy=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rpy_matrix(*rpy)
    T[:3, 3] = xyz
    return T


@dataclass(frozen=True)
class CrawlParams:
    """A statically stable crawl seen from the body: advance, stop, take a picture, repeat."""

    start_x_m: float = -0.3          # the first frame, the map's only anchor, sees the board edge
    length_m: float = 1.5
    speed_mps: float = 0.04          # LittleDog's vendor crawl, about 4 cm/s
    frame_period_s: float = 0.5      # a picture at every stop, 2 Hz as in the paper
    body_height_m: float = 0.14      # hips above the mean ground under the body
    sway_m: float = 0.015            # lateral COG shift towards the support triangle
    sway_period_s: float = 2.4       # one crawl cycle of four swings
    tilt_deg: float = 1.0            # body roll/pitch wobble amplitude
    yaw_deg: float = 1.0             # heading wander amplitude


def crawl_poses(ground_z: Callable[[np.ndarray, np.ndarray], np.ndarray],
                p: CrawlParams = CrawlParams()) -> tuple[np.ndarray, np.ndarray]:
    """(times (K,), true body poses (K, 4, 4)) at the crawl's stops.

    Height and pitch follow the mean ground under the front and hind halves of the body.
    """
    n = int(round(p.length_m / (p.speed_mps * p.frame_period_s))) + 1
    t = np.arange(n) * p.frame_period_s
    x = p.start_x_m + np.minimum(t * p.speed_mps, p.length_m)
    w = 2 * math.pi / p.sway_period_s
    a = math.radians(p.tilt_deg)
    poses = np.empty((n, 4, 4))
    ys = np.linspace(-0.06, 0.06, 5)
    for k in range(n):
        y = p.sway_m * math.sin(w * t[k])
        front = float(np.mean(ground_z(np.full(5, x[k] + 0.09), y + ys)))
        hind = float(np.mean(ground_z(np.full(5, x[k] - 0.09), y + ys)))
        pitch = -math.atan2(front - hind, 0.18) + a * math.sin(0.7 * w * t[k])
        roll = a * math.sin(w * t[k] + 1.0)
        yaw = math.radians(p.yaw_deg) * math.sin(0.31 * w * t[k])
        z = 0.5 * (front + hind) + p.body_height_m
        poses[k] = pose((x[k], y, z), (roll, pitch, yaw))
    return t, poses


@dataclass(frozen=True)
class DriftParams:
    """Dead reckoning along the planned trajectory: feet slip, so progress is mis-scaled, and
    every step adds a little translation and heading noise."""

    scale_sigma: float = 0.03        # per-run stride scale error (1 sigma)
    step_sigma_m: float = 0.0015     # per-frame translation noise (each axis)
    yaw_sigma_deg: float = 0.2       # per-frame heading noise
    tilt_sigma_deg: float = 0.1      # per-frame roll/pitch noise


class DriftingOdometry:
    """Seeded noisy body-frame increments between consecutive true poses."""

    def __init__(self, seed: int, p: DriftParams = DriftParams()):
        self.rng = np.random.default_rng(seed)
        self.p = p
        self.scale = 1.0 + p.scale_sigma * float(self.rng.standard_normal())

    def increment(self, T_prev: np.ndarray, T_next: np.ndarray) -> np.ndarray:
        p, r = self.p, self.rng
        D = np.linalg.inv(T_prev) @ T_next
        noise = pose(r.normal(0.0, p.step_sigma_m, 3),
                     np.radians([r.normal(0, p.tilt_sigma_deg), r.normal(0, p.tilt_sigma_deg),
                                 r.normal(0, p.yaw_sigma_deg)]))
        D = D.copy()
        D[:3, 3] *= self.scale
        return D @ noise


@dataclass
class MappingRun:
    t_s: np.ndarray
    true: np.ndarray                 # (K, 4, 4) true body poses
    estimate: np.ndarray             # with ICP
    dead_reckoning: np.ndarray       # the same noisy increments without correction
    stats: list[FrameStats] = field(default_factory=list)

    def position_errors(self) -> tuple[np.ndarray, np.ndarray]:
        """(with ICP, dead reckoning alone) position error of every frame, m."""
        return (np.linalg.norm(self.estimate[:, :3, 3] - self.true[:, :3, 3], axis=1),
                np.linalg.norm(self.dead_reckoning[:, :3, 3] - self.true[:, :3, 3], axis=1))


def run_crawl(true_poses: np.ndarray, t_s: np.ndarray, frame_source: Callable[[int, np.ndarray], FrameClouds],
              mapper: TerrainMapper, odometry: DriftingOdometry,
              progress: Callable[[int, int, FrameStats], None] | None = None) -> MappingRun:
    """Map along the trajectory. The first pose is known (it defines the map frame)."""
    K = len(true_poses)
    est = np.empty_like(true_poses)
    dr = np.empty_like(true_poses)
    run = MappingRun(t_s, true_poses, est, dr)
    T_est = true_poses[0].copy()
    T_dr = true_poses[0].copy()
    for k in range(K):
        if k > 0:
            D = odometry.increment(true_poses[k - 1], true_poses[k])
            T_dr = T_dr @ D
            T_est = T_est @ D
        clouds = frame_source(k, true_poses[k])
        T_est, st = mapper.integrate(clouds, T_est)
        est[k], dr[k] = T_est, T_dr
        run.stats.append(st)
        if progress is not None:
            progress(k, K, st)
    return run


def map_errors(hmap: HeightMap, true_heights: np.ndarray, region: np.ndarray | None = None) -> dict:
    """Height RMSE on known (visible) cells against truth, and coverage of `region` (a mask)."""
    if true_heights.shape != hmap.shape:
        raise ValueError(f"truth {true_heights.shape} and map {hmap.shape} differ in shape")
    H = hmap.estimate()
    known = np.isfinite(H)
    err = (H - true_heights)[known]
    region = np.ones(hmap.shape, bool) if region is None else region
    if not err.size:
        return dict(rmse_m=float("nan"), median_abs_m=float("nan"), p95_abs_m=float("nan"),
                    known_cells=0, coverage=0.0)
    return dict(rmse_m=float(np.sqrt(np.mean(err ** 2))),
                median_abs_m=float(np.median(np.abs(err))),
                p95_abs_m=float(np.percentile(np.abs(err), 95)),
                known_cells=int(known.sum()),
                coverage=float(known[region].mean()) if region.any() else 0.0)
