"""Assembly of the robot's stack from a config and a rig: the adapters from configuration
sections to each component's parameters, the map sources, the Fill-Terrain library, and the
stack itself (Stack), which `rockstep serve`, `rockstep run --driver serial|can` and `rockstep
run --sim` all run. Each part is built here, one way."""
from __future__ import annotations

import logging
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from runtime import config

log = logging.getLogger(__name__)


# -- adapters: configuration to each component's parameters ---------------------------------------
# One table per component: its parameter <- a configuration key ("section.key") or a function
# of the configuration. A parameter the table sets takes its default from the configuration,
# which declares it once (runtime/config.py); tests/runtime/test_adapters.py checks that a
# component's own default, where it keeps one for standalone use, is the configuration's.
Source = str | Callable[[config.Config], Any]


def value(cfg: config.Config, source: Source):
    """A table entry's value in cfg."""
    if callable(source):
        return source(cfg)
    section, key = source.split(".")
    return getattr(getattr(cfg, section), key)


def _radians(key: str) -> Callable[[config.Config], float]:
    return lambda cfg: math.radians(value(cfg, key))


def adapt(cls, table: dict[str, Source], cfg: config.Config, **extra):
    """cls built from cfg through its table (and `extra`, parameters that are not configuration)."""
    return cls(**{name: value(cfg, src) for name, src in table.items()}, **extra)


CRAWL_PARAMS: dict[str, Source] = {
    "body_height_m": "gait.body_height_m", "stand_s": "control.stand_s", "swing_s": "gait.swing_s",
    "shift_s": "gait.shift_s", "load_s": "gait.load_s", "body_speed_m_s": "gait.body_speed_m_s",
    "climb_speed_m_s": "gait.climb_speed_m_s", "body_accel_m_s2": "gait.body_accel_m_s2",
    "step_height_m": "gait.step_height_m", "lift_wait_s": "gait.lift_wait_s",
    "lift_margin_frac": "gait.lift_margin_frac", "reach_depth_m": "gait.reach_depth_m",
    "max_roll_rad": _radians("gait.max_roll_deg"), "goal_x_m": "planner.goal_x_m",
    "stability_margin_m": "planner.stability_margin_m", "stride_m": "gait.stride_m",
    "rough_height_m": "gait.rough_height_m", "rough_stride_m": "gait.rough_stride_m",
    "rough_swing_s": "gait.rough_swing_s", "rough_body_accel_m_s2": "gait.rough_body_accel_m_s2",
    "rough_shift_s": "gait.rough_shift_s",
}
PLANNER_PARAMS: dict[str, Source] = {
    "stride_m": "gait.stride_m", "horizon_steps": "planner.horizon_steps",
    "search_radius_m": "planner.search_radius_m", "candidate_step_m": "planner.candidate_step_m",
    "stability_margin_m": "planner.stability_margin_m", "kinematic_weight": "planner.kinematic_weight",
    "beam_width": "planner.beam_width", "body_height_m": "gait.body_height_m",
    "goal_x_m": "planner.goal_x_m", "max_roll_rad": _radians("gait.max_roll_deg"),
}
FOOTHOLD_WEIGHTS: dict[str, Source] = {
    "max_slope": "planner.max_slope", "max_drop_m": "planner.max_drop_m",
    "firm_footholds": "planner.firm_footholds",
    # no-fill: the ablation without terrain modelling leaves unknown cells out of the foothold
    # features too, not only out of the perception cost map
    "ignore_missing": lambda cfg: cfg.perception.mode == "no-fill",
}
CLOUD_PARAMS: dict[str, Source] = {
    "coarse_stride_px": "perception.coarse_stride_px", "fine_stride_px": "perception.fine_stride_px",
    "min_range_m": "camera.min_range_m",
    "max_range_m": lambda cfg: min(cfg.camera.max_range_m, cfg.perception.map_max_range_m),
    "disparity_sigma_px": "perception.disparity_sigma_px",
}
STEREO_PARAMS: dict[str, Source] = {
    "num_disparities": "perception.stereo_num_disparities",
    "min_disparity": "perception.stereo_min_disparity", "block_size": "perception.stereo_block_size",
    "lr_max_diff_px": "perception.stereo_lr_max_diff_px",
    "uniqueness_pct": "perception.stereo_uniqueness_pct",
    "texture_min_std": "perception.stereo_texture_min_std", "min_range_m": "camera.min_range_m",
    "max_range_m": "camera.max_range_m", "mode": "perception.stereo_mode",
    "edge_max_jump_px": "perception.stereo_edge_max_jump_px",
    "edge_step_px": "perception.stereo_edge_step_px",
    "near_strip": "perception.stereo_near_strip",
    "near_strip_min_px": "perception.stereo_near_strip_min_px",
    "pad_left": "perception.stereo_pad_left", "near_pass": "perception.stereo_near_pass",
}
ICP_PARAMS: dict[str, Source] = {     # the frame-to-map ICP (MapperParams.icp)
    "max_dist_m": "perception.icp_max_dist_m", "max_tangent_m": "perception.icp_max_tangent_m",
    "kernel_m": "perception.icp_kernel_m", "max_iterations": "perception.icp_max_iterations",
    "weak_ratio": "perception.icp_weak_ratio", "prior_sigma_m": "perception.icp_prior_sigma_m",
    "prior_sigma_rad": _radians("perception.icp_prior_sigma_deg"),
    "residual_sigma_m": "perception.icp_residual_sigma_m",
    "prior_tilt_sigma_rad": _radians("perception.icp_prior_tilt_sigma_deg"),
}
FUSION_PARAMS: dict[str, Source] = {
    "gate_sigma": "perception.fusion_gate_sigma", "gate_floor_m": "perception.fusion_gate_floor_m",
    "bound_stride": "perception.bound_stride",
}
MAPPER_PARAMS: dict[str, Source] = {
    "fusion": lambda cfg: fusion_params(cfg), "icp": lambda cfg: icp_params(cfg),
    "jump_gate_m": "perception.jump_gate_m", "jump_gate_deg": "perception.jump_gate_deg",
    "target_max_slope": "perception.icp_target_max_slope",
    "target_normal_radius": "perception.icp_target_normal_radius",
    "f2f_frames": "perception.icp_f2f_frames",
    "f2f_max_residual_m": "perception.icp_f2f_max_residual_m",
    "f2f_stereo": "perception.icp_f2f_stereo",
    "vo_prior_sigma_m": "perception.icp_vo_prior_sigma_m",
    "vo_prior_sigma_rad": _radians("perception.icp_vo_prior_sigma_deg"),
}


