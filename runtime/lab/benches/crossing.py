"""`rockstep bench crossing`: crawl across the course over heights × seeds, print the success table.

Each run is the full `rockstep run --sim` crossing in lockstep (deterministic per seed), one task
of a sweep (runtime.lab.sweep): on a local process pool, one run per core by default, or on a Ray
cluster; each finished run prints a progress line and, with --report, is kept for --resume.
"""
from __future__ import annotations

import argparse
import hashlib
import itertools
import json
import os
import time
import tomllib
from pathlib import Path

import numpy as np

from runtime import config
from runtime.commands import UsageError
from runtime.lab import sweep
from runtime.lab.sweep import Task


def register(sub) -> None:
    p = sub.add_parser("crossing", help="success table of the crawl across rock courses (heights × seeds)")
    p.add_argument("--config", help="TOML configuration file")
    p.add_argument("--heights", default="0.0,0.03,0.06,0.12", metavar="H,H,...",
                   help="maximum height differences of the rock boards (m); 0 is flat ground")
    p.add_argument("--seeds", type=int, default=10, metavar="N", help="terrain seeds 0..N-1 per height")
    p.add_argument("--seed0", type=int, default=0, metavar="S", help="first seed")
    p.add_argument("--terrain", choices=("paper", "rocks"), default="paper",
                   help="rock boards: the paper's generator (default) or the quick procedural slabs")
    p.add_argument("--perception", default="oracle", metavar="MODE,...",
                   help="map sources to compare: onboard, no-fill, oracle (comma-separated)")
    p.add_argument("--camera", metavar="STEREO,...",
                   help="sim cameras to compare: ideal, rendered (default: the config's [camera] stereo)")
    p.add_argument("--grid", action="append", default=[], metavar="SECTION.KEY=V1,V2,...",
                   help="also sweep a configuration key over these values (repeatable; the table is "
                        "grouped by them), e.g. planner.stability_margin_m=0.015,0.02")
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="local: a process pool on this machine (default); ray: a Ray cluster "
                        "(the cluster extra; a local Ray instance without --address)")
    p.add_argument("--address", metavar="ADDR", help="--backend ray: join this cluster (host:port, or auto)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, metavar="J",
                   help="local backend: parallel runs (default: one per core); ray runs one per "
                        "cluster CPU")
    p.add_argument("--report", metavar="DIR", help="write DIR/runs/<run>.json as each run finishes, "
                   "and DIR/crossing.json with every run at the end")
    p.add_argument("--resume", action="store_true",
                   help="take the runs already in --report DIR with the same configuration instead "
                        "of running them again")
    p.set_defaults(func=run)


TIMING_KEYS = ("wall_s", "rtf", "compute_p99_s", "compute_p50_s", "cpu_p99_s", "cpu_p50_s",
               "plan_max_s", "latency_p95_s")   # wall-clock measurements: the rest is deterministic


