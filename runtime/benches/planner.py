"""`rockstep bench planner`: the footstep planner's cost per replan, on the replans of a real
crossing, with the beam scored in one vectorised pass against one partial plan at a time.

A lockstep oracle crossing of a rock board records every replan's inputs (the four feet, the
next leg, the stride and the route); the same replans are then timed again on the course's
foothold grid, both ways interleaved, and their plans checked identical. The recorded inputs
are cached under the user's cache dir, so a second call times at once.
"""
from __future__ import annotations

import argparse
import logging
import time

import numpy as np

from runtime import config

log = logging.getLogger(__name__)

GOAL_S = 0.050        # the bound per replan


def register(sub) -> None:
    p = sub.add_parser("planner", help="footstep planner CPU per replan on a crossing's replans")
    p.add_argument("--config", help="TOML configuration file")
    p.add_argument("--terrain-height-m", type=float, default=0.12, metavar="H")
    p.add_argument("--terrain-seed", type=int, default=15, metavar="S")
    p.add_argument("--rounds", type=int, default=3, help="timed rounds over the replans (default 3)")
    p.set_defaults(func=run)


def recorded_replans(cfg: config.Config, progress=print) -> dict:
    """The inputs of every replan of a lockstep oracle crossing (cached)."""
    from runtime.commands.run import run_crossing
    from sim_backend.rockgen import cache_root

    s = cfg.sim
    path = cache_root() / "replans" / (f"oracle-{s.terrain}-{s.terrain_height_m * 100:.0f}cm-seed"
                                       f"{s.terrain_seed}.npz")
    if not path.is_file():
        progress(f"recording the replans of a lockstep oracle crossing ({s.terrain}, "
                 f"{s.terrain_height_m * 100:.0f} cm, seed {s.terrain_seed}) ...")
        rec = {"feet": [], "index": [], "stride": [], "route": []}
        wrapped = []

        def hook(t_s, crawl, onboard):
            if wrapped:
                return
            inner = crawl.planner.plan

            def plan(grid, feet, index, stride_m=None, path_y_m=None):
                rec["feet"].append(np.array(feet, float))
                rec["index"].append(index)
                rec["stride"].append(np.nan if stride_m is None else stride_m)
                rec["route"].append(np.nan if path_y_m is None else path_y_m)
                return inner(grid, feet, index, stride_m, path_y_m)
            crawl.planner.plan = plan
            wrapped.append(True)

        summary = run_crossing(config.override(cfg, loop__clock="sim", perception__mode="oracle"),
                               hook=hook)
        progress(f"  {summary['crossing']['reason']}; {len(rec['index'])} replans")
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, **{k: np.array(v) for k, v in rec.items()})
        tmp.replace(path)
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def _opt(v: float):
    return None if np.isnan(v) else float(v)


def run(args: argparse.Namespace) -> int:
    from runtime.commands.run import build_crawl
    from sim_backend.terrain import build_course
    from control.footholds import MapSnapshot, foothold_grid

    if args.rounds < 1:
        raise config.ConfigError("--rounds must be >= 1")
    cfg = config.override(config.load(args.config), sim__terrain_height_m=args.terrain_height_m,
                          sim__terrain_seed=args.terrain_seed)
    logging.getLogger().setLevel(logging.WARNING)
    rec = recorded_replans(cfg)
    s = cfg.sim
    course = build_course(s.terrain, s.terrain_seed, s.terrain_height_m)
    crawl = build_crawl(cfg, None, threaded_planner=False)
    grid = foothold_grid(MapSnapshot(course.heights, course.cell_m, course.origin_xy), crawl.weights)
    planner = crawl.planner
    n = len(rec["index"])
    print(f"{n} replans of an oracle crossing ({s.terrain}, {s.terrain_height_m * 100:.0f} cm, "
          f"seed {s.terrain_seed}); {args.rounds} rounds, beam batched and one plan at a time "
          "interleaved per replan; CPU time (process_time)")
    times = {True: [], False: []}
    same = 0
    for r in range(args.rounds):
        for i in range(n):
            out = {}
            for batched in ((True, False) if (i + r) % 2 == 0 else (False, True)):
                planner.batch_beam = batched
                t0 = time.process_time()
                plan = planner.plan(grid, rec["feet"][i], int(rec["index"][i]),
                                    _opt(rec["stride"][i]), _opt(rec["route"][i]))
                times[batched].append(time.process_time() - t0)
                out[batched] = (plan.ok, plan.tier, [(st.leg, st.target.tolist()) for st in plan.steps])
            same += out[True] == out[False]
        print(f"  round {r + 1}/{args.rounds} done", flush=True)
    print(f"{'beam':14} {'p50 ms':>7} {'p90 ms':>7} {'p99 ms':>7} {'max ms':>7} {'> 50 ms':>8}")
    row = {}
    for batched, name in ((False, "one at a time"), (True, "batched")):
        t = np.array(times[batched]) * 1e3
        row[batched] = t
        print(f"{name:14} {np.median(t):7.1f} {np.percentile(t, 90):7.1f} {np.percentile(t, 99):7.1f} "
              f"{t.max():7.1f} {int((t > GOAL_S * 1e3).sum()):4d}/{len(t)}")
    print(f"batched / one at a time: p50 {np.median(row[True]) / np.median(row[False]):.2f}, "
          f"max {row[True].max() / row[False].max():.2f}; identical plans {same}/{n * args.rounds}")
    return 0 if same == n * args.rounds else 1
