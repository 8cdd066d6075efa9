"""`rockstep bench records`: what the worker's `cloud` and `map_update` records cost the robot's
process, measured on the records of a crossing log: the result message's unpickling in the
loop's tick (with the records and without), the two queue puts, the writer thread's encoding
(msgpack, framing, CRC), and the worker's own copies; bytes per frame against the frame record."""
from __future__ import annotations

import argparse
import pickle
import queue
import time

import numpy as np


def register(sub) -> None:
    p = sub.add_parser("records", help="per-frame cost of the worker's cloud and map_update records")
    p.add_argument("--log", required=True, help="a crossing's telemetry log (run --sim --perception "
                                                "onboard --log FILE)")
    p.add_argument("--rounds", type=int, default=200, help="timed repetitions per frame (200)")
    p.set_defaults(func=run)


def _median_us(fn, rounds: int) -> float:
    t = np.empty(rounds)
    for i in range(rounds):
        t0 = time.perf_counter()
        fn()
        t[i] = time.perf_counter() - t0
    return float(np.median(t)) * 1e6


def run(args: argparse.Namespace) -> int:
    from runtime.commands import UsageError
    from runtime.telemetry import frame_record, pack, read_run

    recs = read_run(args.log).records
    by_seq: dict = {}
    for r in recs:
        if r.get("kind") in ("cloud", "map_update", "result", "frame"):
            by_seq.setdefault(r.get("seq"), {})[r["kind"]] = r
    frames = [v for v in by_seq.values() if "result" in v and "cloud" in v]
    if not frames:
        raise UsageError(f"{args.log}: no result with a cloud record (a crossing log of this "
                         "version, run with --perception onboard)")
    rows = {k: [] for k in ("load_without", "load_with", "put", "encode", "worker", "bytes",
                            "frame_bytes", "cloud_bytes", "update_bytes")}
    q: queue.Queue = queue.Queue()
    for v in frames:
        res = v["result"]
        extra = [(k, {f: x for f, x in v[k].items() if f not in ("kind", "t_s", "seq", "t_capture_s")})
                 for k in ("cloud", "map_update") if k in v]
        base = (res["seq"], res["t_capture_s"], res["pose"], res["accepted"], 0, res["stats"], 0.0)
        without, with_ = pickle.dumps(base), pickle.dumps(base + (extra,))
        rows["load_without"].append(_median_us(lambda: pickle.loads(without), args.rounds))
        rows["load_with"].append(_median_us(lambda: pickle.loads(with_), args.rounds))

        def put():
            for kind, fields in extra:
                q.put_nowait((kind, 0.0, fields))
            while not q.empty():
                q.get_nowait()
        rows["put"].append(_median_us(put, args.rounds))
        logged = [v[k] for k in ("cloud", "map_update") if k in v]
        rows["encode"].append(_median_us(lambda: [frame_record(0, pack(r)) for r in logged], args.rounds))
        # the worker's share: float32 copies of the coarse cloud and of the changed window
        pts = v["cloud"]["points"].astype(np.float64)
        win = [v["map_update"][n].astype(np.float64) for n in ("heights", "cost")] \
            if "map_update" in v else []
        rows["worker"].append(_median_us(lambda: [pts.astype(np.float32)] +
                                         [w.astype(np.float32) for w in win], args.rounds))
        rows["cloud_bytes"].append(len(frame_record(0, pack(v["cloud"]))))
        rows["update_bytes"].append(len(frame_record(0, pack(v["map_update"]))) if "map_update" in v else 0)
        rows["bytes"].append(rows["cloud_bytes"][-1] + rows["update_bytes"][-1])
        rows["frame_bytes"].append(len(frame_record(0, pack(v["frame"]))) if "frame" in v else 0)
    med = {k: float(np.median(x)) for k, x in rows.items()}
    mx = {k: float(np.max(x)) for k, x in rows.items()}
    n_pts = [len(v["cloud"]["points"]) for v in frames]
    cells = [v["map_update"]["heights"].size for v in frames if "map_update" in v]
    print(f"{len(frames)} frames of {args.log}: cloud {int(np.median(n_pts))} points (median), "
          f"map window {int(np.median(cells)) if cells else 0} cells (median), "
          f"median of {args.rounds} runs per frame, then the median (max) over frames")
    added = np.array(rows["load_with"]) - np.array(rows["load_without"]) + np.array(rows["put"])
    print(f"loop, result tick: unpickle {med['load_without']:.1f} µs without the records, "
          f"{med['load_with']:.1f} µs with; the puts {med['put']:.1f} µs; added "
          f"{np.median(added):.1f} µs per frame (max {added.max():.1f})")
    print(f"writer thread: encode {med['encode']:.1f} µs (max {mx['encode']:.1f}) per frame")
    print(f"worker: float32 copies {med['worker']:.1f} µs per frame")
    print(f"log: +{med['bytes'] / 1e3:.1f} kB per frame (cloud {med['cloud_bytes'] / 1e3:.1f}, "
          f"map_update {med['update_bytes'] / 1e3:.1f}; max {mx['bytes'] / 1e3:.1f}); the frame "
          f"record itself {med['frame_bytes'] / 1e3:.1f} kB")
    return 0
