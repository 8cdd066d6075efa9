"""`rockstep bench fill`: Fill-Terrain on a 200 x 200 map (1 m at 5 mm), 30 % occluded.

Times the numba kernel after warm-up (median of repeats, both fill orders) and the plain-numpy
reference of the same algorithm on a smaller map, and prints the per-filled-cell ratio.

With --log, it times instead the Fill-Terrain calls the worker made on a crossing's logged frames
(replayed to record them), and with --against FILE also another fill_terrain.py (an older
version, say), the two interleaved pass by pass, with whether their fills are identical.
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from runtime import config


def occlusion_case(board: np.ndarray, fraction: float, seed: int):
    """Heights with `fraction` of cells occluded in rock-shadow-like blobs, and a bound 0..1 cm
    above the truth over them."""
    rng = np.random.default_rng(seed)
    nx, ny = board.shape
    missing = np.zeros(board.shape, bool)
    while missing.mean() < fraction:
        x, y = rng.integers(0, nx), rng.integers(0, ny)
        a, b = rng.integers(3, max(4, nx // 12)), rng.integers(3, max(4, ny // 12))
        missing[x:x + a, y:y + b] = True
    H = board.copy()
    H[missing] = np.nan
    U = np.full(board.shape, np.inf)
    U[missing] = board[missing] + rng.uniform(0.0, 0.01, int(missing.sum()))
    return H, U, missing


def _library(cfg, n: int, cell_m: float):
    from sim_backend import rockgen
    from sim_backend.terrain import procedural_rocks

    f = cfg.fill
    seeds = range(f.library_seed, f.library_seed + n)
    cached = all(rockgen._cache_path(s, 200, 0.001, None).is_file() for s in seeds)
    if cached:
        return [rockgen.rock_board(s, f.library_height_m, cell_m) for s in seeds], "paper generator (cached)"
    return ([procedural_rocks(s, f.library_height_m, cell_m) for s in seeds],
            "procedural rocks (paper terrains not cached; run eval-terrain once)")


def _board(cfg, cell_m: float) -> np.ndarray:
    """The first evaluation terrain (seed 0) if cached, else a procedural one: not in the library."""
    from sim_backend import rockgen
    from sim_backend.terrain import procedural_rocks

    if rockgen._cache_path(0, 200, 0.001, None).is_file():
        return rockgen.rock_board(0, cfg.fill.library_height_m, cell_m)
    return procedural_rocks(0, cfg.fill.library_height_m, cell_m)


def register(sub) -> None:
    p = sub.add_parser("fill", help="Fill-Terrain speed: numba kernel vs plain-numpy reference")
    p.add_argument("--config", help="TOML configuration file ([fill])")
    p.add_argument("--size", type=int, default=200, help="map side in cells (200 = 1 m at 5 mm)")
    p.add_argument("--occluded", type=float, default=0.3, help="occluded fraction")
    p.add_argument("--repeats", type=int, default=7, help="timed repeats of the numba fill")
    p.add_argument("--window", type=int, help="override [fill] window")
    p.add_argument("--ref-size", type=int, default=40, help="map side of the numpy reference run")
    p.add_argument("--log", metavar="LOG", help="time the fill calls of a crossing's telemetry log")
    p.add_argument("--against", metavar="FILE",
                   help="with --log: another fill_terrain.py to time beside this one, interleaved")
    p.set_defaults(func=run)


def _logged_calls(path: str) -> tuple[list[dict], config.Config]:
    """The worker's Fill-Terrain calls on a log's frames (replaying the pipeline to record them),
    and the log's configuration."""
    import perception.fill_terrain as ft
    from runtime.commands.replay import load_session, replay

    calls, real = [], ft.fill_terrain

    def record(heights, upper_bound, library, **kw):
        out = real(heights, upper_bound, library, **kw)
        calls.append({"args": (np.array(heights), np.array(upper_bound)), "kw": dict(kw), "out": out})
        return out

    session = load_session(path)
    ft.fill_terrain = record
    try:
        replay(session)
    finally:
        ft.fill_terrain = real
    return calls, config.from_dict(session["config"][0]["config"])


