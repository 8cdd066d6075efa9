"""`rockstep bench telemetry`: what the per-record check costs. A log of service-shaped tick
records in format 1 (msgpack back to back) and format 2 (framed, CRC-32 per record), read
alternately in one process: bytes per record, read time per record, and their ratio."""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def register(sub) -> None:
    p = sub.add_parser("telemetry", help="telemetry log read cost: format 1 against format 2 (CRC)")
    p.add_argument("--records", type=int, default=20_000, help="tick records in the log (20000)")
    p.add_argument("--rounds", type=int, default=7, help="alternating reads of each (7)")
    p.set_defaults(func=run)


def service_ticks(n: int) -> list[dict]:
    """Records shaped as `rockstep serve` logs them."""
    rng = np.random.default_rng(0)
    return [{"kind": "tick", "t_s": 0.02 * i, "tick": 10 * i, "mode": "run", "phase": "hold",
             "q_cmd": rng.normal(size=12), "kp": np.full(12, 7.5), "tau_ff": np.zeros(12),
             "q": rng.normal(size=12), "qd": np.zeros(12), "tau": np.zeros(12), "faults": 0}
            for i in range(n)]


def run(args: argparse.Namespace) -> int:
    from runtime.telemetry import frame_record, pack, read_log

    recs = service_ticks(args.records)
    with tempfile.TemporaryDirectory() as tmp:
        files = {1: Path(tmp) / "v1.msgpack", 2: Path(tmp) / "v2.msgpack"}
        files[1].write_bytes(pack({"kind": "header", "t_s": 0.0, "rockstep_log": 1}) +
                             b"".join(map(pack, recs)))
        files[2].write_bytes(frame_record(0, pack({"kind": "header", "t_s": 0.0, "rockstep_log": 2}))
                             + b"".join(frame_record(i + 1, pack(r)) for i, r in enumerate(recs)))
        times: dict[int, list[float]] = {1: [], 2: []}
        for _ in range(args.rounds):
            for v, f in files.items():
                t0 = time.perf_counter()
                n = len(read_log(f).records)
                times[v].append(time.perf_counter() - t0)
                assert n == len(recs)
        size = {v: f.stat().st_size / len(recs) for v, f in files.items()}
    med = {v: float(np.median(t)) for v, t in times.items()}
    for v in files:
        print(f"format {v}: {size[v]:6.1f} B/record, read {len(recs)} records in {med[v] * 1e3:6.0f} ms "
              f"(median of {args.rounds}; {med[v] / len(recs) * 1e6:.1f} µs/record)")
    print(f"format 2 / format 1: read time {med[2] / med[1]:.2f}x, size {size[2] / size[1]:.3f}x")
    return 0
