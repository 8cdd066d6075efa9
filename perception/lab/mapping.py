"""Offline mapping runs: carry a camera along a crawl trajectory, dead-reckon with drift, and map
with the robot's own frame-to-map pipeline (run_crawl), or align each frame from its true pose
(run_one_step, the ICP's own error).

Pure computation for evaluation and replay. The frame source is a callable (a simulated camera
at the true pose, or a log); the pipeline sees only the frames and the drifting guess.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from perception.clouds import FrameClouds
from perception.heightmap import FrameStats, HeightMap, TerrainMapper
from perception.poses import pose, rpy_matrix, tilt_of, with_tilt, yaw_of  # noqa: F401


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
    every step adds a little translation and heading noise. Roll and pitch come from the IMU's
    gravity reference, as on the robot (control.estimator takes them from the IMU quaternion):
    a per-run bias (accelerometer offsets, the IMU-to-body mounting), which the robot measures
    standing at the start pose that defines the map frame, a slow drift of that bias, and noise
    on every reading. imu_tilt=False integrates the per-frame tilt noise instead (an attitude
    without gravity reference, which drifts without bound)."""

    scale_sigma: float = 0.03        # per-run stride scale error (1 sigma)
    step_sigma_m: float = 0.0015     # per-frame translation noise (each axis)
    yaw_sigma_deg: float = 0.2       # per-frame heading noise
    tilt_sigma_deg: float = 0.1      # per-frame roll/pitch noise (integrated when imu_tilt is off)
    imu_tilt: bool = True
    imu_tilt_bias_sigma_deg: float = 0.1    # per-run roll and pitch bias (accelerometer, mount)
    imu_tilt_bias_walk_deg: float = 0.005   # its drift per frame (random walk; 0.04 deg a run)
    imu_tilt_noise_sigma_deg: float = 0.05  # per-reading roll and pitch noise
    imu_start_readings: int = 10            # readings averaged standing at the start pose
    yaw_rate_bias_sigma_deg_s: float = 0.0  # per-run heading-rate bias (gyro), 1 sigma

    @classmethod
    def none(cls) -> "DriftParams":
        return cls(0.0, 0.0, 0.0, 0.0, imu_tilt_bias_sigma_deg=0.0, imu_tilt_bias_walk_deg=0.0,
                   imu_tilt_noise_sigma_deg=0.0)


class DriftingOdometry:
    """Seeded noisy body-frame increments between consecutive true poses, and IMU tilt readings."""

    def __init__(self, seed: int, p: DriftParams = DriftParams()):
        self.rng = np.random.default_rng(seed)
        self.p = p
        self.scale = 1.0 + p.scale_sigma * float(self.rng.standard_normal())
        # a stream of its own, so a drift seed's increments do not depend on the IMU model
        self.imu_rng = np.random.default_rng([seed, 1])
        self.tilt_bias_rad = np.radians(p.imu_tilt_bias_sigma_deg) * self.imu_rng.standard_normal(2)
        self.yaw_rate_bias_rad_s = math.radians(p.yaw_rate_bias_sigma_deg_s) * float(
            self.imu_rng.standard_normal())

    def increment(self, T_prev: np.ndarray, T_next: np.ndarray, dt_s: float = 0.0) -> np.ndarray:
        p, r = self.p, self.rng
        D = np.linalg.inv(T_prev) @ T_next
        noise = pose(r.normal(0.0, p.step_sigma_m, 3),
                     np.radians([r.normal(0, p.tilt_sigma_deg), r.normal(0, p.tilt_sigma_deg),
                                 r.normal(0, p.yaw_sigma_deg)]))
        D = D.copy()
        D[:3, 3] *= self.scale
        D = D @ noise
        if self.yaw_rate_bias_rad_s:
            D = D @ pose((0.0, 0.0, 0.0), (0.0, 0.0, self.yaw_rate_bias_rad_s * dt_s))
        return D

    def tilt(self, T_true: np.ndarray) -> tuple[float, float] | None:
        """The IMU's (roll, pitch) at the true pose, or None without a gravity reference."""
        if not self.p.imu_tilt:
            return None
        roll, pitch = tilt_of(T_true)
        n = np.radians(self.p.imu_tilt_noise_sigma_deg) * self.imu_rng.standard_normal(2)
        return (roll + self.tilt_bias_rad[0] + n[0], pitch + self.tilt_bias_rad[1] + n[1])

    def advance(self) -> None:
        """One frame passes: the tilt bias drifts."""
        self.tilt_bias_rad = self.tilt_bias_rad + np.radians(
            self.p.imu_tilt_bias_walk_deg) * self.imu_rng.standard_normal(2)

    def start_tilt_offset(self, T_start: np.ndarray) -> np.ndarray:
        """IMU tilt minus the start pose's, averaged over the readings standing at the start
        (the map frame is that pose, so this is the bias the robot can measure)."""
        if not self.p.imu_tilt:
            return np.zeros(2)
        r = np.array([self.tilt(T_start) for _ in range(max(1, self.p.imu_start_readings))])
        return r.mean(axis=0) - np.array(tilt_of(T_start))


