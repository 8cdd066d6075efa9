"""Pipelines the perception worker process runs on each frame: frame + pose guess in, corrected
pose and maps (heights, line-of-sight bound, cost) out. Pure computation; the process and the
shared-memory transport live in runtime.perception_proc.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace

import numpy as np

log = logging.getLogger(__name__)
CLOUD_POINTS = 5000     # the most points of a frame's logged cloud (every k-th coarse point)


@dataclass
class PipelineOutput:
    pose: np.ndarray
    accepted: bool
    maps: dict
    stats: dict = field(default_factory=dict)
    # telemetry records of this frame, [(kind, fields)], made here so the loop only forwards them
    records: list = field(default_factory=list)


def stage_durations(stats: dict) -> dict:
    """The stage durations of a pipeline's stats (keys ending in _s; rates end in _per_s)."""
    return {k: v for k, v in stats.items() if k.endswith("_s") and not k.endswith("_per_s")}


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


def _crop(mask: np.ndarray, window: int) -> tuple[slice, slice]:
    """The bounding box of a mask's cells, grown by a window so patches see their context."""
    ii, jj = np.nonzero(mask)
    m = window
    return (slice(max(ii.min() - m, 0), min(ii.max() + m + 1, mask.shape[0])),
            slice(max(jj.min() - m, 0), min(jj.max() + m + 1, mask.shape[1])))


