"""`rockstep eval-terrain`: the paper's Table I and Fig. 7 on generated rock terrains.

Library and evaluation terrains come from the paper's generator (cached). An ideal range sensor
with the [camera] geometry rides a level body on a straight crawl across each evaluation board
(4 cm/s, a frame every 0.5 s); the observed map and the line-of-sight bound go to every method,
and costs and heights are compared with those of the true board.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import logging
import math
import time
from pathlib import Path

import numpy as np

from runtime import config
from runtime.commands import UsageError
from runtime.config import ConfigError

log = logging.getLogger(__name__)

OBS_VERSION = 1
WALK = dict(x0_m=0.0, x1_m=1.3, speed_m_s=0.04, frame_dt_s=0.5)

PAPER = {  # Table I of Kolter, Kim, Ng (2009)
    "fill_terrain": (0.1005, 0.2122, 0.0201),
    "ignore_missing": (0.1686, None, None),
    "constraints_as_heights": (0.1231, 0.2148, 0.0202),
    "unconstrained": (0.1407, 0.2380, 0.0264),
    "constant": (0.2472, 0.2261, 0.0364),
    "inpaint": (None, None, None),
}
LABELS = {
    "fill_terrain": "Our method (Fill-Terrain)",
    "ignore_missing": "Ignore missing heights",
    "constraints_as_heights": "Constraints as heights",
    "unconstrained": "Texture synthesis w/o geometric constraints",
    "constant": "Optimal constant value",
    "inpaint": "OpenCV inpainting (Telea, float32)",
}
METRICS = ("cost_visible", "cost_occluded", "height_occluded")


def register(sub) -> None:
    p = sub.add_parser("eval-terrain", help="reproduce the paper's Table I / Fig. 7 (terrain filling)")
    p.add_argument("--library", type=int, metavar="N",
                   help="library terrains (default [fill] library_terrains, 10)")
    p.add_argument("--eval", type=int, default=10, metavar="M", help="evaluation terrains")
    p.add_argument("--out", default="reports/terrain", metavar="DIR", help="output directory")
    p.add_argument("--config", help="TOML configuration file ([fill], [camera], [gait])")
    p.add_argument("--height-m", type=float, help="terrain max height difference (default [fill] library_height_m)")
    p.add_argument("--eval-seed", type=int, default=0, help="first evaluation terrain seed")
    p.add_argument("--library-seed", type=int, help="first library seed (default [fill] library_seed)")
    p.add_argument("--compare-orders", action="store_true",
                   help="also run Fill-Terrain in the other fill order and report both")
    p.add_argument("--window", type=int, help="override [fill] window")
    p.add_argument("--samples", type=int, help="override [fill] samples")
    p.add_argument("--order", help="override [fill] order")
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="local: this machine, one terrain at a time or --jobs processes (default); "
                        "ray: a Ray cluster (the cluster extra; a local Ray instance without --address)")
    p.add_argument("--address", metavar="ADDR", help="--backend ray: join this cluster (host:port, or auto)")
    p.add_argument("--jobs", type=int, default=1, metavar="J",
                   help="local backend: terrains evaluated in parallel processes (default 1: in this process)")
    p.add_argument("--resume", action="store_true",
                   help="take the terrains already in DIR/runs with the same configuration")
    p.set_defaults(func=run)


def _observation(seed, height_m, cell_m, cfg):
    """Board truth, seen mask, bound and in-view mask of one evaluation walk (cached)."""
    from runtime.app import camera_intrinsics
    from perception.lab import terrain_eval as te
    from sim_backend.camera import mount_transform
    from sim_backend.rockgen import GENERATOR_VERSION, cache_root, rock_board
    from sim_backend.terrain import BOARD_SIZE_M, BOARD_X0_M, rock_course

    c = cfg.camera
    key = json.dumps([OBS_VERSION, GENERATOR_VERSION, seed, height_m, cell_m, c.width, c.height, c.hfov_deg,
                      list(c.mount_xyz_m), c.mount_pitch_deg, c.min_range_m, c.max_range_m,
                      cfg.gait.body_height_m, WALK], sort_keys=True)
    digest = hashlib.sha1(key.encode()).hexdigest()[:12]
    path = cache_root() / "observations" / f"walk-seed{seed}-{height_m * 100:.0f}cm-{digest}.npz"
    if path.is_file():
        with np.load(path) as z:
            return {k: z[k] for k in ("truth", "seen", "bound", "viewed")}, True
    board = rock_board(seed, height_m, cell_m)
    course = rock_course(seed, height_m, cell_m, board=board)
    K = camera_intrinsics(cfg)
    T_bc = mount_transform(c.mount_xyz_m, c.mount_pitch_deg)
    poses = te.crawl_camera_poses(course.heights, course.origin_xy, cell_m, T_bc,
                                  body_height_m=cfg.gait.body_height_m, **WALK)
    rays = te.pixel_rays(K)
    seen, bound = te.observe(course.heights, course.origin_xy, cell_m, poses, rays,
                             c.min_range_m, c.max_range_m)
    viewed = te.in_view(course.heights, course.origin_xy, cell_m, poses, K, c.min_range_m,
                        c.max_range_m)
    xs, ys = course.cell_centres()
    ix = np.flatnonzero((xs >= BOARD_X0_M - 1e-9) & (xs < BOARD_X0_M + BOARD_SIZE_M - 1e-9))
    iy = np.flatnonzero((ys >= -BOARD_SIZE_M / 2 - 1e-9) & (ys < BOARD_SIZE_M / 2 - 1e-9))
    box = np.ix_(ix, iy)
    obs = {"truth": course.heights[box], "seen": seen[box], "bound": bound[box],
           "viewed": viewed[box]}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **obs)
    tmp.replace(path)
    return obs, False


def board_origin(cell_m: float) -> tuple[float, float]:
    """World (x, y) of the centre of the board's first cell, the [0, 0] of an observation's
    arrays (the board's cells of the course, as _observation cuts them)."""
    from sim_backend.terrain import BOARD_SIZE_M, BOARD_X0_M, flat_course
    xs, ys = flat_course(cell_m).cell_centres()
    return (float(xs[np.searchsorted(xs, BOARD_X0_M - 1e-9)]),
            float(ys[np.searchsorted(ys, -BOARD_SIZE_M / 2 - 1e-9)]))


def _figure(fills, height_m, seed, cell_m, origin_xy) -> bytes:
    """Fig. 7 (matplotlib): the true height, the upper bound, Fill-Terrain and texture synthesis
    without constraints on one height scale, occluded cells outlined; origin_xy is the world
    position of the centre of the arrays' [0, 0] cell."""
    from runtime.lab.figures import fill_panels

    outside = _outside(fills)
    occ = np.isnan(fills["observed"]) & ~outside
    # Cells the walk never had in view are grey: they are unobserved, not occluded.
    bound = np.where(np.isnan(fills["observed"]), fills["bound"], fills["observed"])
    bound[outside] = np.nan

    def view(H):
        return np.where(outside, np.nan, H)

    panels = [(fills["truth"], "true height"),
              (view(bound), "upper bound (white: none; seen cells: their height)"),
              (view(fills["fill_terrain"]), "Fill-Terrain"),
              (view(fills["unconstrained"]), "texture synthesis without constraints")]
    return fill_panels(panels, cell_m, origin_xy, 0.0, height_m, outline=occ,
                       outline_label="occluded cells",
                       title=f"Fig. 7, evaluation terrain seed {seed} ({height_m * 100:.0f} cm "
                             f"rocks); grey: never in view")


TASK_FN = f"{__name__}:terrain_task"


def terrain_task(inputs: dict, shared: dict) -> dict:
    """One evaluation terrain (a sweep task): observe it (cached in this worker's cache), fill it
    with every method against the shared library, and its Fig. 7 picture."""
    import tomllib
    from perception.lab import terrain_eval as te
    from runtime.lab.sweep import warm_kernels_once
    cfg = config.from_dict(tomllib.loads(inputs["config"]))
    warm_kernels_once()
    f, cell_m = cfg.fill, cfg.perception.cell_m
    seed, height_m = inputs["seed"], inputs["height_m"]
    library = shared["library"]
    kw = dict(window=f.window, samples=f.samples, seed=f.seed, order=f.order)
    ts = time.perf_counter()
    obs, cached = _observation(seed, height_m, cell_m, cfg)
    t_obs = time.perf_counter() - ts
    ts = time.perf_counter()
    res, fills = te.evaluate_terrain(obs["truth"], obs["seen"], obs["viewed"], obs["bound"],
                                     library, cell_m, fill_kwargs=kw)
    t_eval = time.perf_counter() - ts
    if inputs["compare_orders"]:
        other = "scan" if f.order == "priority" else "priority"
        r2, _ = te.evaluate_terrain(obs["truth"], obs["seen"], obs["viewed"], obs["bound"],
                                    library, cell_m, fill_kwargs=dict(kw, order=other),
                                    methods=("fill_terrain",))
        res[f"fill_terrain_{other}"] = r2["fill_terrain"]
    # the crop evaluate_terrain made (its margin: the widest cost radius)
    box = te.crop_box(obs["seen"] | obs["viewed"], max(1, int(round(max(te.RADII_M) / cell_m))))
    fills["outside"] = ~(obs["seen"] | obs["viewed"])[box]
    x0, y0 = board_origin(cell_m)
    png = _figure(fills, height_m, seed, cell_m, (x0 + box[0].start * cell_m,
                                                  y0 + box[1].start * cell_m))
    return {"seed": seed, "occluded_cells": int(fills["occluded"].sum()), **res,
            "_timing": {"observe_s": t_obs, "observe_cached": cached, "methods_s": t_eval},
            "_files": {f"fig7_seed{seed}.png": png}}


def _describe(row: dict) -> str:
    r, t = row["fill_terrain"], row["_timing"]
    return (f"seed {row['seed']}: observe {t['observe_s']:.1f} s{' (cached)' if t['observe_cached'] else ''}, "
            f"methods {t['methods_s']:.1f} s; {row['occluded_cells']} occluded cells; Fill-Terrain cost vis "
            f"{r['cost_visible']:.4f} occ {r['cost_occluded']:.4f}, height occ "
            f"{r['height_occluded'] * 100:.2f} cm")


def _outside(fills):
    # cells the walk never constrained: not in view and not seen (grey in the observed map)
    return fills.get("outside", np.zeros(fills["truth"].shape, bool))


def _fmt(v, unit=""):
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "—"
    return f"{v:.4f}{unit}"


def run(args: argparse.Namespace) -> int:
    from perception import fill_terrain as ft
    from perception.lab import terrain_eval as te
    from sim_backend.rockgen import rock_board

    if args.jobs < 1:
        raise ConfigError(f"--jobs: must be >= 1, got {args.jobs}")
    if args.address and args.backend != "ray":
        raise UsageError("--address is for --backend ray")
    cfg = config.load(args.config)
    over = {}
    for name in ("window", "samples", "order"):
        if getattr(args, name) is not None:
            over[f"fill__{name}"] = getattr(args, name)
    if over:
        cfg = config.override(cfg, **over)
    f = cfg.fill
    height_m = f.library_height_m if args.height_m is None else args.height_m
    lib_seed = f.library_seed if args.library_seed is None else args.library_seed
    if args.library is None:
        args.library = f.library_terrains
    if args.library < 1:
        raise ConfigError(f"--library: needs at least 1 terrain, got {args.library}")
    if args.eval < 2:
        raise ConfigError(f"--eval: needs at least 2 terrains for the t-test, got {args.eval}")
    if not 0.0 < height_m <= 0.5:
        raise ConfigError(f"--height-m: must be in (0, 0.5] m, got {height_m}")
    eval_seeds = list(range(args.eval_seed, args.eval_seed + args.eval))
    lib_seeds = list(range(lib_seed, lib_seed + args.library))
    if set(eval_seeds) & set(lib_seeds):
        raise ConfigError(f"--eval-seed/--library-seed: evaluation seeds {eval_seeds[0]}.. overlap "
                          f"the library seeds {lib_seeds[0]}..")
    cell_m = cfg.perception.cell_m
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    t0 = time.perf_counter()
    print(f"library: {len(lib_seeds)} terrains (seeds {lib_seeds[0]}..{lib_seeds[-1]}), "
          f"{height_m * 100:.0f} cm, {cell_m * 1000:.0f} mm cells", flush=True)
    library = ft.prepare_library([rock_board(s, height_m, cell_m) for s in lib_seeds], f.window)
    kw = dict(window=f.window, samples=f.samples, seed=f.seed, order=f.order)
    from runtime.lab import sweep
    text = config.to_toml(cfg)
    tasks = [sweep.Task(f"terrain_seed{seed}", TASK_FN,
                        {"config": text, "seed": seed, "height_m": height_m,
                         "compare_orders": bool(args.compare_orders)}, {"seed": seed})
             for seed in eval_seeds]
    backend = (sweep.RayBackend(args.address) if args.backend == "ray" else
               sweep.InProcess() if args.jobs == 1 else sweep.LocalPool(min(args.jobs, len(tasks))))
    # the library travels once to each worker (Ray: through its object store)
    try:
        done = sweep.run_sweep(tasks, backend, shared={"library": library}, report_dir=out,
                               resume=args.resume, describe=_describe)
    except sweep.SweepError as e:
        raise UsageError(str(e)) from None
    if done.interrupted:
        return 130
    if done.failed:
        raise UsageError(f"{len(done.failed)} terrain(s) failed twice: " +
                         "; ".join(f"{i}: {done.rows[i]['reason']}" for i in done.failed))
    per_terrain = [{k: v for k, v in done.rows[t.run_id].items() if not k.startswith("_")}
                   for t in tasks]

    methods = [m for m in per_terrain[0] if m not in ("seed", "occluded_cells")]
    summary = {}
    for m in methods:
        summary[m] = {}
        for k in METRICS + ("cost_visible_all",):
            vals = [p[m][k] for p in per_terrain]
            summary[m][k] = None if all(math.isnan(v) for v in vals) else float(np.mean(vals))
    rivals = [m for m in methods if m != "fill_terrain" and not m.startswith("fill_terrain_")]
    next_best = min(rivals, key=lambda m: summary[m]["cost_visible"])
    t, p = te.paired_t_test([q["fill_terrain"]["cost_visible"] for q in per_terrain],
                            [q[next_best]["cost_visible"] for q in per_terrain])
    wins = {k: all(summary["fill_terrain"][k] < summary[m][k] for m in rivals
                   if summary[m][k] is not None) for k in METRICS}
    result = {
        "protocol": {"library_seeds": lib_seeds, "eval_seeds": eval_seeds, "height_m": height_m,
                     "cell_m": cell_m, "fill": kw, "walk": WALK,
                     "camera": {k: getattr(cfg.camera, k) for k in
                                ("width", "height", "hfov_deg", "mount_xyz_m", "mount_pitch_deg",
                                 "min_range_m", "max_range_m")},
                     "body_height_m": cfg.gait.body_height_m},
        "methods": summary,
        "paper": {m: dict(zip(METRICS, v)) for m, v in PAPER.items()},
        "t_test": {"metric": "cost_visible", "a": "fill_terrain", "b": next_best, "t": t, "p": p},
        "fill_terrain_beats_all": wins,
        "per_terrain": per_terrain,
        "runtime_s": time.perf_counter() - t0,
    }
    (out / "table1.json").write_text(json.dumps(result, indent=2) + "\n")
    lines = [
        "# Table I: RMSE between the true and the predicted height or cost",
        "",
        f"{len(eval_seeds)} evaluation terrains (seeds {eval_seeds[0]}..{eval_seeds[-1]}), library of "
        f"{len(lib_seeds)} (seeds {lib_seeds[0]}..{lib_seeds[-1]}), {height_m * 100:.0f} cm rocks, "
        f"{cell_m * 1000:.0f} mm cells; Fill-Terrain window {f.window}, {f.samples} samples, "
        f"{f.order} order. Ours / paper.",
        "",
        "| Algorithm | RMSE of cost at visible points | RMSE of cost at occluded points | RMSE of heights at occluded points |",
        "|---|---|---|---|",
    ]
    for m in methods:
        s = summary[m]
        pv = PAPER.get(m, (None, None, None))
        lab = LABELS.get(m, m.replace("fill_terrain_", f"Fill-Terrain, ") + " order")
        lines.append(f"| {lab} | {_fmt(s['cost_visible'])} / {_fmt(pv[0])} | "
                     f"{_fmt(s['cost_occluded'])} / {_fmt(pv[1])} | "
                     f"{_fmt(s['height_occluded'], ' m')} / {_fmt(pv[2], ' m')} |")
    lines += ["", f"Paired t-test on cost at visible points, Fill-Terrain vs {LABELS.get(next_best, next_best)}: "
              f"t = {t:.2f}, p = {p:.2g} (paper: p = 9.2e-5 vs constraints as heights).",
              "Fill-Terrain best on: " + ", ".join(f"{k} {'yes' if v else 'NO'}" for k, v in wins.items()),
              ""]
    (out / "table1.md").write_text("\n".join(lines))
    print("\n".join(lines))
    print(f"wrote {out / 'table1.json'}, {out / 'table1.md'}, {len(eval_seeds)} figures "
          f"({time.perf_counter() - t0:.0f} s)")
    return 0
