"""Onboard perception in the loop: capture scheduling, the perception worker, the map the
planner reads, and ICP corrections of the dead-reckoning estimate.

Called once per tick after the command went out (`on_tick`), so it never adds to the tick's
compute; in wall-clock mode it never blocks on the camera or the worker: a capture is triggered
in one tick and its frame handed to the worker in a later one, and a result costs a swap of
views, not a copy. In lockstep, a frame captured at sim time t has its result applied at
t + [perception] latency_budget_s, waiting in wall time if the camera or the worker is not done,
so runs are reproducible and honest about latency.

Only driver and camera data reach the controller this way: frames, the controller's own pose
estimate, and what the worker computes from them.
"""
from __future__ import annotations

import logging
import math
import time

import numpy as np

from firmware_iface.errors import CameraError
from perception.worker import stage_durations
from runtime.capture import InlineCapture
from runtime.config import Config
from runtime.perception_proc import FrameSpec, MapSpec, PerceptionWorker
from runtime.scheduler import CaptureScheduler

log = logging.getLogger(__name__)

PIPELINE = "perception.worker:OnboardPipeline"


def map_spec_for_course(cfg: Config) -> MapSpec:
    """The onboard map over [perception] map_x_m × map_y_m in the controller's world frame (the
    start pose); the defaults cover the simulated course. Configuration only: the robot's
    process never imports the simulator for it."""
    from runtime.config import ConfigError
    p = cfg.perception
    (x0, x1), (y0, y1) = p.map_x_m, p.map_y_m
    if not (x0 < x1 and y0 < y1):
        raise ConfigError(f"[perception] map_x_m / map_y_m: each must be (from, to) with from < to, "
                          f"got {tuple(p.map_x_m)} and {tuple(p.map_y_m)}")
    if not x0 < cfg.planner.goal_x_m <= x1:
        raise ConfigError(f"[perception] map_x_m {tuple(p.map_x_m)} does not hold [planner] "
                          f"goal_x_m = {cfg.planner.goal_x_m}")
    cell = p.cell_m
    nx = int(round((x1 - x0) / cell)) + 1
    ny = int(round((y1 - y0) / cell)) + 1
    return MapSpec((nx, ny), cell, (x0, y0))


class OnboardMapSource:
    """What the planner reads: the newest map from the worker. `ready` is False until a map has
    arrived, and again after a worker failure until a fresh map arrives."""

    def __init__(self, spec: MapSpec):
        from control.footholds import MapSnapshot
        self._Snapshot = MapSnapshot
        self.spec = spec
        nan = np.full(spec.shape, np.nan)
        self.snapshot = MapSnapshot(nan, spec.cell_m, tuple(spec.origin_xy), cost=nan.copy(),
                                    upper_bound=np.full(spec.shape, np.inf), version=0)
        self.measured = nan.copy()
        self.ready = False

    def latest(self):
        return self.snapshot

    @staticmethod
    def footprint_prior(spec: MapSpec, feet_world: np.ndarray, margin_m: float = 0.06,
                        ahead_m: float = 0.16, foot_radius_m: float = 0.01) -> dict:
        """The ground the robot stands on at start, from its own legs: the plane through the
        four feet, over their footprint plus `margin_m`, and `ahead_m` in front of the front
        feet (past where the camera's view begins). The body-mounted camera never sees under
        the body, so without this the first steps would have no map. It assumes the robot
        starts on level ground; the worker uses it only where the map is unknown. The cells are
        those whose centres lie inside that box (one row more reached past it onto a 12 cm
        board's first row, mapped flat and firm where the first frames had not matched it)."""
        lo = (feet_world[:, :2].min(axis=0) - margin_m - spec.origin_xy) / spec.cell_m
        hi = (feet_world[:, :2].max(axis=0) + np.array([ahead_m, margin_m]) - spec.origin_xy) / spec.cell_m
        i0, j0 = (int(v) for v in np.maximum(np.ceil(lo - 1e-9).astype(int), 0))
        i1, j1 = (int(v) for v in np.minimum(np.floor(hi + 1e-9).astype(int) + 1, spec.shape))
        A = np.column_stack([feet_world[:, 0], feet_world[:, 1], np.ones(len(feet_world))])
        a, b, c = np.linalg.lstsq(A, feet_world[:, 2] - foot_radius_m, rcond=None)[0]
        return {"cells": (i0, i1, j0, j1), "plane": (float(a), float(b), float(c))}

    def update(self, maps: dict) -> None:
        """Take a result's maps as they are (read-only views of a worker result slot): no copy in
        the tick. The worker never writes a slot while a view of it is alive, so a planner still
        reading the previous snapshot keeps a consistent map."""
        self.snapshot = self._Snapshot(maps["heights"], self.spec.cell_m,
                                       tuple(self.spec.origin_xy), cost=maps["cost"],
                                       upper_bound=maps["bound"], measured=maps["measured"],
                                       version=self.snapshot.version + 1)
        self.measured = maps["measured"]
        self.ready = True

    def detach(self) -> None:
        """Own copies of the current maps (before the shared memory goes away)."""
        s = self.snapshot
        self.snapshot = self._Snapshot(np.array(s.heights), s.cell_m, s.origin_xy,
                                       cost=None if s.cost is None else np.array(s.cost),
                                       upper_bound=None if s.upper_bound is None else np.array(s.upper_bound),
                                       version=s.version)
        self.measured = np.array(self.measured)
        self.snapshot.measured = self.measured