@dataclass
class MappingRun:
    t_s: np.ndarray
    true: np.ndarray                 # (K, 4, 4) true body poses
    estimate: np.ndarray             # with ICP
    dead_reckoning: np.ndarray       # the same noisy increments without correction
    stats: list[FrameStats] = field(default_factory=list)
    learned: list[tuple[float, float]] = field(default_factory=list)  # (scale, yaw rate) per frame
    pipeline: list[dict] = field(default_factory=list)   # run_crawl: the pipeline's stats per frame

    def position_errors(self) -> tuple[np.ndarray, np.ndarray]:
        """(with ICP, dead reckoning alone) position error of every frame, m."""
        return (np.linalg.norm(self.estimate[:, :3, 3] - self.true[:, :3, 3], axis=1),
                np.linalg.norm(self.dead_reckoning[:, :3, 3] - self.true[:, :3, 3], axis=1))


def run_crawl(true_poses: np.ndarray, t_s: np.ndarray, frame_source: Callable[[int, np.ndarray], object],
              pipeline, odometry: DriftingOdometry,
              progress: Callable[[int, int, FrameStats], None] | None = None) -> MappingRun:
    """Map along the trajectory with the robot's own frame-to-map pipeline
    (perception.worker.OnboardPipeline.process), playing the controller's part around it. The
    first pose is known (it defines the map frame).

    frame_source(k, T_true) gives frame k as a StereoFrame (a depth image, or a rectified pair,
    and the left image where visual odometry uses it). The controller's part is dead reckoning:
    each frame's guess is the last estimate moved by the odometry increment, corrected by the
    stride scale and heading-rate bias the pipeline learns (as the robot's estimator takes them
    from each result), with the IMU's roll and pitch. The pipeline sees the frames, the guesses
    and their times, never the true pose; dead reckoning alone is kept beside it uncorrected.
    """
    from types import SimpleNamespace

    K = len(true_poses)
    est = np.empty_like(true_poses)
    dr = np.empty_like(true_poses)
    run = MappingRun(t_s, true_poses, est, dr)
    cal = pipeline.calibrator
    T_est = true_poses[0].copy()
    T_dr = true_poses[0].copy()
    tilt_offset = odometry.start_tilt_offset(true_poses[0])
    for k in range(K):
        frame = frame_source(k, true_poses[k])
        T_guess = T_est
        if k > 0:
            dt = float(t_s[k] - t_s[k - 1])
            D = odometry.increment(true_poses[k - 1], true_poses[k], dt)
            odometry.advance()
            tilt = odometry.tilt(true_poses[k])
            T_dr = T_dr @ D
            T_guess = T_est @ (cal.apply(D, dt) if cal is not None else D)
            if tilt is not None:
                tilt = (tilt[0] - tilt_offset[0], tilt[1] - tilt_offset[1])
                T_dr = with_tilt(T_dr, tilt)
                T_guess = with_tilt(T_guess, tilt)
        job = SimpleNamespace(seq=k, t_capture_s=float(t_s[k]), pose_guess=T_guess,
                              K=frame.intrinsics.K, T_body_cam=frame.T_body_cam,
                              baseline_m=frame.baseline_m, prior=None)
        out = pipeline.process(job, depth=frame.depth_m, left=frame.left, right=frame.right)
        T_est = np.array(out.pose, float)
        st = pipeline.last_frame_stats
        run.pipeline.append(out.stats)
        if cal is not None:
            run.learned.append((cal.scale, cal.yaw_rate_rad_s))
        est[k], dr[k] = T_est, T_dr
        run.stats.append(st)
        if progress is not None:
            progress(k, K, st)
    return run


