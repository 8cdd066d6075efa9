"""`rockstep bench planner`: the footstep planner's cost per replan, on the replans of a real
crossing: the planner as it runs (candidate checks in numba kernels, a memo per plan) against the
plain-numpy reference, and optionally one partial plan at a time.

A lockstep oracle crossing of a rock board records every replan's inputs (the four feet, the
next leg, the stride and the route); the same replans are then timed again on the course's
foothold grid, the variants interleaved per replan (the order turning each round), and their
plans checked identical: the same footholds in the same order, the same costs and nominals,
bit for bit. The recorded inputs are cached under the user's cache dir, so a second call times
at once.
"""
from __future__ import annotations

import argparse
import logging
import os
import time

import numpy as np

from runtime import config

log = logging.getLogger(__name__)

GOAL_S = 0.050        # the bound per replan

# name: (candidate checks in numba kernels, memo per plan, beam batched), description
VARIANTS = {
    "kernels": ((True, True, True), "numba kernels, memo"),
    "nomemo": ((True, False, True), "numba kernels"),
    "numpy": ((False, False, True), "numpy reference"),
    "single": ((False, False, False), "numpy, one at a time"),
}


def register(sub) -> None:
    p = sub.add_parser("planner", help="footstep planner CPU per replan on a crossing's replans")
    p.add_argument("--config", help="TOML configuration file")
    p.add_argument("--terrain-height-m", type=float, default=0.12, metavar="H")
    p.add_argument("--terrain-seed", type=int, default=15, metavar="S")
    p.add_argument("--rounds", type=int, default=3, help="timed rounds over the replans (default 3)")
    p.add_argument("--variants", default="kernels,numpy", metavar="V[,V...]",
                   help=f"planner variants to time, the first the one the others are checked "
                        f"against: {', '.join(VARIANTS)} (default kernels,numpy)")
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


def _variants(spec: str) -> list[str]:
    names = [v.strip() for v in spec.split(",") if v.strip()]
    bad = [v for v in names if v not in VARIANTS]
    if bad or not names or len(set(names)) != len(names):
        raise config.ConfigError(f"--variants {spec!r}: give distinct names from "
                                 f"{', '.join(VARIANTS)}")
    return names


def _signature(plan) -> tuple:
    """Everything a plan decides: a replan's outcome in lockstep follows from it."""
    return (plan.ok, plan.tier, plan.reason,
            [(st.leg, st.target.tolist(), st.cost, st.nominal.tolist()) for st in plan.steps])


def run(args: argparse.Namespace) -> int:
    from runtime.assembly import build_crawl, foothold_weights
    from runtime.warmup import CONTROL_MODULES, warm_all
    from sim_backend.terrain import build_course
    from control.footholds import MapSnapshot, foothold_grid

    if args.rounds < 1:
        raise config.ConfigError("--rounds must be >= 1")
    names = _variants(args.variants)
    cfg = config.override(config.load(args.config), sim__terrain_height_m=args.terrain_height_m,
                          sim__terrain_seed=args.terrain_seed)
    logging.getLogger().setLevel(logging.WARNING)
    warm_all(CONTROL_MODULES)
    rec = recorded_replans(cfg)
    s = cfg.sim
    course = build_course(s.terrain, s.terrain_seed, s.terrain_height_m)
    crawl = build_crawl(cfg, None, threaded_planner=False)
    grid = foothold_grid(MapSnapshot(course.heights, course.cell_m, course.origin_xy), foothold_weights(cfg))
    planner = crawl.planner
    n = len(rec["index"])
    print(f"{n} replans of an oracle crossing ({s.terrain}, {s.terrain_height_m * 100:.0f} cm, "
          f"seed {s.terrain_seed}); {args.rounds} rounds, {', '.join(names)} interleaved per "
          f"replan; CPU time (process_time); load {os.getloadavg()[0]:.1f}")
    times = {v: [] for v in names}
    same = {v: 0 for v in names[1:]}
    first_diff = {}
    for r in range(args.rounds):
        for i in range(n):
            out = {}
            k = (i + r) % len(names)
            for v in names[k:] + names[:k]:
                planner.kernels, planner.memo, planner.batch_beam = VARIANTS[v][0]
                t0 = time.process_time()
                plan = planner.plan(grid, rec["feet"][i], int(rec["index"][i]),
                                    _opt(rec["stride"][i]), _opt(rec["route"][i]))
                times[v].append(time.process_time() - t0)
                out[v] = _signature(plan)
            for v in names[1:]:
                if out[v] == out[names[0]]:
                    same[v] += 1
                else:
                    first_diff.setdefault(v, i)
        print(f"  round {r + 1}/{args.rounds} done", flush=True)
    planner.kernels, planner.memo, planner.batch_beam = VARIANTS["kernels"][0]
    print(f"{'planner':22} {'p50 ms':>7} {'p90 ms':>7} {'p99 ms':>7} {'max ms':>7} {'> 50 ms':>8}")
    rows = {}
    for v in names:
        t = np.array(times[v]) * 1e3
        rows[v] = t
        print(f"{VARIANTS[v][1]:22} {np.median(t):7.1f} {np.percentile(t, 90):7.1f} "
              f"{np.percentile(t, 99):7.1f} {t.max():7.1f} {int((t > GOAL_S * 1e3).sum()):4d}/{len(t)}")
    total = n * args.rounds
    for v in names[1:]:
        a, b = rows[v], rows[names[0]]
        where = f" (first at replan {first_diff[v]})" if v in first_diff else ""
        print(f"{VARIANTS[v][1]} / {VARIANTS[names[0]][1]}: p50 {np.median(a) / np.median(b):.2f}, "
              f"max {a.max() / b.max():.2f}; identical plans {same[v]}/{total}{where}")
    return 0 if all(c == total for c in same.values()) else 1