def _run_log(args: argparse.Namespace) -> int:
    import importlib.util

    import perception.fill_terrain as ft
    from runtime.assembly import library_file

    calls, cfg = _logged_calls(args.log)
    if not calls:
        raise config.ConfigError(f"{args.log}: no Fill-Terrain calls (an onboard crossing log?)")
    with np.load(library_file(cfg)) as z:
        maps = [z[k] for k in sorted(z.files)]
    impls = {"this": ft}
    if args.against:
        spec = importlib.util.spec_from_file_location("fill_terrain_against", args.against)
        if spec is None:
            raise config.ConfigError(f"--against: {args.against} is not a Python file")
        other = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = other               # dataclasses look their module up
        spec.loader.exec_module(other)
        impls = {"against": other, "this": ft}
    cells = sum(int(c["kw"]["mask"].sum()) for c in calls)
    print(f"{len(calls)} fill calls of {args.log}, {cells} filled cells; {args.repeats} passes, interleaved")
    libs = {k: m.prepare_library(maps, calls[0]["kw"]["window"]) for k, m in impls.items()}
    total = {k: [] for k in impls}
    per_call = {k: np.full(len(calls), np.inf) for k in impls}
    same = {k: True for k in impls}
    for k, m in impls.items():                       # compile or load from the cache first
        c = calls[0]
        m.fill_terrain(*c["args"], libs[k], **c["kw"])
    for rep in range(args.repeats):
        for k, m in impls.items():
            t0 = time.process_time()
            for i, c in enumerate(calls):
                t = time.process_time()
                out = m.fill_terrain(*c["args"], libs[k], **c["kw"])
                per_call[k][i] = min(per_call[k][i], time.process_time() - t)
                if rep == 0:
                    same[k] &= bool(np.array_equal(out, c["out"], equal_nan=True))
            total[k].append(time.process_time() - t0)
    for k in impls:
        med = float(np.median(total[k]))
        print(f"  {k:8s} CPU a pass median {med:.3f} s ({med / cells * 1e6:.2f} µs a filled cell); "
              f"per call (best of passes) p50 {np.median(per_call[k]) * 1e3:.1f} ms, p95 "
              f"{np.percentile(per_call[k], 95) * 1e3:.1f} ms; fills identical to the log's: {same[k]}")
    if args.against:
        print(f"this / against: {np.median(total['this']) / np.median(total['against']):.2f}")
    return 0


def run(args: argparse.Namespace) -> int:
    from perception.fill_terrain import (ORDERS, fill_terrain, fill_terrain_numpy,
                                         prepare_library)

    cfg = config.load(args.config)
    if args.against and not args.log:
        raise config.ConfigError("--against: needs --log (the calls to time both on)")
    if args.log:
        return _run_log(args)
    if args.window is not None:
        cfg = config.override(cfg, fill__window=args.window)
    f = cfg.fill
    cell_m = cfg.perception.cell_m
    if not 0.0 < args.occluded < 1.0:
        raise config.ConfigError(f"--occluded: must be in (0, 1), got {args.occluded}")
    if args.size < f.window or args.ref_size < f.window:
        raise config.ConfigError(f"--size/--ref-size: must be at least the window ({f.window})")
    maps, source = _library(cfg, f.library_terrains, cell_m)
    lib = prepare_library(maps, f.window)
    board = _board(cfg, cell_m)[:args.size, :args.size].copy()
    H, U, missing = occlusion_case(board, args.occluded, 0)
    print(f"library: {len(maps)} maps, {source}; window {f.window}, {f.samples} samples")
    print(f"map {H.shape[0]}x{H.shape[1]}, {missing.mean() * 100:.0f} % occluded "
          f"({int(missing.sum())} cells)")
    kw = dict(window=f.window, samples=f.samples, seed=f.seed)
    results = {}
    for order in ORDERS:
        t = time.perf_counter()
        fill_terrain(H, U, lib, order=order, **kw)
        first = time.perf_counter() - t
        ts, cpu = [], []
        for _ in range(args.repeats):
            t, c = time.perf_counter(), time.process_time()
            fill_terrain(H, U, lib, order=order, **kw)
            ts.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
        # CPU time of this single-threaded process is what one core costs; wall time also counts
        # the time other processes on a busy machine held the core.
        results[order] = float(np.median(cpu))
        print(f"  numba {order:8s}: CPU median {results[order] * 1e3:6.1f} ms, wall median "
              f"{np.median(ts) * 1e3:6.1f} ms (min {min(ts) * 1e3:.1f}; first call incl. cache "
              f"load {first * 1e3:.0f} ms); {results[order] / missing.sum() * 1e6:.2f} µs CPU per "
              "filled cell")
    n = args.ref_size
    Hs, Us, ms = occlusion_case(board[:n, :n].copy(), args.occluded, 0)
    t = time.process_time()
    ref = fill_terrain_numpy(Hs, Us, maps, order=f.order, **kw)
    t_ref = time.process_time() - t
    t = time.process_time()
    got = fill_terrain(Hs, Us, lib, order=f.order, **kw)
    t_nb = time.process_time() - t
    agree = float(np.nanmax(np.abs(got - ref)))
    per_ref, per_nb = t_ref / ms.sum(), t_nb / ms.sum()
    print(f"reference {n}x{n} ({int(ms.sum())} cells, {f.order}, CPU time): numpy {t_ref * 1e3:.0f} ms "
          f"= {per_ref * 1e6:.0f} µs/cell, numba {t_nb * 1e3:.1f} ms = {per_nb * 1e6:.2f} µs/cell, "
          f"ratio {per_ref / per_nb:.0f}x; max |numba - numpy| = {agree:.1e} m")
    from perception.costmap import cost_map

    filled = fill_terrain(H, U, lib, order=f.order, **kw)
    cpu = []
    for _ in range(args.repeats):
        c = time.process_time()
        cost_map(filled, cell_m)
        cpu.append(time.process_time() - c)
    print(f"cost_map {H.shape[0]}x{H.shape[1]} (3 radii, 4 features each): CPU median "
          f"{np.median(cpu) * 1e3:.1f} ms")
    best = results[f.order]
    print(f"target 200 ms / goal 100 ms on {args.size}x{args.size}: {f.order} order CPU "
          f"{best * 1e3:.1f} ms -> {'goal met' if best <= 0.1 else 'target met' if best <= 0.2 else 'MISSED'}")
    return 0
