"""`rockstep bench latency`: the latency regression suite (see runtime.lab.latency_suite)."""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

BASELINE = Path(__file__).resolve().parents[2] / "tests" / "benchmarks" / "latency_baseline.json"


def register(sub) -> None:
    p = sub.add_parser("latency", help="latency regression suite (control tick, perception stages)")
    p.add_argument("--rounds", type=int, default=5, help="interleaved rounds (default 5)")
    p.add_argument("--smoke", action="store_true", help="a few seconds, tiny repetitions")
    p.add_argument("--against", metavar="REV", help="also run git revision REV, interleaved, and compare")
    p.add_argument("--baseline", default=str(BASELINE), help="baseline JSON to compare against")
    p.add_argument("--write-baseline", action="store_true", help="store this run as the baseline")
    p.add_argument("--threshold", type=float, default=1.25, help="flag figures slower than this ratio")
    p.add_argument("--json", metavar="FILE", help="write the raw results (use - for stdout)")
    p.set_defaults(func=run)


def _suite(args, rounds: int, scale: float) -> dict:
    from runtime.lab.latency_suite import run_suite
    return run_suite(rounds=rounds, scale=scale,
                     progress=None if args.json == "-" else lambda m: print(f"  {m}", file=sys.stderr))


def _run_rev(worktree: Path, scale: float, label: str = "this tree") -> dict:
    env = dict(os.environ, PYTHONPATH=str(worktree))
    r = subprocess.run([sys.executable, "-m", "runtime.cli", "--log-level", "ERROR", "bench", "latency",
                        "--rounds", "1", "--json", "-", "--baseline", "", *(["--smoke"] if scale < 1 else [])],
                       cwd=worktree, env=env, capture_output=True, text=True, timeout=1800)
    if r.returncode != 0:
        if "invalid choice: 'latency'" in r.stderr:
            raise SystemExit(f"rockstep: {label} has no latency suite (it predates it)")
        raise SystemExit(f"rockstep: the suite failed at {worktree}:\n{r.stderr[-2000:]}")
    return json.loads(r.stdout)


def _merge(runs: list[dict]) -> dict:
    """Median of per-round medians (each round a separate process)."""
    out = {"figures": {}, "missing": runs[0].get("missing", {})}
    for name in runs[0]["figures"]:
        vals = [r["figures"][name] for r in runs if name in r["figures"]]
        out["figures"][name] = {k: float(np.median([v[k] for v in vals]))
                                for k in ("median_s", "p99_s", "normalised")}
    return out


def print_rows(rows, title_ref: str) -> None:
    us = 1e6
    print(f"{'figure':28} {'median µs':>10} {'p99 µs':>9} {title_ref + ' µs':>12} {'ratio':>7}")
    for r in rows:
        flag = "  SLOWER" if r["slower"] else ""
        print(f"{r['figure']:28} {r['median_s'] * us:>10.1f} {r['p99_s'] * us:>9.1f} "
              f"{r['ref_median_s'] * us:>12.1f} {r['ratio']:>7.2f}{flag}")


def run(args: argparse.Namespace) -> int:
    from runtime.lab.latency_suite import compare

    scale = 0.05 if args.smoke else 1.0
    rounds = 1 if args.smoke else args.rounds
    if args.against and args.write_baseline:
        from runtime.config import ConfigError
        raise ConfigError("--write-baseline stores a run of this tree alone; run it without --against")
    if args.against:
        root = Path(__file__).resolve().parents[2]
        with tempfile.TemporaryDirectory(prefix="rockstep-rev-") as tmp:
            wt = Path(tmp) / "rev"
            subprocess.run(["git", "-C", str(root), "worktree", "add", "--detach", str(wt), args.against],
                           check=True, capture_output=True)
            try:
                cur_runs, ref_runs = [], []
                for i in range(rounds):
                    print(f"  round {i + 1}/{rounds}: this tree, then {args.against}", file=sys.stderr)
                    cur_runs.append(_run_rev(root, scale))
                    ref_runs.append(_run_rev(wt, scale, args.against))
            finally:
                subprocess.run(["git", "-C", str(root), "worktree", "remove", "--force", str(wt)],
                               capture_output=True)
        cur, ref = _merge(cur_runs), _merge(ref_runs)
        rows = compare(cur, ref, args.threshold)
        print(f"against {args.against} (ratio of calibration-normalised medians, this / {args.against})")
        print_rows(rows, args.against)
        for name, why in ref.get("missing", {}).items():
            print(f"{name}: missing at {args.against} ({why})")
        return 0
    result = _suite(args, rounds, scale)
    if args.json:
        text = json.dumps(result, indent=2)
        if args.json == "-":
            print(text)
            return 0
        Path(args.json).write_text(text + "\n")
    if args.write_baseline:
        BASELINE.parent.mkdir(parents=True, exist_ok=True)
        BASELINE.write_text(json.dumps(result, indent=2) + "\n")
        print(f"baseline written: {BASELINE}")
    ref = {}
    if args.baseline and Path(args.baseline).is_file():
        ref = json.loads(Path(args.baseline).read_text())
    rows = compare(result, ref, args.threshold)
    print(f"calibration workload: {result['figures']['calibration']['median_s'] * 1e6:.1f} µs median")
    print_rows(rows, "baseline")
    for name, why in result["missing"].items():
        print(f"{name}: not available ({why})")
    slower = [r["figure"] for r in rows if r["slower"]]
    if slower and not args.smoke:
        print(f"slower than the baseline by more than {args.threshold:.2f}x: {', '.join(slower)}")
    return 0