def crawl_params(cfg: config.Config):
    from control.crawl_params import CrawlParams
    return adapt(CrawlParams, CRAWL_PARAMS, cfg)


def planner_params(cfg: config.Config):
    from control.planner import PlannerParams
    return adapt(PlannerParams, PLANNER_PARAMS, cfg)


def foothold_weights(cfg: config.Config):
    from control.footholds import FootholdWeights
    return adapt(FootholdWeights, FOOTHOLD_WEIGHTS, cfg)


def cloud_params(cfg: config.Config):
    from perception.clouds import CloudParams
    return adapt(CloudParams, CLOUD_PARAMS, cfg)


def stereo_params(cfg: config.Config):
    from perception.stereo import StereoParams
    return adapt(StereoParams, STEREO_PARAMS, cfg)


def icp_params(cfg: config.Config):
    from perception.icp import IcpParams
    return adapt(IcpParams, ICP_PARAMS, cfg)


def fusion_params(cfg: config.Config):
    from perception.heightmap import FusionParams
    return adapt(FusionParams, FUSION_PARAMS, cfg)


def mapper_params(cfg: config.Config, icp_enabled: bool = True):
    from perception.heightmap import MapperParams
    return adapt(MapperParams, MAPPER_PARAMS, cfg, icp_enabled=icp_enabled)


# -- the crawl ------------------------------------------------------------------------------------
def build_crawl(cfg: config.Config, map_source, threaded_planner: bool | None = None):
    """The crawl controller from the [planner], [gait] and [control] sections.

    Lockstep plans at the touch-down tick itself (deterministic; that tick's time is the plan's,
    reported apart); real time plans in a worker thread so no tick waits for it.
    """
    if threaded_planner is None:
        threaded_planner = cfg.loop.clock == "wall"
    from control.crawl import Crawl
    from firmware_iface.messages import JointLimits
    from firmware_iface.robot import BODY

    c = cfg.control
    lim = JointLimits.littledog()
    return Crawl(crawl_params(cfg), planner_params(cfg), cfg.gait.leg_order, map_source,
                 BODY.total_mass_kg, c.kp, c.kd, lim.q_min, lim.q_max, lim.tau_max,
                 threaded_planner=threaded_planner, weights=foothold_weights(cfg),
                 hip_motor_max=lim.hip_motor_tau_max)