def pose_correction(T_corrected: np.ndarray, T_guess: np.ndarray, c_world: np.ndarray):
    """The world-frame correction C = T_corrected · T_guess⁻¹ as (shift, yaw) about c_world:
    points move p → Rz(yaw) (p − c) + c + shift (roll and pitch are the IMU's)."""
    C = T_corrected @ np.linalg.inv(T_guess)
    yaw = math.atan2(C[1, 0], C[0, 0])
    c, s = math.cos(yaw), math.sin(yaw)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    # C maps p to Rc p + tc; with Rc ≈ Rz: Rz (p - c) + c + (Rz c + tc - c)
    shift = Rz @ c_world + C[:3, 3] - c_world
    return shift, yaw


LOCKSTEP_HANG_TIMEOUT_S = 30.0


class OnboardPerception:
    """The capture scheduler, the camera capture and the perception worker, driven per tick.

    `pipeline` holds the worker pipeline's keyword arguments (runtime.assembly.pipeline_kwargs);
    `capture` is a capture source (runtime.capture protocol); None grabs `camera` inline.
    `controller` is the crawl, used only through its runtime interface (control.crawl.Crawl):
    `stable` (when to capture), `walking`, `pose_estimate()` (a frame's pose guess),
    `standing_feet(pose)` (the first map's footprint prior), `correct_pose(...)` and
    `calibrate_odometry(...)` (the map registration's results)."""

    def __init__(self, cfg: Config, camera, controller, map_source: OnboardMapSource,
                 lockstep: bool, pipeline: dict, hang_timeout_s: float = 2.0,
                 telemetry=None, capture=None, helper_cpus: set | None = None):
        c = cfg.camera
        if lockstep:
            # simulated time waits for the frame, so only a stuck worker is hung: a frame slowed
            # by a loaded machine restarting the worker made a lockstep run depend on the load
            hang_timeout_s = max(hang_timeout_s, LOCKSTEP_HANG_TIMEOUT_S)
        self.camera = camera
        self.capture = capture if capture is not None else InlineCapture(camera)
        self.ctl = controller
        self.maps = map_source
        self.lockstep = lockstep
        self.budget_s = cfg.perception.latency_budget_s
        self.camera_timeout_s = c.timeout_s
        self.scheduler = CaptureScheduler(0.5)
        self.worker = PerceptionWorker(FrameSpec(c.height, c.width), map_source.spec, PIPELINE,
                                       pipeline, hang_timeout_s=hang_timeout_s,
                                       nice=cfg.perception.helper_nice, cpus=helper_cpus)
        self._capturing: tuple | None = None     # (t_capture, pose_guess, wall trigger, prior)
        self._pending: dict[int, tuple] = {}     # seq -> (t_capture, pose_guess, wall trigger)
        self.latency_s: list[float] = []
        self.camera_s: list[float] = []          # trigger → frame in the worker's slot, wall
        # per result: (camera, hand-over and queues, worker, result transport), wall
        self.frame_parts_s: list[tuple] = []
        self.frame_cpu_s: list[tuple] = []       # per result: (render, worker) CPU time
        self.stage_s: dict[str, list] = {}
        self.corrections: list[dict] = []
        self.odom_scale: tuple[float, float] | None = None   # learnt (stride scale, yaw rate)
        self.frames = 0
        self.rejected = 0
        self.failures = 0
        self.camera_errors = 0
        self.frames_dropped = 0
        self._next_health_s = 0.0
        self._prior_sent = False
        self.reject_reasons: dict[str, int] = {}
        self.jit_compiled: list[str] = []       # kernels the worker compiled mid-frame (warm-up gaps)
        self.telemetry = telemetry     # a TelemetryWriter: frames and results, for replay
        # wall time of each on_tick, and what happened in it (preallocated: no growth per tick)
        n = cfg.loop.stats_capacity
        self.hook_s = np.zeros(n)
        self.hook_kind = np.zeros(n, np.uint8)   # bit 1: trigger, 2: frame handed over, 4: result
        self.hooks = 0
        self._kind = 0

    def start(self) -> "OnboardPerception":
        self.worker.start()
        self.capture.attach(*self.worker.frame_slot)
        return self

    def stop(self) -> None:
        self.maps.detach()
        self.worker.latest = None
        close = getattr(self.capture, "close", None)
        if close is not None and self.capture is not self.camera:
            close()
        self.worker.stop()

    # -- per tick -------------------------------------------------------------------------------
    def on_tick(self, t_s: float) -> None:
        w0 = time.perf_counter()
        self._kind = 0
        if t_s >= self._next_health_s:
            self._next_health_s = t_s + 0.1
            self._check_health(t_s)
        self._deliver(t_s)
        self._collect(t_s)
        # after a worker failure the crawl holds loaded on four feet until a fresh map arrives,
        # and calls that hold stable, so the restarted worker gets its picture
        body_stable = bool(self.ctl.stable)
        free = self.worker.free and self._capturing is None and not self.capture.busy
        if self.scheduler.should_capture(t_s, body_stable, free):
            self._trigger(t_s)
            self._deliver(t_s)            # an inline capture is ready at once
        k = self.hooks % self.hook_s.size
        self.hook_s[k] = time.perf_counter() - w0
        self.hook_kind[k] = self._kind
        self.hooks += 1

    def _check_health(self, t_s: float) -> None:
        cam = getattr(self.capture, "health", None)
        if cam is not None and cam() == "dead":
            self.camera_errors += 1
            log.error("camera capture process dead at t = %.2f s: restarting it", t_s)
            self._capturing = None
            self.capture.restart(wait=self.lockstep)
        h = self.worker.health()
        if h in ("ok", "starting"):
            return
        self.failures += 1
        log.error("perception worker %s at t = %.2f s: holding a four-foot stance, restarting", h, t_s)
        self.maps.ready = False           # the crawl finishes its swing and waits for a fresh map
        self._pending.clear()
        # the new worker resumes from the last maps it sent, which the map source still shows
        # (read from their result slot by the new process). In real time the loop keeps
        # ticking while it spawns and warms up; in lockstep the restart is waited for, so the
        # run stays reproducible
        self.worker.restart(wait=self.lockstep, resume=self.maps.latest().version > 0)

    def _trigger(self, t_s: float) -> None:
        wall0 = time.monotonic()
        guess = self.ctl.pose_estimate()       # the estimate at the trigger, as the frame's pose
        try:
            if not self.capture.trigger(t_s):
                return
        except CameraError as e:
            self.camera_errors += 1
            log.error("camera capture failed at t = %.2f s: %s", t_s, e)
            return
        prior = None
        if not self._prior_sent:
            feet = self.ctl.standing_feet(guess)
            prior = OnboardMapSource.footprint_prior(self.maps.spec, feet)
        self.scheduler.captured(t_s)
        self._capturing = (t_s, guess, wall0, prior)
        self._kind |= 1

    def _deliver(self, t_s: float) -> None:
        """Hand a triggered frame that has arrived in the slot to the worker (no copy)."""
        if self._capturing is None:
            return
        t_cap, guess, wall0, prior = self._capturing
        try:
            if self.lockstep and t_s + 1e-9 >= t_cap + self.budget_s:
                frame = self.capture.wait(self.camera_timeout_s)     # its result is due now
            else:
                frame = self.capture.poll()
        except CameraError as e:
            self.camera_errors += 1
            self._capturing = None
            log.error("camera capture triggered at t = %.2f s failed: %s", t_cap, e)
            return
        if frame is None:
            return
        self._capturing = None
        self.camera_s.append(time.monotonic() - wall0)
        seq = self.worker.submit(frame, guess, t_cap, prior=prior, in_slot=True)
        if seq is None:                       # the worker went away meanwhile (restarting)
            self.frames_dropped += 1
            return
        self._kind |= 2
        if self.telemetry is not None:
            # own copies: the slot is reused by the next capture, the writer encodes later
            cp = lambda a: None if a is None else np.array(a)  # noqa: E731
            self.telemetry.put("frame", t_cap, seq=seq, depth=cp(frame.depth_m), left=cp(frame.left),
                               right=cp(frame.right), K=frame.intrinsics.K, T_body_cam=frame.T_body_cam,
                               baseline_m=frame.baseline_m, pose_guess=guess, prior=prior)
        self._prior_sent = True
        render_cpu = getattr(self.capture, "render_cpu_s", None)       # the sim render process's
        self._pending[seq] = (t_cap, guess, wall0, self.camera_s[-1],
                              render_cpu[-1] if render_cpu else float("nan"))

    def _collect(self, t_s: float) -> None:
        if self.worker.in_flight is None:
            return
        res = None
        if self.lockstep:
            t_cap = self._pending[self.worker.in_flight][0]
            if t_s + 1e-9 >= t_cap + self.budget_s:
                res = self.worker.wait(self.worker.hang_limit_s)
                if res is None:
                    self._check_health(t_s)
                    return
        else:
            res = self.worker.poll()
        if res is None:
            return
        self._kind |= 4
        t_cap, guess, wall0, cam_s, cam_cpu = self._pending.pop(res.seq)
        # trigger → the cost map in the planner's hands (this tick), wall time; the worker's own
        # start and end split it into camera, hand-over (frame in the slot to the worker's
        # start), worker, and the result's transport
        now = time.monotonic()
        lat = now - wall0
        self.latency_s.append(lat)
        start = float(res.stats.get("started_wall", wall0 + cam_s))
        self.frame_parts_s.append((cam_s, start - wall0 - cam_s, res.t_done_wall_s - start,
                                   now - res.t_done_wall_s))
        self.frame_cpu_s.append((cam_cpu, float(res.stats.get("worker_cpu_s", float("nan")))))
        for k, v in stage_durations(res.stats).items():
            self.stage_s.setdefault(k, []).append(v)
        self.frames += 1
        if "jit_compiled" in res.stats:
            self.jit_compiled.extend(str(res.stats["jit_compiled"]).split())
        if not res.accepted:
            self.rejected += 1
            why = str(res.stats.get("reason", "?")).split(" (")[0]
            self.reject_reasons[why] = self.reject_reasons.get(why, 0) + 1
        else:
            if self.ctl.walking:
                shift, yaw = pose_correction(res.pose, guess, self.ctl.pose_estimate()[:3, 3].copy())
                self.ctl.correct_pose(shift, yaw, t_s)
                self.corrections.append({"t_s": t_s, "shift_m": shift.tolist(), "yaw_rad": yaw})
        if "odom_scale" in res.stats and self.ctl.calibrate_odometry(
                res.stats["odom_scale"], res.stats["odom_yaw_rate_rad_per_s"]):
            self.odom_scale = (res.stats["odom_scale"], res.stats["odom_yaw_rate_rad_per_s"])
        self.maps.update(res.maps)
        if self.telemetry is not None:
            # the maps only to a sink that shows them (the live view): the log stays small
            extra = {} if not getattr(self.telemetry, "wants_maps", False) else {
                "maps": {k: np.array(res.maps[k], np.float32) for k in ("heights", "cost")},
                "cell_m": self.maps.spec.cell_m, "origin_xy": list(self.maps.spec.origin_xy)}
            for kind, fields in res.records:      # the worker's cloud and map cells (small)
                self.telemetry.put(kind, t_s, seq=res.seq, t_capture_s=t_cap, **fields)
            self.telemetry.put("result", t_s, seq=res.seq, t_capture_s=t_cap, pose=res.pose,
                               accepted=res.accepted, stats=res.stats, **extra)

    def hook_summary(self) -> dict:
        """Wall time of on_tick (µs-level figures): all ticks, result ticks, trigger ticks."""
        n = min(self.hooks, self.hook_s.size)
        h, kind = self.hook_s[:n], self.hook_kind[:n]

        def stats(mask):
            v = h[mask] if n else np.zeros(0)
            if v.size == 0:
                return {"n": 0, "p50_s": float("nan"), "p99_s": float("nan"), "max_s": float("nan")}
            return {"n": int(v.size), "p50_s": float(np.median(v)), "p99_s": float(np.percentile(v, 99)),
                    "max_s": float(v.max())}
        return {"all": stats(np.ones(n, bool)), "result": stats((kind & 4) > 0),
                "trigger": stats((kind & 1) > 0), "handover": stats((kind & 2) > 0),
                "quiet": stats(kind == 0)}

    # -- report ---------------------------------------------------------------------------------
    def report(self) -> dict:
        lat = np.array(self.latency_s) if self.latency_s else np.array([np.nan])
        stages = {k: {"p50_s": float(np.median(v)), "p95_s": float(np.percentile(v, 95))}
                  for k, v in self.stage_s.items()}
        render = list(getattr(self.capture, "render_s", []))    # the sim render process's own time
        render_cpu = list(getattr(self.capture, "render_cpu_s", []))
        return {"frames": self.frames, "rejected": self.rejected,
                "reject_reasons": dict(self.reject_reasons), "worker_failures": self.failures,
                "worker_restarts": self.worker.restarts, "worker_jit_compiled": list(self.jit_compiled),
                "captures": self.scheduler.stats.triggered,
                "skipped_unstable": self.scheduler.stats.skipped_unstable,
                "skipped_busy": self.scheduler.stats.skipped_busy,
                "latency_p50_s": float(np.nanmedian(lat)), "latency_p95_s": float(np.nanpercentile(lat, 95)),
                "camera_p50_s": float(np.median(self.camera_s)) if self.camera_s else float("nan"),
                "camera_p95_s": float(np.percentile(self.camera_s, 95)) if self.camera_s else float("nan"),
                "render_p50_s": float(np.median(render)) if render else float("nan"),
                "render_p95_s": float(np.percentile(render, 95)) if render else float("nan"),
                "render_cpu_p50_s": float(np.median(render_cpu)) if render_cpu else float("nan"),
                "render_cpu_p95_s": float(np.percentile(render_cpu, 95)) if render_cpu else float("nan"),
                # where each frame's trigger → cost map time went: (camera, hand-over and queues,
                # worker, result transport) per result, in order
                "frame_parts_s": [list(p) for p in self.frame_parts_s],
                "frame_cpu_s": [list(p) for p in self.frame_cpu_s],
                "camera_errors": self.camera_errors, "frames_dropped": self.frames_dropped,
                "capture": type(self.capture).__name__,
                "stages": stages, "corrections": len(self.corrections),
                "odometry_scale": None if self.odom_scale is None else self.odom_scale[0],
                "odometry_yaw_rate_deg_s": None if self.odom_scale is None else math.degrees(self.odom_scale[1]),
                "hook": self.hook_summary()}