def crossing_task(inputs: dict, shared: dict) -> dict:
    """One crossing (a sweep task): the run's configuration as TOML text in, its row out."""
    import tomllib
    cfg = config.from_dict(tomllib.loads(inputs["config"]))
    if cfg.perception.mode == "onboard" and "library" in shared:
        cfg = config.override(cfg, fill__library_path=str(_install_library(shared["library"])))
    from runtime.warmup import CONTROL_MODULES
    sweep.warm_kernels_once(CONTROL_MODULES if cfg.perception.mode == "oracle" else None)
    from runtime.commands.run import run_crossing
    t0 = time.perf_counter()
    labels = inputs["labels"]
    try:
        s = run_crossing(cfg)
    except Exception as e:  # a run that raises is a failed run, with its reason
        return {**labels, "success": False,
                "reason": f"error: {type(e).__name__}: {e}", "wall_s": time.perf_counter() - t0}
    c = s["crossing"]
    extra = {}
    if "perception" in s:
        p = s["perception"]
        extra = {"latency_p95_s": p["latency_p95_s"], "map_rmse_m": p["map_rmse_measured_m"],
                 "frames": p["frames"], "rejected": p["rejected"],
                 "ahead_cells": p.get("ahead_cells", 0), "ahead_wrong": p.get("ahead_wrong", 0)}
    return {**labels, "success": c["success"], "reason": c["reason"],
            "rtf": s["sim"]["realtime_factor"], "final_error_m": c.get("final_position_error_m", float("nan")),
            **extra,
            "distance_m": c["distance_m"], "time_s": c["time_s"], "speed_m_s": c["speed_m_s"],
            "min_margin_m": c["min_stability_margin_m"],
            "below_margin_frac": c["swing_ticks_below_margin_frac"],
            "slip_p50_m": c["slip_per_stance_p50_m"], "slip_max_m": c["slip_per_stance_max_m"],
            "saturated_frac": c["saturated_tick_frac"], "swing_collisions": c["swing_collisions"],
            "steps": c["steps"], "limb_contact_s": c["limb_contact_s"],
            "compute_p99_s": s["loop"]["compute_p99_s"], "compute_p50_s": s["loop"]["compute_p50_s"],
            "cpu_p99_s": s["loop"]["controller_cpu_p99_s"], "cpu_p50_s": s["loop"]["controller_cpu_p50_s"],
            "plan_max_s": c["controller"]["plan_max_s"], "wall_s": time.perf_counter() - t0}


def _install_library(blob: bytes) -> Path:
    """The sweep's Fill-Terrain library in this worker's cache (written once per content)."""
    from sim_backend.rockgen import cache_root
    path = cache_root() / "libraries" / f"sweep-{hashlib.sha256(blob).hexdigest()[:16]}.npz"
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_bytes(blob)
        os.replace(tmp, path)
    return path


def _heights(text: str) -> list[float]:
    try:
        hs = [float(h) for h in text.split(",") if h.strip()]
    except ValueError:
        raise config.ConfigError(f"--heights: expected comma-separated metres, got {text!r}") from None
    if not hs or any(not 0.0 <= h <= 0.2 for h in hs):
        raise config.ConfigError(f"--heights: each height must be within 0 .. 0.2 m, got {text!r}")
    return hs


SWEPT = {"sim.terrain_seed", "sim.terrain_height_m", "sim.terrain", "perception.mode", "camera.stereo"}


def parse_grid(items: list[str], cfg: config.Config) -> list[tuple[str, list]]:
    """`section.key=v1,v2` items as (key, values); each value is checked as a --set would be."""
    grid = []
    for item in items:
        name, eq, text = item.partition("=")
        name = name.strip()
        section, dot, key = name.partition(".")
        if not (eq and dot and text.strip()):
            raise config.ConfigError(f"--grid {item!r}: expected section.key=v1,v2,...")
        if section not in config.SECTIONS:
            raise config.ConfigError(f"--grid {item!r}: unknown section [{section}]; sections are "
                                     f"{', '.join(config.SECTIONS)}")
        if name in SWEPT:
            raise config.ConfigError(f"--grid {item!r}: {name} is already swept (--heights, --seeds, "
                                     "--terrain, --perception, --camera)")
        if any(g[0] == name for g in grid):
            raise config.ConfigError(f"--grid {item!r}: {name} is given twice")
        values = []
        for v in text.split(","):
            try:
                value = tomllib.loads(f"v = {v.strip()}")["v"]
            except tomllib.TOMLDecodeError:
                value = v.strip()
            try:
                config.override(cfg, **{f"{section}__{key}": value})
            except config.ConfigError as e:
                raise config.ConfigError(f"--grid {item!r}: {e}") from None
            values.append(value)
        grid.append((name, values))
    return grid


def _grid_points(grid: list[tuple[str, list]]) -> list[dict]:
    return [dict(zip([g[0] for g in grid], combo)) for combo in itertools.product(*[g[1] for g in grid])]


def _run_id(mode, camera, height, seed, point) -> str:
    rid = f"{mode}_{camera}_h{height * 100:g}cm_seed{seed}"
    for k, v in point.items():
        rid += f"_{k}={v}"
    return rid.replace("/", "-").replace(" ", "")


