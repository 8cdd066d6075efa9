"""`rockstep replay LOG`: re-run onboard perception offline on a crossing's logged frames.

The same pipeline the worker ran, fed the same frames, pose guesses and priors in order, in this
process; it reports how far the replayed poses and map are from what was logged (zero for a
lockstep run: the pipeline is deterministic) and the stage timings of the replay.
"""
from __future__ import annotations

import argparse
import math
import time
from types import SimpleNamespace

import numpy as np

from runtime import config
from runtime.telemetry import read_log


def register(sub) -> None:
    p = sub.add_parser("replay", help="re-run perception offline on a telemetry log's frames")
    p.add_argument("log", help="telemetry log of a crossing (rockstep run --report DIR)")
    p.set_defaults(func=run)


def load_session(path) -> dict:
    log = read_log(path)
    by_kind: dict[str, list] = {}
    for r in log.records:
        by_kind.setdefault(r["kind"], []).append(r)
    if "config" not in by_kind:
        raise config.ConfigError(f"{path}: not a crossing log (no config record)")
    return {"truncated": log.truncated, **by_kind}


def replay(session: dict) -> dict:
    from perception.worker import OnboardPipeline, stage_durations
    from runtime.onboard import library_file, map_spec_for_course, pipeline_kwargs

    cfg = config.from_dict(session["config"][0]["config"])
    frames = sorted(session.get("frame", []), key=lambda r: r["seq"])
    if not frames:
        raise config.ConfigError("the log has no camera frames (a crossing with onboard perception?)")
    library = library_file(cfg) if cfg.perception.mode == "onboard" else None
    pipe = OnboardPipeline(map_spec_for_course(cfg), **pipeline_kwargs(cfg, library))
    logged = {r["seq"]: r for r in session.get("result", [])}
    dpos, dang, stages = [], [], {}
    t0 = time.perf_counter()
    for f in frames:
        job = SimpleNamespace(seq=f["seq"], t_capture_s=f["t_s"], pose_guess=f["pose_guess"],
                              K=f["K"], T_body_cam=f["T_body_cam"], baseline_m=f["baseline_m"],
                              has_depth=f["depth"] is not None, has_stereo=f["left"] is not None,
                              prior=f.get("prior"))
        out = pipe.process(job, depth=f["depth"], left=f["left"], right=f["right"])
        for k, v in stage_durations(out.stats).items():
            stages.setdefault(k, []).append(v)
        ref = logged.get(f["seq"])
        if ref is not None:
            D = np.linalg.inv(ref["pose"]) @ out.pose
            dpos.append(float(np.linalg.norm(D[:3, 3])))
            dang.append(math.degrees(math.acos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1))))
    wall = time.perf_counter() - t0
    res = {"frames": len(frames), "compared": len(dpos), "wall_s": wall,
           "pose_diff_max_m": max(dpos, default=float("nan")),
           "pose_diff_max_deg": max(dang, default=float("nan")),
           "stages": {k: {"p50_s": float(np.median(v)), "p95_s": float(np.percentile(v, 95))}
                      for k, v in stages.items()},
           "heights": pipe.heights}
    if "map" in session:
        m = session["map"][-1]["heights"]
        both = np.isfinite(m) & np.isfinite(pipe.heights)
        res["map_diff_max_m"] = float(np.abs(m[both] - pipe.heights[both]).max()) if both.any() else float("nan")
        res["map_cells_differ"] = int((np.isfinite(m) != np.isfinite(pipe.heights)).sum())
    return res


def run(args: argparse.Namespace) -> int:
    session = load_session(args.log)
    if session["truncated"]:
        print(f"{args.log}: the last record is torn (the run was killed); replaying what is complete")
    r = replay(session)
    print(f"replayed {r['frames']} frames in {r['wall_s']:.1f} s; compared {r['compared']} with the log")
    print(f"pose difference vs the logged run: max {r['pose_diff_max_m'] * 1000:.3f} mm, "
          f"{r['pose_diff_max_deg']:.4f} deg")
    if "map_diff_max_m" in r:
        print(f"final map difference: max {r['map_diff_max_m'] * 1000:.3f} mm on shared cells, "
              f"{r['map_cells_differ']} cells known in one map only")
    for k, v in r["stages"].items():
        print(f"  {k:16} p50 {v['p50_s'] * 1e3:7.1f} ms  p95 {v['p95_s'] * 1e3:7.1f} ms")
    return 0