def _same(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cell by cell: equal, or both NaN (inf equals inf)."""
    return (a == b) | (np.isnan(a) & np.isnan(b))


def _grown(box: tuple[slice, slice], r: int, shape) -> tuple[slice, slice]:
    return tuple(slice(max(b.start - r, 0), min(b.stop + r, n)) for b, n in zip(box, shape))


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
                              {"heights": self.heights, "bound": self.bound, "cost": cost,
                               "measured": self.heights},
                              {"points": int(ok.sum()), "fuse_s": time.perf_counter() - t0})


class OnboardPipeline:
    """The paper's onboard perception, one frame at a time.

    depth (ideal, or SGBM on the rendered pair) → coarse and fine clouds → ICP of the coarse
    cloud against the map from the dead-reckoning guess → fusion of the fine cloud and the
    line-of-sight bound → Fill-Terrain on the window the frame touched (or nothing, `fill=False`:
    the no-fill ablation ignores missing cells in the features) → cost map of that window.
    The returned height layer is the filled map (measured cells unchanged).
    """

    def __init__(self, map_spec, *, fill: bool = True, library_path: str | None = None,
                 window: int = 9, samples: int = 100, seed: int = 0, order: str = "priority",
                 margin_m: float = 0.06, mapper_params=None, cloud_params=None,
                 stereo_params=None, initial_map: dict | None = None, learn_odometry: bool = False,
                 visual_odometry: bool = False, fill_reach_m: float = 0.0,
                 min_count: int = 3):
        from perception.clouds import CloudParams
        from perception.heightmap import HeightMap, MapperParams, TerrainMapper

        self.spec = map_spec
        self.fill = fill
        self.fill_kwargs = dict(window=window, samples=samples, order=order)
        if not fill_reach_m >= 0:
            raise ValueError(f"fill_reach_m must be >= 0 (0: no limit), got {fill_reach_m}")
        self.fill_reach_m = float(fill_reach_m)
        self.seed = seed
        self.margin_cells = int(round(margin_m / map_spec.cell_m))
        self.cloud_params = cloud_params or CloudParams()
        self.stereo_params = stereo_params
        self.map = HeightMap(tuple(map_spec.shape), tuple(map_spec.origin_xy), map_spec.cell_m,
                             min_count=min_count)
        self.mapper = TerrainMapper(self.map, mapper_params or MapperParams())
        self.heights = np.full(map_spec.shape, np.nan)
        self.cost = np.full(map_spec.shape, np.nan)
        if initial_map is not None:
            # a restart: resume from the last maps sent, so the terrain behind the robot stays known
            self.map.seed(initial_map["measured"], initial_map["bound"])
            self.heights[...] = initial_map["heights"]
            self.cost[...] = initial_map["cost"]
        from perception.costmap import RADII_M, _radius_cells
        # a height change moves the cost of cells this far away (the largest feature square)
        self._cost_reach = max(_radius_cells(r, map_spec.cell_m) for r in RADII_M)
        self.library = None
        if fill:
            from perception.fill_terrain import prepare_library
            if not library_path:
                raise ValueError("Fill-Terrain needs a terrain library (library_path)")
            with np.load(library_path) as z:
                maps = [z[k] for k in sorted(z.files)]
            self.library = prepare_library(maps, window)
        self._matcher = None
        self.frames = 0
        # the odometry's stride scale and heading-rate bias, learnt from the accepted corrections;
        # the controller corrects its dead reckoning with them, so each guess starts from the
        # previous frame's pose through a calibrated increment (as in perception.mapping)
        self.calibrator = None
        if learn_odometry:
            from perception.odometry_calibration import OdometryCalibrator
            self.calibrator = OdometryCalibrator()
        self._T_prev: np.ndarray | None = None
        self._t_prev_s = 0.0
        # frames with a left image (a stereo pair): ICP starts from the last frame's pose moved by
        # the images' motion (perception.visual_odometry), as in perception.mapping
        self.vo = None
        if visual_odometry:
            from perception.visual_odometry import VisualOdometry
            self.vo = VisualOdometry()
        self._T_last: np.ndarray | None = None
        self.last_frame_stats = None      # the mapper's FrameStats of the last frame (evaluation)

    def warmup(self) -> None:
        from perception import heightmap
        from perception.costmap import cost_map
        heightmap.warmup()
        cost_map(np.zeros((40, 40)), self.spec.cell_m)
        if self.fill:
            from perception.fill_terrain import fill_terrain
            H = np.zeros((30, 30))
            H[10:15, 10:15] = np.nan
            fill_terrain(H, np.full(H.shape, np.inf), self.library, seed=0, **self.fill_kwargs)

    def _seed_prior(self, prior: dict) -> None:
        """Ground known without the camera (the plane under the start footprint), where unknown."""
        i0, i1, j0, j1 = prior["cells"]
        a, b, c = prior["plane"]
        s = self.spec
        X, Y = np.meshgrid(s.origin_xy[0] + s.cell_m * np.arange(i0, i1),
                           s.origin_xy[1] + s.cell_m * np.arange(j0, j1), indexing="ij")
        H = np.full(s.shape, np.nan)
        H[i0:i1, j0:j1] = a * X + b * Y + c
        H[np.isfinite(self.map.heights)] = np.nan
        self.map.seed(H, np.full(s.shape, np.inf), sigma_m=0.005)

    def _depth(self, job, depth, left, right, intr):
        if depth is not None:
            return depth
        from perception.stereo import StereoMatcher, StereoParams
        if self._matcher is None:
            self._matcher = StereoMatcher(self.stereo_params or StereoParams())
        return self._matcher.depth(left, right, intr.fx, job.baseline_m)

    def _window(self, fine_world: np.ndarray):
        """The map cells a frame touched, plus a margin: the region to refill and re-cost."""
        s = self.spec
        nx, ny = s.shape
        if fine_world.shape[0] == 0:
            return None
        lo = np.floor((fine_world[:, :2].min(axis=0) - s.origin_xy) / s.cell_m).astype(int) - self.margin_cells
        hi = np.ceil((fine_world[:, :2].max(axis=0) - s.origin_xy) / s.cell_m).astype(int) + self.margin_cells
        i0, j0 = max(lo[0], 0), max(lo[1], 0)
        i1, j1 = min(hi[0] + 1, nx), min(hi[1] + 1, ny)
        if i1 - i0 < 3 or j1 - j0 < 3:
            return None
        return slice(i0, i1), slice(j0, j1)

    def _visual_guess(self, job, left, depth, K) -> np.ndarray | None:
        """The last frame's pose moved by the images' motion since it, with the controller's
        (IMU) roll and pitch; None without a left image, a last pose or an accepted motion."""
        if self.vo is None:
            return None
        from perception.poses import tilt_of, with_tilt
        guess = np.asarray(job.pose_guess, float)
        D_guess = np.linalg.inv(self._T_last) @ guess if self._T_last is not None else np.eye(4)
        D = self.vo.increment(left, depth, K, job.T_body_cam, D_guess)
        if D is None or self._T_last is None:
            return None
        return with_tilt(self._T_last @ D, tilt_of(guess))

    def _learn(self, job, T: np.ndarray, st, measured: bool = False) -> dict:
        """Fold an accepted correction into the odometry calibration; its current values."""
        cal = self.calibrator
        if cal is None:
            return {}
        guess = np.asarray(job.pose_guess, float)
        if self._T_prev is not None and st.accepted and st.icp is not None:
            D = np.linalg.inv(self._T_prev) @ guess
            cal.update(self._T_prev, D, guess, T, st.icp, float(job.t_capture_s) - self._t_prev_s,
                       measured=measured)
        self._T_prev = np.array(T if st.accepted else guess, float)
        self._t_prev_s = float(job.t_capture_s)
        return {"odom_scale": cal.scale, "odom_yaw_rate_rad_per_s": cal.yaw_rate_rad_s}

    def _within_reach(self, win, body_xy) -> np.ndarray:
        """The window's cells within fill_reach_m of the body (horizontally)."""
        s = self.spec
        dx = s.origin_xy[0] + s.cell_m * np.arange(win[0].start, win[0].stop) - body_xy[0]
        dy = s.origin_xy[1] + s.cell_m * np.arange(win[1].start, win[1].stop) - body_xy[1]
        return dx[:, None] ** 2 + dy[None, :] ** 2 <= self.fill_reach_m ** 2

    def _fill_window(self, win, seq: int, body_xy=None) -> tuple[np.ndarray, int]:
        """The window's heights: measured cells, and the occluded cells filled (Fill-Terrain).

        Occluded cells are unknown cells a line of sight passed over; unknown cells no ray crossed
        are simply out of view and stay unknown rather than being invented. Every occluded cell
        of the window within fill_reach_m of the body (0: all) is filled afresh from the current
        measurements: the planner reads the map only a few steps ahead, and a cell further out
        is filled again, from more measurements, by the frames that see it once it is in reach
        (the others stay unknown meanwhile). (Keeping earlier fills
        whose 9 x 9 patch inputs had not changed halves the work but makes the filled cells
        worse: an earlier fill was conditioned on neighbours filled with less context;
        docs/terrain.md.)"""
        # a cell seen from one viewpoint only is not a measurement yet: it is filled like a shadow
        H = np.where(self.map.firm[win], self.map.heights[win], np.nan)
        filled = H.copy()
        if not self.fill:
            return filled, 0
        known = np.isfinite(H)
        B = self.map.bound[win]
        occluded = ~known & np.isfinite(B)
        if self.fill_reach_m > 0 and body_xy is not None:
            occluded &= self._within_reach(win, body_xy)
        if not (known.any() and occluded.any()):
            return filled, 0
        from perception.fill_terrain import fill_terrain
        sub = _crop(occluded, self.fill_kwargs["window"])
        Hs, Ks, Os = H[sub], known[sub], occluded[sub]
        U = np.maximum(B[sub], np.where(Ks, Hs, -np.inf))
        filled[sub] = fill_terrain(Hs, U, self.library, seed=self.seed + seq, mask=Os,
                                   **self.fill_kwargs)
        return filled, int(Os.sum())

    def _update_cost(self, win, filled: np.ndarray) -> int:
        """Store the window's heights and recompute the cost of every cell whose features they
        moved, over whole feature squares (the result is the whole map's cost_map, up to
        rounding). Returns the number of cells re-costed."""
        from perception.costmap import cost_map
        moved = ~_same(filled, self.heights[win])
        self.heights[win] = filled
        if not moved.any():
            return 0
        r = self._cost_reach
        ii, jj = np.nonzero(moved)
        box = (slice(win[0].start + ii.min(), win[0].start + ii.max() + 1),
               slice(win[1].start + jj.min(), win[1].start + jj.max() + 1))
        box = _grown(box, r, self.spec.shape)          # cells whose features see a moved cell
        self.changed_box = box                         # every height and cost this frame changed
        ext = _grown(box, r, self.spec.shape)          # ... and the cells their features see
        if not np.isfinite(self.heights[ext]).any():
            self.cost[box] = np.nan
            return 0
        c = cost_map(self.heights[ext], self.spec.cell_m, ignore_missing=not self.fill)
        inner = tuple(slice(b.start - e.start, b.stop - e.start) for b, e in zip(box, ext))
        self.cost[box] = c[inner]
        return (box[0].stop - box[0].start) * (box[1].stop - box[1].start)

    def process(self, job, depth=None, left=None, right=None) -> PipelineOutput:
        from firmware_iface.camera import CameraIntrinsics
        from perception.clouds import clouds_from_depth
        from perception.icp import transform_points

        t0 = time.perf_counter()
        tm = {}
        self.frames += 1
        prior = getattr(job, "prior", None)
        img = depth if depth is not None else left
        h, w = img.shape[:2]
        K = job.K
        intr = CameraIntrinsics(w, h, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
        d = self._depth(job, depth, left, right, intr)
        tm["stereo_s"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        cp = self.cloud_params
        matched = depth is None
        if cp.target_stride_px and not self.mapper.wants_frame_target(matched):
            # past the frame-to-frame start (or for matched depth), a target cloud is never used
            cp = replace(cp, target_stride_px=0)
        clouds = clouds_from_depth(d, intr, job.baseline_m, job.T_body_cam, cp,
                                   t_s=job.t_capture_s, seq=job.seq)
        clouds.matched = matched
        tm["clouds_s"] = time.perf_counter() - t1
        t1 = time.perf_counter()
        T_visual = self._visual_guess(job, left, d, K)
        if self.vo is not None and left is not None:
            tm["vo_s"] = time.perf_counter() - t1
        visual = T_visual is not None
        T_guess = T_visual if visual else job.pose_guess
        T, st = self.mapper.integrate(clouds, T_guess, visual=visual)
        self.last_frame_stats = st
        self._T_last = np.array(T if st.accepted else T_guess, float)
        odom = self._learn(job, T, st, measured=visual)
        prior_cells = None
        if prior:
            # after the frame is fused, so the camera's cells win and ICP never aligns to the prior
            self._seed_prior(prior)
            prior_cells = prior["cells"]
        for k, v in st.timings_s.items():
            tm[f"map_{k}"] = v
        win = None
        if st.accepted:
            win = self._window(transform_points(T @ clouds.T_body_cam, clouds.coarse))
        if prior_cells is not None:
            # the prior's own cells need heights and costs too: grow the window over them
            i0, i1, j0, j1 = prior_cells
            m = self.margin_cells
            if win is not None:
                i0, i1 = min(i0, win[0].start), max(i1, win[0].stop)
                j0, j1 = min(j0, win[1].start), max(j1, win[1].stop)
            nx, ny = self.spec.shape
            win = slice(max(i0 - m, 0), min(i1 + m, nx)), slice(max(j0 - m, 0), min(j1 + m, ny))
        filled_cells = 0
        cost_cells = 0
        self.changed_box = None
        if win is not None:
            t1 = time.perf_counter()
            filled, filled_cells = self._fill_window(win, job.seq, T[:2, 3])
            tm["fill_s"] = time.perf_counter() - t1
            t1 = time.perf_counter()
            cost_cells = self._update_cost(win, filled)
            tm["cost_s"] = time.perf_counter() - t1
        tm["total_s"] = time.perf_counter() - t0
        stats = {"accepted": bool(st.accepted), "reason": st.reason,
                 "correction_m": st.correction_m, "correction_deg": st.correction_deg,
                 "fused_cells": st.fused_cells, "filled_cells": filled_cells, "cost_cells": cost_cells,
                 "coarse_points": int(clouds.coarse.shape[0]), "fine_points": int(clouds.fine.shape[0]),
                 "icp_rmse_m": float(st.icp.rmse) if st.icp is not None else float("nan"),
                 "visual_odometry": visual,
                 **odom, **tm}
        return PipelineOutput(T, bool(st.accepted),
                              {"heights": self.heights, "bound": self.map.bound, "cost": self.cost,
                               "measured": self.map.firm_heights()},
                              stats, self._records(clouds, T if st.accepted else T_guess))

    def _records(self, clouds, T: np.ndarray) -> list:
        """The telemetry of a frame (docs/telemetry.md `cloud`, `map_update`): its coarse cloud
        (camera frame, float32, at most CLOUD_POINTS) at the world ← camera pose it was fused at,
        and the heights and costs of the cells it changed."""
        step = max(1, -(-clouds.coarse.shape[0] // CLOUD_POINTS))
        out = [("cloud", {"points": clouds.coarse[::step].astype(np.float32),
                          "T_world_cam": T @ clouds.T_body_cam})]
        box = self.changed_box
        if box is not None:
            out.append(("map_update", {
                "ij": [box[0].start, box[1].start], "shape": list(self.spec.shape),
                "cell_m": self.spec.cell_m, "origin_xy": list(self.spec.origin_xy),
                "heights": self.heights[box].astype(np.float32),
                "cost": self.cost[box].astype(np.float32)}))
        return out