def make_tasks(cfg: config.Config, modes, cameras, heights, seeds, terrain, grid) -> list[Task]:
    """One task per run: its whole configuration as TOML text, and the labels of its table row."""
    tasks = []
    for point in _grid_points(grid):
        base = config.override(cfg, **{k.replace(".", "__", 1): v for k, v in point.items()}) if point else cfg
        for m in modes:
            for cam in cameras:
                for h in heights:
                    for seed in seeds:
                        run_cfg = config.override(base, sim__terrain_seed=seed, sim__terrain_height_m=h,
                                                  sim__terrain="flat" if h == 0 else terrain,
                                                  perception__mode=m, camera__stereo=cam)
                        labels = {"mode": m, "camera": cam, "height_m": h, "seed": seed}
                        if point:
                            labels["grid"] = point
                        tasks.append(Task(_run_id(m, cam, h, seed, point), TASK_FN,
                                          {"config": config.to_toml(run_cfg), "labels": labels}, labels))
    return tasks


TASK_FN = f"{__name__}:crossing_task"


def _describe(r: dict) -> str:
    ok = "ok  " if r["success"] else "FAIL"
    extra = (f"{r.get('distance_m', 0):.2f} m {r.get('speed_m_s', 0) * 100:.1f} cm/s"
             if "distance_m" in r else "")
    if "map_rmse_m" in r:
        extra += (f" map {r['map_rmse_m'] * 1000:.2f} mm, ahead > 2 cm "
                  f"{r.get('ahead_wrong', 0)}/{r.get('ahead_cells', 0)}")
    grid = "".join(f" {k}={v}" for k, v in r.get("grid", {}).items())
    return (f"{r['mode']:8} {r.get('camera', '')} h {r['height_m'] * 100:4.1f} cm seed {r['seed']:3d}{grid} "
            f"{ok} {extra}  {'' if r['success'] else r['reason']}  ({r.get('wall_s', float('nan')):.0f} s)")


def run(args: argparse.Namespace) -> int:
    heights = _heights(args.heights)
    if args.seeds < 1:
        raise config.ConfigError(f"--seeds: must be >= 1, got {args.seeds}")
    if args.jobs < 1:
        raise config.ConfigError(f"--jobs: must be >= 1, got {args.jobs}")
    modes = [m.strip() for m in args.perception.split(",") if m.strip()]
    bad = [m for m in modes if m not in ("onboard", "no-fill", "oracle")]
    if not modes or bad:
        raise config.ConfigError(f"--perception: {args.perception!r}; expected a comma-separated "
                                 "list of onboard, no-fill, oracle")
    if args.resume and not args.report:
        raise UsageError("--resume needs --report DIR (where the finished runs are)")
    if args.address and args.backend != "ray":
        raise UsageError("--address is for --backend ray")
    cfg = config.load(args.config)
    cameras = ([c.strip() for c in args.camera.split(",") if c.strip()] if args.camera
               else [cfg.camera.stereo])
    if not cameras or any(c not in ("ideal", "rendered") for c in cameras):
        raise config.ConfigError(f"--camera: {args.camera!r}; expected a comma-separated list of "
                                 "ideal, rendered")
    grid = parse_grid(args.grid, cfg)
    seeds = list(range(args.seed0, args.seed0 + args.seeds))
    tasks = make_tasks(cfg, modes, cameras, heights, seeds, args.terrain, grid)
    shared = {}
    if "onboard" in modes:
        from runtime.assembly import library_file
        # built once here; every run receives its contents (a cluster node need not have it)
        shared["library"] = library_file(cfg, progress=lambda m: print(m, flush=True)).read_bytes()
    # compile every numba kernel into the cache once here: parallel runs that each compile them
    # on a fresh install raced for the cores, and an onboard run's worker missed its start timeout
    from runtime.warmup import CONTROL_MODULES, warm_all
    t_warm = time.perf_counter()
    warm_all(CONTROL_MODULES if modes == ["oracle"] else None)
    print(f"numba kernels ready in {time.perf_counter() - t_warm:.1f} s", flush=True)
    n_grid = len(_grid_points(grid))
    backend = (sweep.LocalPool(min(args.jobs, len(tasks))) if args.backend == "local"
               else sweep.RayBackend(args.address))
    print(f"crossing: {len(tasks)} runs ({len(modes)} modes × {len(cameras)} cameras × {len(heights)} "
          f"heights × {args.seeds} seeds{f' × {n_grid} grid points' if grid else ''}, {args.terrain} "
          f"boards), " + (f"{args.jobs} in parallel" if args.backend == "local" else
                          f"on Ray ({args.address or 'a local instance'})"), flush=True)
    try:
        out = sweep.run_sweep(tasks, backend, shared=shared, report_dir=args.report,
                              resume=args.resume, describe=_describe)
    except sweep.SweepError as e:
        raise UsageError(str(e)) from None
    if out.interrupted:
        return 130
    results = [out.rows[t.run_id] for t in tasks]
    for point in _grid_points(grid):
        for m in modes:
            for cam in cameras:
                head = f"\nperception {m}" + (f", camera {cam}" if len(cameras) > 1 else "")
                head += "".join(f", {k} = {v}" for k, v in point.items())
                print(head)
                print_table([r for r in results if r["mode"] == m and r.get("camera", cam) == cam
                             and r.get("grid", {}) == point], heights)
    if args.report:
        out_dir = Path(args.report)
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "crossing.json").write_text(json.dumps(
            sorted(results, key=lambda r: (r["mode"], r.get("camera", ""), json.dumps(r.get("grid", {}), sort_keys=True),
                                           r["height_m"], r["seed"])), indent=2) + "\n")
        print(f"report: {out_dir / 'crossing.json'}")
    if out.failed:
        print(f"{len(out.failed)} run(s) failed twice: {', '.join(out.failed)}")
        return 1
    return 0