def oracle_map_source(terrain):
    """The true map as a map source; terrain cost from perception.costmap when it is available."""
    from control.footholds import MapSnapshot, StaticMapSource
    cost = None
    try:
        from perception.costmap import cost_map
    except ImportError:
        log.info("perception.costmap not available: foothold terms only")
    else:
        cost = cost_map(terrain.heights, terrain.cell_m)
    return StaticMapSource(MapSnapshot(np.asarray(terrain.heights, float), terrain.cell_m,
                                       tuple(terrain.origin_xy), cost=cost, version=1))



# -- the Fill-Terrain library -----------------------------------------------------------------------
def library_file(cfg: config.Config, progress=None) -> Path:
    """The Fill-Terrain library: the file [fill] library_path names (the robot: read, never
    generated, so its process needs no simulator), else the generator's, built once and cached."""
    if cfg.fill.library_path:
        return check_library(cfg)
    return generated_library(cfg, progress)


def check_library(cfg: config.Config) -> Path:
    """[fill] library_path as a readable library of height maps, or a ConfigError naming it."""
    path = Path(cfg.fill.library_path).expanduser()
    try:
        with np.load(path) as z:
            maps = [z[k] for k in z.files]
    except (OSError, ValueError) as e:
        raise config.ConfigError(f"[fill] library_path: {path} is not a terrain library file "
                                 f"({type(e).__name__}: {e}); build one with `rockstep terrain "
                                 f"library --out FILE`") from None
    if not maps or any(m.ndim != 2 or m.dtype.kind != "f" for m in maps):
        raise config.ConfigError(f"[fill] library_path: {path} holds no height maps (2-D float "
                                 f"arrays); build one with `rockstep terrain library --out FILE`")
    return path


def generated_library(cfg: config.Config, progress=None) -> Path:
    """The Fill-Terrain library as one npz of height maps at the map's cell size (cached), made
    by the simulator's rock generator."""
    from sim_backend.rockgen import cache_root, rock_board

    f, cell = cfg.fill, cfg.perception.cell_m
    seeds = range(f.library_seed, f.library_seed + f.library_terrains)
    path = cache_root() / "libraries" / (
        f"lib-seed{f.library_seed}x{f.library_terrains}-{f.library_height_m * 100:.0f}cm-"
        f"{cell * 1000:.1f}mm.npz")
    if path.is_file():
        return path
    maps = {}
    for n, s in enumerate(seeds, 1):
        if progress:
            progress(f"terrain library {n}/{len(seeds)} (seed {s})")
        maps[f"t{n:03d}"] = rock_board(s, f.library_height_m, cell)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **maps)
    tmp.replace(path)
    return path


def pipeline_kwargs(cfg: config.Config, library: Path | None) -> dict:
    """The onboard pipeline's keyword arguments (perception.worker.OnboardPipeline)."""
    f = cfg.fill
    return dict(fill=cfg.perception.mode == "onboard", library_path=str(library) if library else None,
                window=f.window, samples=f.samples, seed=f.seed, order=f.order,
                mapper_params=mapper_params(cfg), cloud_params=cloud_params(cfg),
                stereo_params=stereo_params(cfg), learn_odometry=cfg.perception.learn_odometry,
                visual_odometry=cfg.perception.visual_odometry, fill_reach_m=f.reach_m,
                min_count=cfg.perception.map_min_count)


# -- the robot's stack ----------------------------------------------------------------------------
class GatedMapSource:
    """The crawl's view of a map source. Closed, it reports no map: the crawl starts no new step,
    finishes the one it is in and holds loaded on four feet."""

    def __init__(self, inner):
        self.inner = inner
        self.closed = False

    def latest(self):
        return self.inner.latest()

    @property
    def ready(self) -> bool:
        return not self.closed and getattr(self.inner, "ready", True)


