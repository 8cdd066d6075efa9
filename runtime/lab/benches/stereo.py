"""`rockstep bench stereo`: the matcher against ground truth, on real images and in simulation.

Real: the Middlebury 2014 Motorcycle pair (quarter resolution, 741 x 500, in scikit-image, the
test extra), plain OpenCV SGBM with OpenCV's documented typical parameters against the
project's matcher at its defaults with the disparity search moved to 0-64 px: density,
bad > 1 px, bad > 2 px. Simulated: rendered pairs along a low crawl over a paper board, scored
against the ideal depth at the same poses, near pixels (< 0.14 m) apart. One core.
"""
from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np


def register(sub) -> None:
    p = sub.add_parser("stereo", help="stereo matcher vs ground truth: Motorcycle pair, rendered frames")
    p.add_argument("--sim", action="store_true", help="also score rendered frames against ideal depth")
    p.add_argument("--height", type=float, default=0.12, help="board height (m) for --sim")
    p.add_argument("--seed", type=int, default=0, help="board seed for --sim")
    p.add_argument("--config", help="TOML configuration file")
    p.set_defaults(func=run)


def _variants(base):
    return [("rockstep default", base),
            ("  jumps by the window's range alone (no neighbour step)", replace(base, edge_step_px=0.0)),
            ("  without the near pass", replace(base, near_pass=False)),
            ("  old masks (texture 3, both sides of jumps), one pass",
             replace(base, near_pass=False, texture_min_std=3.0, edge_near_side_only=False))]


def motorcycle(base) -> None:
    import cv2
    try:
        import skimage.data as skdata
    except ImportError:
        raise SystemExit("bench stereo: needs scikit-image (pip install -e '.[test]')") from None
    left, right, gt = skdata.stereo_motorcycle()
    grey = [cv2.cvtColor(a, cv2.COLOR_RGB2GRAY) for a in (left, right)]
    valid = np.isfinite(gt)

    def row(name, fn, *imgs):
        fn(*imgs)
        t = []
        for _ in range(3):
            a = time.perf_counter()
            d = fn(*imgs)
            t.append(time.perf_counter() - a)
        ok = valid & np.isfinite(d)
        e = np.abs(d[ok] - gt[ok])
        print(f"| {name} | {ok.sum() / valid.sum():.3f} | {np.mean(e > 1):.3f} | {np.mean(e > 2):.3f} "
              f"| {np.median(t) * 1000:.0f} |")

    bs, cn = 5, 3
    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=64, blockSize=bs, P1=8 * cn * bs * bs,
                                 P2=32 * cn * bs * bs, disp12MaxDiff=1, uniquenessRatio=10,
                                 speckleWindowSize=100, speckleRange=32)

    def plain(lrgb, rrgb):
        raw = sgbm.compute(np.ascontiguousarray(lrgb[..., ::-1]), np.ascontiguousarray(rrgb[..., ::-1]))
        d = raw.astype(np.float32) / 16.0
        d[raw < 0] = np.nan
        return d

    from perception.stereo import StereoMatcher
    print("Motorcycle (Middlebury 2014, 741x500), search 0-64 px")
    print("| matcher | density | bad > 1 px | bad > 2 px | ms |")
    print("|---|---|---|---|---|")
    row("plain cv2.StereoSGBM (OpenCV's typical parameters, colour)", plain, left, right)
    scaled = replace(base, min_disparity=0, num_disparities=64)
    for name, p in _variants(scaled):
        row(name, StereoMatcher(p).disparity, *grey)


def simulated(cfg, height_m: float, seed: int) -> None:
    from perception.lab.mapping import CrawlParams, crawl_poses
    from perception.stereo import StereoMatcher
    from runtime.app import camera_intrinsics
    from runtime.assembly import stereo_params
    from sim_backend.camera import SimStereoCamera, mount_transform
    from sim_backend.terrain import build_course
    from sim_backend.world import SimWorld

    c = cfg.camera
    terrain = build_course("paper", seed, height_m, cfg.perception.cell_m)
    world = SimWorld(terrain)
    frames = []
    try:
        world.park_robot_out_of_view()
        K, M = camera_intrinsics(cfg), mount_transform(c.mount_xyz_m, c.mount_pitch_deg)
        rend = SimStereoCamera(world, K, M, baseline_m=c.baseline_m, min_range_m=0.05,
                               max_range_m=c.max_range_m, mode="rendered")
        ideal = SimStereoCamera(world, K, M, baseline_m=c.baseline_m, min_range_m=0.05,
                                max_range_m=c.max_range_m, mode="ideal", tiles=False)
        # a low body (the walking robot's camera comes this near) and the crawl's own
        for bh in (0.08, 0.11):
            _, poses = crawl_poses(terrain.height_at, CrawlParams(length_m=1.5, body_height_m=bh))
            for k in range(10, len(poses) - 15, 8):
                f = rend.frame_at(poses[k])
                frames.append((f.left, f.right, ideal.frame_at(poses[k]).depth_m))
    finally:
        world.close()
    fB = K.fx * c.baseline_m
    print(f"\nrendered pairs vs ideal depth: paper board {seed}, {height_m * 100:.0f} cm, "
          f"{len(frames)} frames (bodies at 0.08 and 0.11 m); wrong = over 1 cm off")
    print("| matcher | pixels with depth | wrong | near (< 0.14 m) share | near with depth | near wrong | ms |")
    print("|---|---|---|---|---|---|---|")
    for name, p in _variants(stereo_params(cfg)):
        m = StereoMatcher(p)
        m.disparity(frames[0][0], frames[0][1])
        n = dict(all=0, ok=0, bad=0, near=0, nok=0, nbad=0)
        t = []
        for L, R, Zt in frames:
            a = time.perf_counter()
            d = m.disparity(L, R)
            t.append(time.perf_counter() - a)
            with np.errstate(divide="ignore", invalid="ignore"):
                z = fB / d
            z[~((z >= p.min_range_m) & (z <= p.max_range_m))] = np.nan
            gt = np.isfinite(Zt) & (Zt <= p.max_range_m)
            ok = gt & np.isfinite(z)
            bad = ok & (np.abs(z - Zt) > 0.01)
            near = gt & (Zt < 0.14)
            for key, v in (("all", gt), ("ok", ok), ("bad", bad), ("near", near), ("nok", ok & near),
                           ("nbad", bad & near)):
                n[key] += int(v.sum())
        print(f"| {name} | {n['ok'] / n['all']:.3f} | {n['bad'] / max(n['ok'], 1):.4f} | "
              f"{n['near'] / n['all']:.3f} | {n['nok'] / max(n['near'], 1):.3f} | "
              f"{n['nbad'] / max(n['nok'], 1):.4f} | {np.median(t) * 1000:.1f} |")


def run(args: argparse.Namespace) -> int:
    import cv2

    from runtime import config
    from runtime.assembly import stereo_params
    cfg = config.load(args.config)
    cv2.setNumThreads(1)
    motorcycle(stereo_params(cfg))
    if args.sim:
        simulated(cfg, args.height, args.seed)
    return 0