def print_table(results: list[dict], heights: list[float]) -> None:
    print()
    print(f"{'height':>7} {'success':>9} {'speed cm/s':>11} {'time s':>7} {'min margin cm':>14} "
          f"{'slip p50/max mm':>16} {'saturated %':>12} {'coll/100 steps':>15} {'compute p99 µs':>15} "
          f"{'cpu p50/p99 µs':>15} {'RTF':>5} {'pose err mm':>11} {'percep p95 ms':>13}")
    for h in heights:
        rs = [r for r in results if r["height_m"] == h]
        ok = [r for r in rs if r["success"]]
        full = [r for r in rs if "distance_m" in r]
        med = lambda key, rr=ok: float(np.median([r[key] for r in rr])) if rr else float("nan")  # noqa: E731
        steps = sum(r["steps"] for r in full)
        coll = sum(r["swing_collisions"] for r in full)
        margin = min((r["min_margin_m"] for r in full), default=float("nan"))
        slip_max = max((r["slip_max_m"] for r in full), default=float("nan"))
        print(f"{h * 100:5.1f}cm {len(ok):>4}/{len(rs):<4} {med('speed_m_s') * 100:>11.1f} "
              f"{med('time_s'):>7.1f} {margin * 100:>14.1f} "
              f"{med('slip_p50_m', full) * 1000:>8.1f}/{slip_max * 1000:<7.1f} "
              f"{med('saturated_frac', full) * 100:>12.1f} "
              f"{(100 * coll / steps if steps else float('nan')):>15.2f} "
              f"{med('compute_p99_s', full) * 1e6:>15.0f} "
              f"{med('cpu_p50_s', full) * 1e6:>7.0f}/{med('cpu_p99_s', full) * 1e6:<7.0f} "
              f"{med('rtf', full):>5.1f} {med('final_error_m', full) * 1000:>11.1f} "
              f"{(med('latency_p95_s', full) * 1000 if full and 'latency_p95_s' in full[0] else float('nan')):>13.0f}")
    fails = [r for r in results if not r["success"]]
    if fails:
        print("failures:")
        for r in sorted(fails, key=lambda r: (r["height_m"], r["seed"])):
            print(f"  h {r['height_m'] * 100:.1f} cm seed {r['seed']}: {r['reason']}")