class Stack:
    """The robot's stack on a rig (driver, camera, clock), as `rockstep serve`, `rockstep run
    --driver serial|can` and `rockstep run --sim` all run it: the map source behind its gate,
    the perception worker with its capture, the crawl, the planner thread's priority, the JIT
    watch and (with `log_path`) the frame-and-result telemetry log, (with `viz`) also streamed to
    the live Foxglove view.

    The crawl is the loop's controller; `on_tick` runs after each tick. The rig's clock decides
    the timing: lockstep (SimClock) plans at the touch-down tick and applies each frame's result
    [perception] latency_budget_s after its capture; real time plans in a thread and never waits
    on the camera or the worker. Nothing is opened on the driver."""

    def __init__(self, cfg: config.Config, rig, log_path: str | Path | None = None,
                 viz: bool = False):
        from runtime import app
        from runtime.clock import SimClock
        from runtime.rt import HelperThreads
        from runtime.warmup import CONTROL_MODULES, JitWatch, warm_all

        self.cfg = cfg
        self.lockstep = isinstance(rig.clock, SimClock)
        self.mode = mode = cfg.perception.mode
        self.onboard = None
        self.telemetry = self.writer = self.live = None
        self.crawl = None
        warm_all(CONTROL_MODULES)
        if not self.lockstep:
            # the planner thread must not hold the GIL for a whole default 5 ms switch interval
            sys.setswitchinterval(2e-4)
        library = library_file(cfg, progress=log.info) if mode == "onboard" else None
        if mode == "oracle":
            if rig.world is None:
                raise config.ConfigError("[perception] mode: 'oracle' is the true map of the "
                                         "simulator; the robot walks with onboard or no-fill")
            self.maps = oracle_map_source(rig.world.terrain)
        else:
            from runtime.onboard import OnboardMapSource, map_spec_for_course
            self.maps = OnboardMapSource(map_spec_for_course(cfg))
        self.gate = GatedMapSource(self.maps)
        self.crawl = build_crawl(cfg, self.gate, threaded_planner=not self.lockstep)
        try:
            if log_path is not None:
                from runtime.telemetry import TelemetryWriter
                self.writer = TelemetryWriter(log_path, queue_size=1 << 15).start()
            if viz:
                from runtime.viz.live import LiveView, Tee
                self.live = LiveView(cfg.service.viz_host, cfg.service.viz_port).start()  # logs its URL
                self.telemetry = Tee(self.writer, self.live)
            else:
                self.telemetry = self.writer
            if self.telemetry is not None:
                terrain = rig.world.terrain.name if rig.world is not None else None
                self.telemetry.put("config", 0.0, config=config.to_dict(cfg), terrain=terrain)
            if mode != "oracle":
                from runtime.onboard import OnboardPerception
                rig.camera.open()
                self.onboard = OnboardPerception(cfg, rig.camera, self.crawl, self.maps,
                                                 lockstep=self.lockstep,
                                                 pipeline=pipeline_kwargs(cfg, library),
                                                 telemetry=self.telemetry,
                                                 capture=app.build_capture(cfg, rig.camera),
                                                 helper_cpus=app.cpu_placement(cfg)[1]).start()
            self.crawl.warm()
            self.jit = JitWatch("control loop")
        except BaseException:
            self.close()
            raise
        self.planner_thread = HelperThreads("planner")   # FIFO below the loop, where it is FIFO

    def on_tick(self, t_s: float, perceive: bool = True) -> None:
        """After a tick's command went out: the planner thread's priority, then (unless
        `perceive` is False) the capture and the worker's results."""
        self.planner_thread.poll()
        if self.onboard is not None and perceive:
            self.onboard.on_tick(t_s)

    def close(self) -> None:
        if self.onboard is not None:
            self.onboard.stop()
            self.onboard = None
        self.telemetry = None
        if self.live is not None:
            self.live.close()
            self.live = None
        if self.writer is not None:
            st, self.writer = self.writer.close(), None
            log.info("telemetry: %d records, %d dropped, %.1f MB", st.written, st.dropped,
                     st.bytes / 1e6)
        if self.crawl is not None:
            self.crawl.close()


def build_stack(cfg: config.Config, rig, log_path: str | Path | None = None,
                viz: bool = False) -> Stack:
    """The robot's stack from a config and a rig (see Stack); `viz` tees the frame-and-result
    records into the live Foxglove view (the viz extra)."""
    return Stack(cfg, rig, log_path=log_path, viz=viz)
