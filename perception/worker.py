"""Pipelines the perception worker process runs on each frame: frame + pose guess in, corrected
pose and maps (heights, line-of-sight bound, cost) out. Pure computation; the process and the
shared-memory transport live in runtime.perception_proc.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np


@dataclass
class PipelineOutput:
    pose: np.ndarray
    accepted: bool
    maps: dict
    stats: dict = field(default_factory=dict)


def depth_to_points_cam(depth: np.ndarray, K: np.ndarray, step: int = 1) -> np.ndarray:
    """(N, 3) camera-frame points of the valid (finite) pixels of a depth image, every `step` px."""
    d = depth[::step, ::step]
    h, w = d.shape
    v, u = np.mgrid[0:h, 0:w]
    u = u * step
    v = v * step
    ok = np.isfinite(d)
    z = d[ok].astype(np.float64)
    x = (u[ok] - K[0, 2]) * z / K[0, 0]
    y = (v[ok] - K[1, 2]) * z / K[1, 1]
    return np.ascontiguousarray(np.stack([x, y, z], axis=1))


def transform(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ T[:3, :3].T + T[:3, 3]


class DeadReckoningPipeline:
    """Fuses each frame at the controller's pose guess, without ICP (a baseline and a diagnostic):
    the newest observation of a cell replaces the old one; the pose is returned unchanged."""

    def __init__(self, map_spec, step: int = 2):
        self.spec = map_spec
        self.step = step
        self.heights = np.full(map_spec.shape, np.nan)
        self.bound = np.full(map_spec.shape, np.inf)

    def warmup(self) -> None:
        pass

    def process(self, job, depth=None, left=None, right=None) -> PipelineOutput:
        t0 = time.perf_counter()
        if depth is None:
            raise ValueError("DeadReckoningPipeline needs a depth image")
        pts = transform(job.pose_guess @ job.T_body_cam, depth_to_points_cam(depth, job.K, self.step))
        ix = np.round((pts[:, 0] - self.spec.origin_xy[0]) / self.spec.cell_m).astype(np.int64)
        iy = np.round((pts[:, 1] - self.spec.origin_xy[1]) / self.spec.cell_m).astype(np.int64)
        nx, ny = self.spec.shape
        ok = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        frame = np.full(self.spec.shape, -np.inf)
        np.maximum.at(frame, (ix[ok], iy[ok]), pts[ok, 2])
        seen = np.isfinite(frame)
        self.heights[seen] = frame[seen]
        cost = np.where(np.isfinite(self.heights), 0.0, 1.0)
        return PipelineOutput(job.pose_guess.copy(), True,
                              {"heights": self.heights, "bound": self.bound, "cost": cost},
                              {"points": int(ok.sum()), "fuse_s": time.perf_counter() - t0})
