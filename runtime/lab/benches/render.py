"""`rockstep bench render`: the simulated camera's rendered pair, whole heightfield vs culled tiles.

The same crawl poses over a rock board rendered both ways, as the in-process camera does (the
whole textured heightfield) and as the render process does (culled tiles in a world of its own),
one after the other at each pose (the order alternating): wall and CPU time of the pair (CPU time is what a loaded machine does not
add), their ratio, and the pixels that differ between the two pairs (the tiles are the
heightfield's own triangles: none should).
"""
from __future__ import annotations

import argparse
import time

import numpy as np


def register(sub) -> None:
    p = sub.add_parser("render", help="rendered stereo pair: whole heightfield vs view-culled tiles")
    p.add_argument("--config", help="TOML configuration file")
    p.add_argument("--height", type=float, default=0.06, help="board height (m)")
    p.add_argument("--seed", type=int, default=0, help="board seed")
    p.add_argument("--frames", type=int, default=12, help="poses along the crawl")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import pybullet as pb

    from control.standup import REST_Q
    from perception.lab.mapping import CrawlParams, crawl_poses
    from runtime import config
    from runtime.app import camera_intrinsics
    from sim_backend.camera import SimStereoCamera, mount_transform
    from sim_backend.terrain import build_course
    from sim_backend.world import SimWorld

    if args.frames < 1:
        raise config.ConfigError(f"--frames: must be >= 1, got {args.frames}")
    cfg = config.load(args.config)
    c = cfg.camera
    terrain = build_course("rocks", args.seed, args.height, cfg.perception.cell_m)
    world = SimWorld(terrain)
    try:
        world.reset_robot(REST_Q, (0.0, 0.0, world.rest_height(REST_Q)))
        K, M = camera_intrinsics(cfg), mount_transform(c.mount_xyz_m, c.mount_pitch_deg)
        kw = dict(baseline_m=c.baseline_m, min_range_m=c.min_range_m, max_range_m=c.max_range_m,
                  mode="rendered")
        whole = SimStereoCamera(world, K, M, **kw).open()
        world.step(2)          # (the renderer shows a body where the physics last placed it)
        # the render process's camera: a world of its own, its robot posed as the physics one is
        own = SimWorld(terrain)
        pos, quat = pb.getBasePositionAndOrientation(world.robot, physicsClientId=world.client)
        own.reset_robot(world.joint_state()[0], pos, quat)
        t0 = time.perf_counter()
        tiled = SimStereoCamera(own, K, M, own_world=True, **kw).open()
        build_s = time.perf_counter() - t0
        _, poses = crawl_poses(terrain.height_at, CrawlParams(length_m=1.2))
        picks = np.linspace(0, len(poses) - 1, args.frames).round().astype(int)
        cams = {"whole heightfield": whole, "culled tiles": tiled}
        wall = {k: [] for k in cams}
        cpu = {k: [] for k in cams}
        differ, shown = 0, []
        print(f"rocks board {args.seed}, {args.height * 100:.0f} cm, {c.width}x{c.height}, "
              f"{len(picks)} poses; tiles built in {build_s:.1f} s", flush=True)
        for n, k in enumerate(picks):
            order = list(cams) if n % 2 == 0 else list(cams)[::-1]
            pair = {}
            for name in order:
                a, b = time.perf_counter(), time.process_time()
                f = cams[name].frame_at(poses[k])
                wall[name].append(time.perf_counter() - a)
                cpu[name].append(time.process_time() - b)
                pair[name] = (f.left, f.right)
            differ += sum(int(np.count_nonzero(x != y)) for x, y in zip(*pair.values()))
            s = tiled._tiles.shown
            shown.append(s.sum() / s.size)
        print("| pair from | wall p50 ms | CPU p50 ms | CPU p95 ms |")
        print("|---|---|---|---|")
        for name in cams:
            print(f"| {name} | {np.median(wall[name]) * 1e3:.1f} | {np.median(cpu[name]) * 1e3:.1f} "
                  f"| {np.percentile(cpu[name], 95) * 1e3:.1f} |")
        r = np.median(np.array(cpu["culled tiles"]) / np.array(cpu["whole heightfield"]))
        print(f"CPU ratio tiles / whole (median per pose) {r:.2f}; tiles shown {np.mean(shown):.2f} "
              f"of {tiled._tiles.shown.size}; differing pixels {differ} of "
              f"{2 * len(picks) * c.width * c.height}")
        tiled.close()
        whole.close()
        own.close()
    finally:
        world.close()
    return 0
