"""`rockstep bench loop`: the stand-up under the wall clock and in lockstep, side by side."""
from __future__ import annotations

import argparse

from runtime import config


def register(sub) -> None:
    p = sub.add_parser("loop", help="control-loop lateness and compute, wall clock vs lockstep")
    p.add_argument("--config", help="TOML configuration file")
    p.add_argument("--hold", type=float, default=5.0, metavar="S", help="seconds held standing")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from runtime.commands.run import run_standup

    base = config.override(config.load(args.config), control__hold_s=args.hold)
    us = 1e6
    print(f"{'clock':6} {'lateness p50/p99/max µs':>26} {'compute p50/p99 µs':>20} "
          f"{'driver p50/p99 µs':>18} {'missed':>7} {'RTF':>6}")
    for clock in ("wall", "sim"):
        s = run_standup(config.override(base, loop__clock=clock))
        lp = s["loop"]
        lat = f"{lp['lateness_p50_s'] * us:.0f}/{lp['lateness_p99_s'] * us:.0f}/{lp['lateness_max_s'] * us:.0f}"
        comp = f"{lp['compute_p50_s'] * us:.0f}/{lp['compute_p99_s'] * us:.0f}"
        io = f"{lp['io_p50_s'] * us:.0f}/{lp['io_p99_s'] * us:.0f}"
        print(f"{clock:6} {lat:>26} {comp:>20} {io:>18} {lp['missed']:>7} "
              f"{s['sim']['realtime_factor']:>6.1f}")
    return 0
