"""`rockstep map --sim`: carry the simulated stereo camera along a crawl and map the rock board.

The body pose follows a crawl-like trajectory (stops every 0.5 s, sway, terrain-following height
and pitch); dead reckoning drifts with seeded noise. Every stop gives a frame (ideal depth or a
rendered textured pair through SGBM), aligned by ICP against the map from the dead-reckoning
guess and fused. Reports the map's height RMSE on visible cells against the true terrain,
coverage, and the pose error with ICP and with dead reckoning alone; writes the map (npz, PNG)
and the paths (PNG, like the paper's Fig. 10).
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from runtime import config
from runtime.assembly import cloud_params, mapper_params, pipeline_kwargs, stereo_params

log = logging.getLogger(__name__)


def register(sub) -> None:
    p = sub.add_parser("map", help="map a simulated rock board along a crawl (ICP + fusion)")
    p.add_argument("--sim", action="store_true", help="use the pybullet world (required)")
    p.add_argument("--terrain-seed", type=int, default=None, metavar="N",
                   help="rock board seed (default: [sim] terrain_seed)")
    p.add_argument("--terrain", choices=("rocks", "paper"), help="override [sim] terrain")
    p.add_argument("--stereo", choices=("ideal", "rendered"), help="override [camera] stereo")
    p.add_argument("--drift-seed", type=int, default=0, metavar="S", help="dead-reckoning noise seed")
    p.add_argument("--length", type=float, default=1.5, metavar="M", help="crawl length (m)")
    p.add_argument("--no-icp", action="store_true", help="fuse at the dead-reckoning guess")
    p.add_argument("--no-vo", action="store_true",
                   help="start ICP from the odometry's increments, not the images' motion "
                        "(sets [perception] visual_odometry = false)")
    p.add_argument("--no-learn", action="store_true",
                   help="do not learn the odometry's stride scale and heading-rate bias from the "
                        "ICP corrections")
    p.add_argument("--no-imu-tilt", action="store_true",
                   help="dead-reckon roll and pitch too (no IMU gravity reference: they drift)")
    p.add_argument("--true-poses", action="store_true",
                   help="evaluation only: fuse at the true poses (no drift, no ICP) to separate "
                        "stereo and fusion error from localisation error")
    p.add_argument("--one-step", action="store_true",
                   help="evaluation only: align every frame from its true pose against the map "
                        "fused at the true poses so far, and report the ICP's per-frame error "
                        "(yaw and position RMS) without the chain")
    p.add_argument("--depth-cache", action="store_true",
                   help="keep every frame's depth image under $ROCKSTEP_CACHE/map-depth/ (default "
                        "~/.cache/rockstep): it depends only on the true pose, the terrain and the "
                        "camera, so a rerun with another drift seed or ICP setting skips rendering "
                        "and stereo (about 2 s instead of 30 s for a rendered crawl)")
    p.add_argument("--config", help="TOML configuration file")
    p.add_argument("--report", metavar="DIR", default="reports/map",
                   help="output directory (default reports/map)")
    p.set_defaults(func=run)


class FrameProcessor:
    """StereoFrame -> FrameClouds: ideal depth as is, an image pair through SGBM."""

    def __init__(self, cfg: config.Config):
        from perception.stereo import StereoMatcher
        self.cloud_params = cloud_params(cfg)
        self.matcher = StereoMatcher(stereo_params(cfg))
        # a matched frame's target cloud serves only frame to frame, which is off for it
        self.matched_cloud_params = (self.cloud_params if cfg.perception.icp_f2f_stereo
                                     else replace(self.cloud_params, target_stride_px=0))

    def __call__(self, frame):
        return self.clouds(frame, self.depth(frame))

    def depth(self, frame):
        from perception.stereo import depth_from_frame
        return depth_from_frame(frame, self.matcher)

    def clouds(self, frame, depth):
        from perception.clouds import clouds_from_depth
        matched = frame.depth_m is None
        c = clouds_from_depth(depth, frame.intrinsics, frame.baseline_m, frame.T_body_cam,
                              self.matched_cloud_params if matched else self.cloud_params,
                              frame.t_s, frame.seq)
        c.matched = matched
        if frame.left is not None:
            # the left image and its depth, for visual odometry
            c.left_grey, c.depth_m, c.K = frame.left, depth, frame.intrinsics.K
        return c


# bump when the simulated camera's images change (texture, lighting, projection)
DEPTH_CACHE_VERSION = 1


def depth_cache_path(cfg: config.Config, terrain_name: str, camera, T_world_body) -> Path:
    """Where a simulated frame's depth image is cached: keyed by everything it depends on (the
    terrain, the camera's mode, intrinsics, mount and baseline, the stereo settings, the pose)."""
    import hashlib

    from sim_backend.rockgen import cache_root
    h = hashlib.sha1()
    h.update(f"v{DEPTH_CACHE_VERSION} {terrain_name} {camera.mode} {camera.intrinsics!r} "
             f"{camera.baseline_m!r} {camera.min_range_m!r} {camera.max_range_m!r} "
             f"{stereo_params(cfg)!r}".encode())
    h.update(np.ascontiguousarray(camera.T_body_cam, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(T_world_body, dtype=np.float64).tobytes())
    return cache_root() / "map-depth" / f"{terrain_name}-{camera.mode}-{h.hexdigest()[:24]}.npy"


# -- the run ------------------------------------------------------------------------------------
def run(args: argparse.Namespace) -> int:
    cfg = config.load(args.config)
    if not args.sim:
        raise config.ConfigError("map: only --sim is available (the real robot maps while walking)")
    if args.stereo:
        cfg = config.override(cfg, camera__stereo=args.stereo)
    if args.terrain:
        cfg = config.override(cfg, sim__terrain=args.terrain)
    if args.terrain_seed is not None:
        cfg = config.override(cfg, sim__terrain_seed=args.terrain_seed)
    if not 0.05 <= args.length <= 2.4:
        raise config.ConfigError(f"--length: {args.length} m is outside 0.05 .. 2.4 m")
    if args.one_step and (args.true_poses or args.no_icp):
        raise config.ConfigError("map: --one-step aligns every frame; it does not combine with "
                                 "--true-poses or --no-icp")
    summary, artefacts = map_sim(cfg, drift_seed=args.drift_seed, length_m=args.length,
                                 icp=not (args.no_icp or args.true_poses),
                                 true_poses=args.true_poses, learn=not args.no_learn,
                                 imu_tilt=not args.no_imu_tilt, one_step=args.one_step,
                                 depth_cache=args.depth_cache,
                                 visual_odometry=False if args.no_vo else None)
    out = Path(args.report)
    out.mkdir(parents=True, exist_ok=True)
    write_artefacts(out, summary, artefacts)
    print_summary(summary)
    print(f"report: {out}/summary.json, map.npz, map.png, paths.png")
    return 0


def map_sim(cfg: config.Config, drift_seed: int = 0, length_m: float = 1.5, icp: bool = True,
            progress: bool = True, true_poses: bool = False, learn: bool = True,
            imu_tilt: bool = True, one_step: bool = False,
            depth_cache: bool = False, visual_odometry: bool | None = None) -> tuple[dict, dict]:
    from firmware_iface.camera import StereoFrame
    from perception import heightmap
    from perception.heightmap import HeightMap, TerrainMapper
    from perception.lab.mapping import (CrawlParams, DriftingOdometry, DriftParams, crawl_poses,
                                    map_errors, one_step_errors, run_crawl, run_one_step)
    from perception.worker import OnboardPipeline
    from runtime.app import camera_intrinsics
    from runtime.perception_proc import MapSpec
    from sim_backend.camera import SimStereoCamera, mount_transform
    from sim_backend.terrain import BOARD_SIZE_M, BOARD_X0_M, build_course
    from sim_backend.world import SimWorld

    if not imu_tilt:
        # without a gravity reference the guess's tilt is dead reckoning's, as uncertain as yaw
        cfg = config.override(cfg, perception__icp_prior_tilt_sigma_deg=0.0)
    s, c = cfg.sim, cfg.camera
    use_vo = (cfg.perception.visual_odometry if visual_odometry is None else visual_odometry) \
        and icp and not one_step and not true_poses
    t0 = time.perf_counter()
    heightmap.warmup()
    warm_s = time.perf_counter() - t0
    kind = s.terrain if s.terrain != "flat" else "rocks"
    terrain = build_course(kind, s.terrain_seed, s.terrain_height_m, cfg.perception.cell_m)
    world = SimWorld(terrain, physics_hz=s.physics_hz)
    try:
        # only the camera is carried: park the robot out of sight
        world.park_robot_out_of_view()
        camera = SimStereoCamera(world, camera_intrinsics(cfg),
                                 mount_transform(c.mount_xyz_m, c.mount_pitch_deg),
                                 baseline_m=c.baseline_m, min_range_m=c.min_range_m,
                                 max_range_m=c.max_range_m, mode=c.stereo, ideal_left=use_vo)
        crawl = CrawlParams(length_m=length_m, body_height_m=cfg.gait.body_height_m)
        t_s, true = crawl_poses(terrain.height_at, crawl)
        process = FrameProcessor(cfg)
        learning = learn and icp and not one_step
        if one_step:
            hmap = HeightMap(terrain.shape, terrain.origin_xy, terrain.cell_m,
                             min_count=cfg.perception.map_min_count)
            mapper = TerrainMapper(hmap, mapper_params(cfg, icp_enabled=icp))
        else:
            # the robot's own frame-to-map pipeline, over the whole board; without Fill-Terrain,
            # which changes none of the measured cells scored here
            pipe = OnboardPipeline(MapSpec(terrain.shape, terrain.cell_m, tuple(terrain.origin_xy)),
                                   **{**pipeline_kwargs(cfg, None), "fill": False,
                                      "mapper_params": mapper_params(cfg, icp_enabled=icp),
                                      "learn_odometry": learning, "visual_odometry": use_vo})
            mapper, hmap = pipe.mapper, pipe.map
        frame_s, clouds_s = [], []

        cache_hits = [0]

        def source(k, T_true):
            """Frame k with its depth image (the stereo step, cached with --depth-cache)."""
            a = time.perf_counter()
            cached = depth_cache_path(cfg, terrain.name, camera, T_true) if depth_cache else None
            # the left image is cached beside the depth (needed only for visual odometry)
            cached_left = cached.with_name(cached.stem + "-left.npy") if cached else None
            if cached is not None and cached.exists() and (not use_vo or cached_left.exists()):
                frame = StereoFrame(t_s=float(t_s[k]), intrinsics=camera.intrinsics,
                                    T_body_cam=camera.T_body_cam.copy(),
                                    baseline_m=camera.baseline_m, seq=k,
                                    left=np.load(cached_left) if use_vo else None,
                                    depth_m=np.load(cached))
                cache_hits[0] += 1
            else:
                frame = camera.frame_at(T_true, float(t_s[k]))
                frame.seq = k
                depth = process.depth(frame)
                if cached is not None:
                    cached.parent.mkdir(parents=True, exist_ok=True)
                    for path, image in ((cached, depth), (cached_left, frame.left)):
                        if image is not None:
                            tmp = path.with_suffix(".tmp.npy")
                            np.save(tmp, image)
                            tmp.replace(path)
                frame.depth_m, frame.right = depth, None
                if not use_vo:
                    frame.left = None
            frame_s.append(time.perf_counter() - a)
            return frame

        def clouds_source(k, T_true):
            frame = source(k, T_true)
            b = time.perf_counter()
            clouds = process.clouds(frame, frame.depth_m)
            clouds_s.append(time.perf_counter() - b)
            return clouds

        def report(k, n, st):
            if progress and (k % 10 == 0 or k == n - 1):
                log.info("frame %d/%d: %s%s", k + 1, n, "accepted" if st.accepted else "REJECTED",
                         f" ({st.reason})" if st.reason else "")

        wall0 = time.perf_counter()
        drift = DriftParams.none() if true_poses or one_step else DriftParams(imu_tilt=imu_tilt)
        odometry = DriftingOdometry(drift_seed, drift)
        if one_step:
            run = run_one_step(true, t_s, clouds_source, mapper, report)
            calibrator = vo = None
        else:
            run = run_crawl(true, t_s, source, pipe, odometry, report)
            calibrator, vo = pipe.calibrator, pipe.vo
        wall = time.perf_counter() - wall0
    finally:
        world.close()

    e_icp, e_dr = run.position_errors()
    xs, ys = terrain.cell_centres()
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    x0, x1 = true[0, 0, 3], true[-1, 0, 3]
    board = (X >= BOARD_X0_M) & (X < BOARD_X0_M + BOARD_SIZE_M) & (np.abs(Y) < BOARD_SIZE_M / 2)
    corridor = board & (np.abs(Y) <= 0.15) & (X >= x0 + 0.25) & (X <= x1 + 0.25)
    errs = map_errors(hmap, terrain.heights, corridor)
    errs_board = map_errors(hmap, terrain.heights, board)
    bound = np.isfinite(hmap.bound) & ~np.isfinite(hmap.estimate())
    viol = terrain.heights[bound] - hmap.bound[bound]

    def med(key):
        v = [st.timings_s[key] for st in run.stats if key in st.timings_s]
        return float(np.median(v)) if v else float("nan")

    icp_stats = [st.icp for st in run.stats if st.icp is not None]
    summary = {
        "terrain": terrain.name, "stereo": c.stereo, "icp": icp, "drift_seed": drift_seed,
        "one_step": None, "depth_cache_hits": cache_hits[0],
        "true_poses": true_poses, "imu_tilt": imu_tilt, "learn": learn and icp,
        "odometry": {"true_stride_scale": 1.0 / odometry.scale,
                     "learned_stride_scale": calibrator.scale if calibrator else None,
                     "learned_yaw_rate_deg_s": math.degrees(calibrator.yaw_rate_rad_s) if calibrator else None,
                     "frames_used": [calibrator.used_along, calibrator.used_yaw] if calibrator else None},
        "frames": len(run.stats), "crawl_m": float(x1 - x0),
        "rejected_frames": mapper.rejected, "unaligned_frames": mapper.unaligned,
        "map": {"rmse_visible_m": errs["rmse_m"], "rmse_firm_m": errs["firm"]["rmse_m"],
                "firm_cells": errs["firm"]["known_cells"],
                "corridor_coverage_firm": errs["firm"]["coverage"],
                "median_abs_m": errs["median_abs_m"],
                "p95_abs_m": errs["p95_abs_m"], "known_cells": errs["known_cells"],
                "corridor_coverage": errs["coverage"], "board_coverage": errs_board["coverage"],
                "occluded_cells_bounded": int(bound.sum()),
                "bound_violations_over_5mm": int(np.sum(viol > 0.005))},
        "pose": {"final_error_icp_m": float(e_icp[-1]), "final_error_dead_reckoning_m": float(e_dr[-1]),
                 "max_error_icp_m": float(e_icp.max()), "max_error_dead_reckoning_m": float(e_dr.max()),
                 "final_yaw_error_icp_deg": _yaw_err(run.estimate[-1], true[-1]),
                 "final_yaw_error_dead_reckoning_deg": _yaw_err(run.dead_reckoning[-1], true[-1])},
        "icp": {"iterations_median": float(np.median([r.iterations for r in icp_stats])) if icp_stats else 0,
                "rmse_median_m": float(np.median([r.rmse for r in icp_stats])) if icp_stats else float("nan"),
                "degeneracy_min": float(min((r.degeneracy for r in icp_stats), default=float("nan")))},
        "timing_median_s": {"render_and_stereo": float(np.median(frame_s)),
                            "clouds": float(np.median(clouds_s if one_step else
                                                      [f["clouds_s"] for f in run.pipeline])),
                            "icp": med("icp_s"), "index": med("index_s"), "fuse": med("fuse_s"),
                            "bound": med("bound_s"), "integrate": med("total_s"),
                            "frame_to_frame": med("f2f_s"),
                            "warmup": warm_s, "run_wall": wall},
    }
    summary["visual_odometry"] = None if vo is None else {
        "used": vo.used, "refused": dict(vo.refused),
        "median_s": float(np.median(vo.times_s)) if vo.times_s else float("nan")}
    if one_step:
        summary["one_step"] = one_step_errors(run)
    artefacts = {"map": hmap, "terrain": terrain, "run": run}
    return summary, artefacts


def _yaw_err(T_est, T_true) -> float:
    D = np.linalg.inv(T_true) @ T_est
    return float(math.degrees(math.atan2(D[1, 0], D[0, 0])))


def write_artefacts(out: Path, summary: dict, art: dict) -> None:
    """summary.json, map.npz, and the figures (matplotlib): map.png (the truth above the fused
    map) and paths.png (the paths over the map above their position errors)."""
    from runtime.lab import figures
    hmap, terrain, run = art["map"], art["terrain"], art["run"]
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    np.savez_compressed(out / "map.npz", **hmap.to_npz_dict(), true_heights=terrain.heights,
                        true_poses=run.true, estimated_poses=run.estimate,
                        dead_reckoning_poses=run.dead_reckoning)
    heights = hmap.estimate()
    figures.map_over_truth(out / "map.png", terrain.heights, heights, hmap.cell_m, hmap.origin_xy)
    icp_name = "ICP + visual odometry" if summary.get("visual_odometry") else "ICP"
    if not summary.get("icp"):
        icp_name = "true poses" if summary.get("true_poses") else "no ICP"
    e_icp, e_dr = (e * 1000 for e in run.position_errors())
    paths = {"true": run.true[:, :2, 3], icp_name: run.estimate[:, :2, 3],
             "dead reckoning": run.dead_reckoning[:, :2, 3]}
    figures.paths_and_errors(out / "paths.png", heights, hmap.cell_m, hmap.origin_xy, paths,
                             {icp_name: e_icp, "dead reckoning": e_dr}, run.true[:, 0, 3])


def print_summary(s: dict) -> None:
    m, p, tm = s["map"], s["pose"], s["timing_median_s"]
    how = "true poses" if s.get("true_poses") else ("ICP" if s["icp"] else "no ICP")
    if s.get("one_step"):
        how = "one-step ICP from the true poses"
    print(f"map     {s['terrain']}, {s['stereo']} stereo, {how}, "
          f"{s['frames']} frames over {s['crawl_m']:.2f} m, {s['rejected_frames']} rejected")
    print(f"        height RMSE on visible cells {m['rmse_visible_m'] * 1000:.2f} mm "
          f"(median |e| {m['median_abs_m'] * 1000:.2f}, p95 {m['p95_abs_m'] * 1000:.2f} mm), "
          f"{m['rmse_firm_m'] * 1000:.2f} mm on the {m['firm_cells']} firm cells; "
          f"coverage corridor {m['corridor_coverage'] * 100:.0f} %, board {m['board_coverage'] * 100:.0f} %")
    print(f"pose    final error {p['final_error_icp_m'] * 1000:.1f} mm with ICP, "
          f"{p['final_error_dead_reckoning_m'] * 1000:.1f} mm dead reckoning alone "
          f"(max {p['max_error_icp_m'] * 1000:.1f} / {p['max_error_dead_reckoning_m'] * 1000:.1f} mm; "
          f"yaw {p['final_yaw_error_icp_deg']:.2f} / {p['final_yaw_error_dead_reckoning_deg']:.2f} deg)")
    if s.get("one_step"):
        e = s["one_step"]
        print(f"one-step {e['frames']} frames aligned from their true poses: yaw RMS "
              f"{e['yaw_rms_deg']:.3f} deg (mean {e['yaw_mean_deg']:+.3f}, first 10 "
              f"{e['yaw_rms_first_deg']:.3f}), horizontal RMS {e['xy_rms_m'] * 1000:.2f} mm, "
              f"vertical {e['z_rms_m'] * 1000:.2f} mm")
    o = s.get("odometry") or {}
    if o.get("learned_stride_scale") is not None:
        print(f"odom    stride scale learned {o['learned_stride_scale']:.4f} (true {o['true_stride_scale']:.4f}), "
              f"heading-rate bias {o['learned_yaw_rate_deg_s']:.4f} deg/s; "
              f"frames used {o['frames_used'][0]} / {o['frames_used'][1]}")
    v = s.get("visual_odometry")
    if v:
        refused = ", ".join(f"{n} {why}" for why, n in v["refused"].items()) or "none"
        print(f"vo      {v['used']} of {s['frames'] - 1} frames started from the images' motion "
              f"(refused: {refused}); {v['median_s'] * 1000:.1f} ms median")
    print(f"time    median per frame: render and stereo {tm['render_and_stereo'] * 1000:.0f} ms, "
          f"clouds {tm['clouds'] * 1000:.1f} ms, ICP {tm['icp'] * 1000:.1f} ms, fuse "
          f"{tm['fuse'] * 1000:.1f} ms, bound {tm['bound'] * 1000:.1f} ms; warm-up {tm['warmup']:.2f} s")
