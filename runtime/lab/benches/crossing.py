"""`rockstep bench crossing`: crawl across the course over heights × seeds, print the success table.

Each run is the full `rockstep run --sim` crossing in lockstep (deterministic per seed); runs go
to worker processes, one per core by default, and each finished run prints a progress line.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

from firmware_iface.lifecycle import die_with_parent
from runtime import config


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
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, metavar="J",
                   help="parallel runs (default: one per core)")
    p.add_argument("--report", metavar="DIR", help="write DIR/crossing.json with every run")
    p.set_defaults(func=run)


def _one(job: tuple) -> dict:
    cfg_dict, height, seed, terrain, mode = job
    import logging
    logging.getLogger().setLevel(logging.WARNING)
    from runtime.commands.run import run_crossing
    cfg = config.from_dict(cfg_dict)
    over = dict(sim__terrain_seed=seed, sim__terrain_height_m=height,
                sim__terrain="flat" if height == 0 else terrain, perception__mode=mode)
    cfg = config.override(cfg, **over)
    t0 = time.perf_counter()
    try:
        s = run_crossing(cfg)
    except Exception as e:  # a crashed run is a failed run, with its reason
        return {"mode": mode, "height_m": height, "seed": seed, "success": False,
                "reason": f"error: {type(e).__name__}: {e}", "wall_s": time.perf_counter() - t0}
    c = s["crossing"]
    extra = {}
    if "perception" in s:
        p = s["perception"]
        extra = {"latency_p95_s": p["latency_p95_s"], "map_rmse_m": p["map_rmse_measured_m"],
                 "frames": p["frames"], "rejected": p["rejected"]}
    return {"mode": mode, "height_m": height, "seed": seed, "success": c["success"], "reason": c["reason"],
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


def _heights(text: str) -> list[float]:
    try:
        hs = [float(h) for h in text.split(",") if h.strip()]
    except ValueError:
        raise config.ConfigError(f"--heights: expected comma-separated metres, got {text!r}") from None
    if not hs or any(not 0.0 <= h <= 0.2 for h in hs):
        raise config.ConfigError(f"--heights: each height must be within 0 .. 0.2 m, got {text!r}")
    return hs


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
    cfg = config.load(args.config)
    if "onboard" in modes:
        from runtime.assembly import library_file
        library_file(cfg, progress=lambda m: print(m, flush=True))   # once, before the pool
    # compile every numba kernel into the cache once here: parallel runs that each compile them
    # on a fresh install raced for the cores, and an onboard run's worker missed its start timeout
    from runtime.warmup import warm_all
    t_warm = time.perf_counter()
    warm_all()
    print(f"numba kernels ready in {time.perf_counter() - t_warm:.1f} s", flush=True)
    cfg_dict = config.to_dict(cfg)
    jobs = [(cfg_dict, h, args.seed0 + k, args.terrain, m)
            for m in modes for h in heights for k in range(args.seeds)]
    print(f"crossing: {len(jobs)} runs ({len(modes)} modes × {len(heights)} heights × {args.seeds} "
          f"seeds, {args.terrain} boards), {args.jobs} in parallel", flush=True)
    results = []
    t0 = time.perf_counter()
    # not multiprocessing.Pool: its daemonic workers could not start an onboard run's
    # perception process
    with ProcessPoolExecutor(min(args.jobs, len(jobs)), mp_context=mp.get_context("spawn"),
                             initializer=die_with_parent) as pool:
        for fut in as_completed([pool.submit(_one, j) for j in jobs]):
            r = fut.result()
            results.append(r)
            ok = "ok  " if r["success"] else "FAIL"
            extra = (f"{r.get('distance_m', 0):.2f} m {r.get('speed_m_s', 0) * 100:.1f} cm/s"
                     if "distance_m" in r else "")
            print(f"[{len(results):3d}/{len(jobs)}] {r['mode']:8} h {r['height_m'] * 100:4.1f} cm seed {r['seed']:3d} "
                  f"{ok} {extra}  {'' if r['success'] else r['reason']}  "
                  f"({r['wall_s']:.0f} s, {time.perf_counter() - t0:.0f} s elapsed)", flush=True)
    for m in modes:
        print(f"\nperception {m}")
        print_table([r for r in results if r["mode"] == m], heights)
    if args.report:
        out = Path(args.report)
        out.mkdir(parents=True, exist_ok=True)
        (out / "crossing.json").write_text(json.dumps(sorted(results, key=lambda r: (r["mode"], r["height_m"], r["seed"])),
                                                      indent=2) + "\n")
        print(f"report: {out / 'crossing.json'}")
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
