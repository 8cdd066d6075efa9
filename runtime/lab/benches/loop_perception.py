"""`rockstep bench loop-perception`: does onboard perception disturb the real-time loop?

Wall-clock crossings of the same course, one after another in one command: the oracle map
(perception off) and onboard perception with each capture path, side by side: missed deadlines,
lateness, tick compute, the perception hook's own time per tick (all ticks, and the ticks where
a result arrived) and capture → cost map latency. The load average is printed beside each row.
Beside them each tick's own CPU time (thread time: what the load does not add): the controller's
p99 and largest, the whole tick's (read, controller, write, hook) largest, and the ticks whose own
CPU time exceeded one period, each attributed to its largest part.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
from collections import Counter
from pathlib import Path

from runtime import config


def register(sub) -> None:
    p = sub.add_parser("loop-perception",
                       help="wall-clock crossing: loop timing with perception off (oracle) vs onboard")
    p.add_argument("--config", help="TOML configuration file")
    p.add_argument("--goal-x-m", type=float, default=0.7, metavar="X", help="course length (goal x, m)")
    p.add_argument("--terrain-height-m", type=float, default=0.06, metavar="H")
    p.add_argument("--terrain-seed", type=int, default=0, metavar="S")
    p.add_argument("--runs", default="oracle,onboard:async", metavar="MODE[:CAPTURE[:NICE]],...",
                   help="rows in order, e.g. oracle,onboard:inline,onboard:async:0 (NICE overrides "
                        "[perception] helper_nice)")
    p.add_argument("--repeat", type=int, default=1, metavar="N", help="run the row list N times")
    p.add_argument("--json", metavar="FILE", help="write every row")
    p.add_argument("--trace-misses", action="store_true",
                   help="at each overrunning tick note what the process's other threads run")
    p.set_defaults(func=run)


def _rows(text: str) -> list[tuple[str, str, int | None]]:
    rows = []
    for item in (t.strip() for t in text.split(",") if t.strip()):
        mode, _, rest = item.partition(":")
        capture, _, nice = rest.partition(":")
        if mode not in ("oracle", "onboard", "no-fill") or capture not in ("", "inline", "async", "auto") \
                or not (nice == "" or nice.isdigit() and int(nice) <= 19):
            raise config.ConfigError(f"--runs: {item!r}: expected oracle or onboard|no-fill"
                                     "[:inline|async[:NICE 0..19]]")
        rows.append((mode, capture or "auto", int(nice) if nice else None))
    if not rows:
        raise config.ConfigError("--runs: nothing to run")
    return rows


def _parts_line(row: dict) -> str:
    """Where capture → cost map time goes: camera (trigger to the frame in the worker's slot; the
    render process's own wall and CPU time beside it), hand-over and queues, the worker (its CPU
    time is the stages line's worker_cpu), the result's way to the tick that gives the planner
    its map; p50/p95 of each, and their means over the frames at or above the latency's p95."""
    import numpy as np
    parts = np.array(row.get("frame_parts_s") or np.zeros((0, 4)), float).reshape(-1, 4)
    if parts.shape[0] == 0:
        return "cap→cost by part: no frames"
    lat = parts.sum(axis=1)
    tail = parts[lat >= np.percentile(lat, 95)].mean(axis=0)
    q = lambda a: f"{np.median(a) * 1e3:.0f}/{np.percentile(a, 95) * 1e3:.0f}"  # noqa: E731
    render = (f" (its render {row['render_p50_s'] * 1e3:.0f}/{row['render_p95_s'] * 1e3:.0f}, "
              f"CPU {row['render_cpu_p50_s'] * 1e3:.0f}/{row['render_cpu_p95_s'] * 1e3:.0f})"
              if np.isfinite(row.get("render_p50_s", np.nan)) else "")
    cpu = np.array(row.get("frame_cpu_s") or np.zeros((0, 2)), float).reshape(-1, 2).sum(axis=1)
    cpu = cpu[np.isfinite(cpu)]
    floor = (f"; CPU a frame (render + worker; a loaded machine inflates it too) "
             f"{q(cpu)}" if cpu.size else "")
    return (f"cap→cost by part, p50/p95 ms: camera {q(parts[:, 0])}{render}  hand-over and queues "
            f"{q(parts[:, 1])}  worker {q(parts[:, 2])}  result to the planner {q(parts[:, 3])}; "
            f"frames at the p95 and above (mean ms): camera {tail[0] * 1e3:.0f}  hand-over "
            f"{tail[1] * 1e3:.0f}  worker {tail[2] * 1e3:.0f}  result {tail[3] * 1e3:.0f}" + floor)


def run(args: argparse.Namespace) -> int:
    from runtime.commands.run import run_crossing
    from runtime.assembly import library_file

    rows = _rows(args.runs)
    if args.trace_misses:
        from runtime.loop import ControlLoop
        ControlLoop.trace_misses = True
    if args.repeat < 1:
        raise config.ConfigError(f"--repeat: must be >= 1, got {args.repeat}")
    base = config.override(config.load(args.config), loop__clock="wall", sim__terrain="rocks",
                           sim__terrain_height_m=args.terrain_height_m,
                           sim__terrain_seed=args.terrain_seed, planner__goal_x_m=args.goal_x_m)
    library_file(base, progress=lambda m: print(m, flush=True))
    logging.getLogger().setLevel(logging.WARNING)
    us, ms = 1e6, 1e3
    results = []
    head = (f"{'perception':10} {'capt/nice':9} {'ok':>3} {'ticks':>6} {'missed':>6} "
            f"{'late p50/p99 µs':>16} {'compute p50/p99 µs':>19} {'cpu p99/max µs':>14} "
            f"{'tick cpu max µs':>15} {'over':>4} "
            f"{'hook p99/max µs':>16} {'result-tick hook p50/max µs':>28} {'cap→cost p50/p95 ms':>20} "
            f"{'camera p50 ms':>13} {'load':>5}")
    lines = []
    for rep in range(args.repeat):
        for mode, capture, nice in rows:
            load = os.getloadavg()[0]
            print(f"[{rep + 1}/{args.repeat}] {mode} ({capture}), load {load:.2f} ...", flush=True)
            over = {} if nice is None else {"perception__helper_nice": nice}
            cfg = config.override(base, perception__mode=mode, perception__capture=capture, **over)
            nice = cfg.perception.helper_nice
            s = run_crossing(cfg)
            lp, c = s["loop"], s["crossing"]
            p = s.get("perception")
            row = {"mode": mode, "capture": f"{capture}/{nice}" if p else "-", "load_1min": load,
                   "success": c["success"], "reason": c["reason"], "ticks": lp["ticks"],
                   "missed": lp["missed"], "lateness_p50_s": lp["lateness_p50_s"],
                   "lateness_p99_s": lp["lateness_p99_s"], "compute_p50_s": lp["compute_p50_s"],
                   "compute_p99_s": lp["compute_p99_s"], "cpu_p99_s": lp["controller_cpu_p99_s"],
                   "cpu_max_s": lp["controller_cpu_max_s"], "tick_cpu_p99_s": lp["tick_cpu_p99_s"],
                   "tick_cpu_max_s": lp["tick_cpu_max_s"], "ticks_over_period": lp["ticks_over_period"],
                   "over_period": lp["over_period"]}
            if p:
                h = p["hook"]
                row.update(hook_p99_s=h["all"]["p99_s"], hook_max_s=h["all"]["max_s"],
                           result_hook_p50_s=h["result"]["p50_s"], result_hook_max_s=h["result"]["max_s"],
                           latency_p50_s=p["latency_p50_s"], latency_p95_s=p["latency_p95_s"],
                           camera_p50_s=p["camera_p50_s"], camera_p95_s=p["camera_p95_s"],
                           render_p50_s=p["render_p50_s"], render_p95_s=p["render_p95_s"],
                           render_cpu_p50_s=p["render_cpu_p50_s"], render_cpu_p95_s=p["render_cpu_p95_s"],
                           frame_parts_s=p["frame_parts_s"], frame_cpu_s=p["frame_cpu_s"],
                           frames=p["frames"], capture_kind=p["capture"],
                           hook=h, stages=p.get("stages", {}))
            row["missed_by"] = lp.get("missed_by")
            results.append(row)
            f = lambda k, scale=us: (f"{row[k] * scale:.0f}" if k in row else "-")  # noqa: E731
            line = (f"{mode:10} {row['capture']:9} {'yes' if row['success'] else 'no':>3} "
                    f"{row['ticks']:>6} {row['missed']:>6} "
                    f"{f('lateness_p50_s') + '/' + f('lateness_p99_s'):>16} "
                    f"{f('compute_p50_s') + '/' + f('compute_p99_s'):>19} "
                    f"{f('cpu_p99_s') + '/' + f('cpu_max_s'):>14} {f('tick_cpu_max_s'):>15} "
                    f"{row['ticks_over_period']:>4} "
                    f"{f('hook_p99_s') + '/' + f('hook_max_s'):>16} "
                    f"{f('result_hook_p50_s') + '/' + f('result_hook_max_s'):>28} "
                    f"{f('latency_p50_s', ms) + '/' + f('latency_p95_s', ms):>20} "
                    f"{f('camera_p50_s', ms):>13} {load:>5.2f}")
            lines.append(line)
            print(head)
            print(line, flush=True)
            if row["over_period"]:
                from runtime.loop import CPU_PARTS
                worst = Counter(max(CPU_PARTS, key=lambda k: o[k]) for o in row["over_period"])
                print(f"    {row['ticks_over_period']} ticks over one period of own CPU, by their "
                      "largest part in wall time: " + "  ".join(f"{k} {n}" for k, n in worst.most_common())
                      + "; largest (CPU up to the command) " + ", ".join(
                          f"{o['cpu_s'] * us:.0f} ({o['cpu_to_command_s'] * us:.0f})"
                          for o in row["over_period"][:5]) + " µs", flush=True)
            mb = row["missed_by"]
            if mb and mb["ticks"]:
                print(f"    {mb['ticks']} overrunning ticks ({mb['missed']} missed) by their largest part, "
                      "ticks/missed (that part's median µs in them): " + "  ".join(
                          f"{k} {v['ticks']}/{v['missed']} ({mb['median_s'][k] * us:.0f})"
                          for k, v in mb["by_cause"].items() if v["ticks"]), flush=True)
                for o in mb.get("other_threads", []):
                    print(f"      {o['cause']:9} {o['ticks']:4} ticks: {o['thread']} in {o['where']}")
            if p:
                print("    perception hook per tick kind, n p50/p99/max µs: " + "  ".join(
                    f"{k} {v['n']} {v['p50_s'] * us:.0f}/{v['p99_s'] * us:.0f}/{v['max_s'] * us:.0f}"
                    for k, v in h.items() if v["n"]), flush=True)
                st = row["stages"]
                print(f"    {row['frames']} frames; stages p50/p95 ms: " + "  ".join(
                    f"{k[:-2]} {v['p50_s'] * ms:.1f}/{v['p95_s'] * ms:.1f}" for k, v in st.items()),
                    flush=True)
                print("    " + _parts_line(row), flush=True)
    print()
    print(head)
    for line in lines:
        print(line)
    ref = [r for r in results if r["mode"] == "oracle"]
    if ref:
        ref_p99 = sorted(r["compute_p99_s"] for r in ref)[len(ref) // 2]
        for r in results:
            if r["mode"] != "oracle":
                print(f"{r['mode']} ({r['capture']}): compute p99 / oracle = "
                      f"{r['compute_p99_s'] / ref_p99:.2f}, missed {r['missed']} vs "
                      f"{sorted(x['missed'] for x in ref)[len(ref) // 2]}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    return 0