def run_one_step(true_poses: np.ndarray, t_s: np.ndarray,
                 frame_source: Callable[[int, np.ndarray], FrameClouds], mapper: TerrainMapper,
                 progress: Callable[[int, int, FrameStats], None] | None = None) -> MappingRun:
    """Evaluation only: each frame is aligned from its true pose (the ICP prior at the truth)
    against the map fused at the true poses of the frames before it, then fused at its own true
    pose. `estimate` holds those one-step alignments (the true pose where a frame was not
    aligned), so its error is the ICP's own error per frame, without the chain that carries it
    into the map and the next frames (deterministic, unlike the crawl's final error, which moves
    by several mm when anything changes a little)."""
    K = len(true_poses)
    est = true_poses.copy()
    run = MappingRun(t_s, true_poses, est, true_poses.copy())
    for k in range(K):
        clouds = frame_source(k, true_poses[k])
        st = mapper.align(clouds, true_poses[k])
        if st.accepted and st.icp is not None:
            est[k] = st.correction @ true_poses[k]
        st.fused_cells, st.gated_cells = mapper.fuse_frame(clouds, true_poses[k], st.timings_s)
        run.stats.append(st)
        if progress is not None:
            progress(k, K, st)
    return run


def one_step_errors(run: MappingRun, first: int = 10) -> dict:
    """Per-frame errors of a run_one_step run over its aligned frames: RMS and mean of the yaw
    error (deg), RMS of the horizontal and vertical error (m), and the yaw RMS over the first
    `first` aligned frames (the narrow views at the start of the board)."""
    aligned = [k for k, st in enumerate(run.stats) if st.accepted and st.icp is not None]
    if not aligned:
        return dict(frames=0, yaw_rms_deg=float("nan"), yaw_mean_deg=float("nan"),
                    yaw_rms_first_deg=float("nan"), xy_rms_m=float("nan"), z_rms_m=float("nan"))
    yaw = np.array([math.degrees(yaw_of(np.linalg.inv(run.true[k]) @ run.estimate[k]))
                    for k in aligned])
    d = np.array([run.estimate[k][:3, 3] - run.true[k][:3, 3] for k in aligned])
    return dict(frames=len(aligned), yaw_rms_deg=float(np.sqrt(np.mean(yaw ** 2))),
                yaw_mean_deg=float(yaw.mean()),
                yaw_rms_first_deg=float(np.sqrt(np.mean(yaw[:first] ** 2))),
                xy_rms_m=float(np.sqrt(np.mean(d[:, 0] ** 2 + d[:, 1] ** 2))),
                z_rms_m=float(np.sqrt(np.mean(d[:, 2] ** 2))))


def map_errors(hmap: HeightMap, true_heights: np.ndarray, region: np.ndarray | None = None) -> dict:
    """Height errors against truth on the confirmed cells (seen in min_count frames) and on the
    firm cells (confirmed from a second viewpoint: the measured cells the planner stands on),
    and the coverage of `region` (a mask) by each."""
    if true_heights.shape != hmap.shape:
        raise ValueError(f"truth {true_heights.shape} and map {hmap.shape} differ in shape")
    region = np.ones(hmap.shape, bool) if region is None else region

    def scores(H: np.ndarray) -> dict:
        known = np.isfinite(H)
        err = (H - true_heights)[known]
        if not err.size:
            return dict(rmse_m=float("nan"), median_abs_m=float("nan"), p95_abs_m=float("nan"),
                        known_cells=0, coverage=0.0)
        return dict(rmse_m=float(np.sqrt(np.mean(err ** 2))),
                    median_abs_m=float(np.median(np.abs(err))),
                    p95_abs_m=float(np.percentile(np.abs(err), 95)),
                    known_cells=int(known.sum()),
                    coverage=float(known[region].mean()) if region.any() else 0.0)

    out = scores(hmap.estimate())
    out["firm"] = scores(hmap.firm_heights())
    return out
