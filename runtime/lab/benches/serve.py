"""`rockstep bench serve`: the service end to end against the simulated robot, with and without
the real-time set-up, runs interleaved: time to READY=1, deadlines missed, watchdog pings, stop.

Each run is `rockstep serve` in a subprocess with a notify socket this bench owns (as systemd
would), stopped by SIGTERM after the hold. The rt variant asks for SCHED_FIFO, a pinned loop core,
mlockall and 1 ns timer slack; whatever is not permitted shows as skipped in the last column.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

VARIANTS = {
    "plain": "rt_priority = 0\nloop_cpu = -1\nworker_cpu = -1\nmlock = false\ntimer_slack_ns = 0\n",
    "rt": "",  # the [service] defaults
}


def register(sub) -> None:
    p = sub.add_parser("serve", help="rockstep serve end to end: READY latency, missed deadlines, "
                                     "watchdog, stop time, with and without real-time set-up")
    p.add_argument("--hold", type=float, default=4.0, metavar="S", help="seconds after READY=1")
    p.add_argument("--repeats", type=int, default=2, help="runs per variant (interleaved)")
    p.add_argument("--watchdog", type=float, default=1.0, metavar="S", help="WatchdogSec to emulate")
    p.set_defaults(func=run)


def one_run(variant: str, hold_s: float, watchdog_s: float, work: Path) -> dict:
    state = work / f"state-{variant}"
    cfg = work / f"{variant}.toml"
    cfg.write_text("[control]\nstand_s = 1.0\nsit_s = 1.0\n[service]\n" + VARIANTS[variant]
                   + f'telemetry_dir = "{state}"\nwatchdog_max_miss_ratio = 0.1\n')
    sock_path = work / f"notify-{variant}"
    sock_path.unlink(missing_ok=True)
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(sock_path))
    env = {**os.environ, "NOTIFY_SOCKET": str(sock_path), "WATCHDOG_USEC": str(int(watchdog_s * 1e6))}
    t0 = time.monotonic()
    p = subprocess.Popen([sys.executable, "-m", "runtime.cli", "--log-level", "WARNING", "serve",
                          "--config", str(cfg)], env=env, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    msgs: list[tuple[float, str]] = []

    def collect(until_s: float, stop_on: str | None = None) -> None:
        while (left := until_s - time.monotonic()) > 0:
            sock.settimeout(left)
            try:
                m = sock.recv(4096).decode()
            except socket.timeout:
                return
            msgs.append((time.monotonic(), m))
            if stop_on and stop_on in m.split("\n"):
                return

    try:
        collect(t0 + 120.0, stop_on="READY=1")
        t_ready = next((t for t, m in msgs if "READY=1" in m.split("\n")), None)
        if t_ready is None:
            raise RuntimeError(f"{variant}: no READY=1 (exit {p.poll()})")
        collect(t_ready + hold_s)
        p.send_signal(signal.SIGTERM)
        t_term = time.monotonic()
        rc = p.wait(timeout=30)
        t_exit = time.monotonic()
    finally:
        if p.poll() is None:
            p.kill()
        sock.close()
    pings = [t for t, m in msgs if m == "WATCHDOG=1"]
    gaps = [b - a for a, b in zip(pings, pings[1:])]
    last = json.loads((state / "last-run.json").read_text())
    return {"rc": rc, "ready_s": t_ready - t0, "stop_s": t_exit - t_term, "pings": len(pings),
            "gap_med_s": statistics.median(gaps) if gaps else float("nan"),
            "gap_max_s": max(gaps) if gaps else float("nan"), **last}


def run(args: argparse.Namespace) -> int:
    us = 1e6
    rows = []
    with tempfile.TemporaryDirectory(prefix="rockstep-bench-serve-") as tmp:
        for _ in range(args.repeats):
            for variant in VARIANTS:
                rows.append((variant, one_run(variant, args.hold, args.watchdog, Path(tmp))))
    print(f"WatchdogSec {args.watchdog:.1f} s emulated, hold {args.hold:.1f} s after READY=1, "
          f"{os.cpu_count()} cores")
    print(f"{'variant':8} {'exit':>4} {'READY s':>7} {'ticks':>6} {'missed':>7} "
          f"{'lateness p50/p99/max µs':>24} {'pings':>5} {'withheld':>8} {'gap med/max s':>13} "
          f"{'stop s':>6}  real-time")
    for variant, r in rows:
        lp = r["loop"]
        lat = f"{lp['lateness_p50_s'] * us:.0f}/{lp['lateness_p99_s'] * us:.0f}/{lp['lateness_max_s'] * us:.0f}"
        rtx = ", ".join(f"{k} {v}" for k, v in r["realtime"].items() if v != "off") or "all off"
        print(f"{variant:8} {r['rc']:>4} {r['ready_s']:>7.2f} {lp['ticks']:>6} {lp['missed']:>7} "
              f"{lat:>24} {r['pings']:>5} {r['watchdog']['withheld']:>8} "
              f"{r['gap_med_s']:>6.2f}/{r['gap_max_s']:<6.2f} {r['stop_s']:>6.2f}  {rtx}")
    for variant in VARIANTS:
        missed = [r["loop"]["missed"] for v, r in rows if v == variant]
        ticks = [r["loop"]["ticks"] for v, r in rows if v == variant]
        print(f"{variant:8} missed deadlines median {statistics.median(missed):.0f} of "
              f"{statistics.median(ticks):.0f} ticks")
    return 0 if all(r["rc"] == 0 for _, r in rows) else 1
