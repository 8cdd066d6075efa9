"""`rockstep bench footholds`: the planner thread's cost per new map, the foothold grid built in
full against updated from the previous map's grid, on a real sequence of onboard maps.

The sequence comes from a lockstep onboard run (cached under the user's cache dir); each map's
grid is built both ways, interleaved, and checked bit for bit. The no-fill rows use the run's
measured layer alone (what no-fill maps are) with the no-fill features.
"""
from __future__ import annotations

import argparse
import logging
import time

import numpy as np

from runtime import config

log = logging.getLogger(__name__)


def register(sub) -> None:
    p = sub.add_parser("footholds", help="foothold grid per new map: full build vs incremental update")
    p.add_argument("--config", help="TOML configuration file")
    p.add_argument("--duration", type=float, default=30.0, metavar="S",
                   help="simulated seconds of the onboard run whose maps are used (default 30)")
    p.add_argument("--terrain-height-m", type=float, default=0.06, metavar="H")
    p.add_argument("--terrain-seed", type=int, default=3, metavar="S")
    p.add_argument("--rounds", type=int, default=3, help="timed rounds over the sequence (default 3)")
    p.set_defaults(func=run)


def map_sequence(cfg: config.Config, duration_s: float, progress=print) -> list[dict]:
    """Every map version of a lockstep onboard run (filled heights, measured layer, cost,
    bound), cached."""
    from runtime.commands.run import run_crossing
    from sim_backend.rockgen import cache_root

    s = cfg.sim
    path = cache_root() / "maps" / (f"onboard-{s.terrain}-{s.terrain_height_m * 100:.0f}cm-seed"
                                    f"{s.terrain_seed}-{duration_s:.0f}s-{cfg.perception.cell_m * 1000:.1f}mm.npz")
    if not path.is_file():
        progress(f"recording the maps of a {duration_s:.0f} s lockstep onboard run ...")
        maps, last = {}, [-1]

        def hook(t_s, crawl, onboard):
            snap = onboard.maps.latest()
            if snap.version != last[0] and onboard.maps.ready:
                last[0] = snap.version
                k = len(maps) // 4
                for key, a in (("h", snap.heights), ("m", onboard.maps.measured), ("c", snap.cost),
                               ("b", snap.upper_bound)):
                    maps[f"{key}{k:04d}"] = np.array(a)
        run_crossing(config.override(cfg, loop__clock="sim", perception__mode="onboard"),
                     duration_s=duration_s, hook=hook)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, **maps)
        tmp.replace(path)
    with np.load(path) as z:
        n = len(z.files) // 4
        return [{k: z[f"{k}{i:04d}"] for k in "hmcb"} for i in range(n)]


def run(args: argparse.Namespace) -> int:
    from control.footholds import FootholdWeights, MapSnapshot, foothold_grid
    from runtime.onboard import map_spec_for_course

    if args.rounds < 1 or not args.duration > 0:
        raise config.ConfigError("--rounds must be >= 1 and --duration > 0")
    cfg = config.override(config.load(args.config), sim__terrain="rocks",
                          sim__terrain_height_m=args.terrain_height_m,
                          sim__terrain_seed=args.terrain_seed, fill__library_terrains=3)
    logging.getLogger().setLevel(logging.WARNING)
    seq = map_sequence(cfg, args.duration)
    spec = map_spec_for_course(cfg)
    pl = cfg.planner
    print(f"{len(seq)} maps of {spec.shape[0]}×{spec.shape[1]} cells; {args.rounds} rounds, "
          "full and incremental interleaved per map")
    print(f"{'features':10} {'full p50 ms':>11} {'incr p50 ms':>11} {'ratio':>6} "
          f"{'full max ms':>11} {'incr max ms':>11} {'identical':>9}")
    for name, layer, ignore in (("fill", "h", False), ("no-fill", "m", True)):
        w = FootholdWeights(max_slope=pl.max_slope, max_drop_m=pl.max_drop_m, ignore_missing=ignore)
        snaps = [MapSnapshot(m[layer], spec.cell_m, tuple(spec.origin_xy), cost=m["c"],
                             upper_bound=m["b"], version=i + 1) for i, m in enumerate(seq)]
        full_s, inc_s, identical = [], [], True
        for _ in range(args.rounds):
            prev = foothold_grid(snaps[0], w)
            for s in snaps[1:]:
                t0 = time.perf_counter()
                full = foothold_grid(s, w)
                t1 = time.perf_counter()
                inc = foothold_grid(s, w, previous=prev)
                t2 = time.perf_counter()
                full_s.append(t1 - t0)
                inc_s.append(t2 - t1)
                identical &= all(np.array_equal(a, b, equal_nan=True) for a, b in (
                    (full.cost, inc.cost), (full.cost_relaxed, inc.cost_relaxed),
                    (full.heights, inc.heights), (full.heights_dilated, inc.heights_dilated)))
                prev = inc
        f, i = np.array(full_s) * 1e3, np.array(inc_s) * 1e3
        print(f"{name:10} {np.median(f):>11.1f} {np.median(i):>11.1f} {np.median(f) / np.median(i):>6.2f} "
              f"{f.max():>11.1f} {i.max():>11.1f} {'yes' if identical else 'NO':>9}")
    return 0
