"""`rockstep replay LOG`: re-run onboard perception offline on a crossing's logged frames.

The same pipeline the worker ran, fed the same frames, pose guesses and priors in order, in this
process; it reports how far the replayed poses and map are from what was logged (zero for a
lockstep run: the pipeline is deterministic) and the stage timings of the replay. A log of the
service (`rockstep serve`, $STATE_DIRECTORY/telemetry.msgpack) has no frames to re-run: replay
then prints what the run did (modes, faults, joint tracking), from all parts of that run.
"""
from __future__ import annotations

import argparse
import math
import time
from types import SimpleNamespace

import numpy as np

from runtime import config
from runtime.telemetry import LogError, read_run


def register(sub) -> None:
    p = sub.add_parser("replay", help="re-run perception offline on a telemetry log's frames")
    p.add_argument("log", help="telemetry log of a crossing (rockstep run --report DIR) or of the "
                               "service (its state directory's telemetry.msgpack)")
    p.set_defaults(func=run)


# -- what each record kind must hold before replay or report reads it ------------------------
def _num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _array(*shape):
    def ok(v) -> bool:
        return (isinstance(v, np.ndarray) and v.dtype.kind in "fiub" and v.ndim == len(shape)
                and all(s is None or s == n for s, n in zip(shape, v.shape)))
    dims = "x".join("N" if s is None else str(s) for s in shape)
    ok.what = f"a {dims} numeric array"
    return ok


def _optional(check):
    def ok(v) -> bool:
        return v is None or check(v)
    ok.what = f"{getattr(check, 'what', 'a value')} or nil"
    return ok


def _is(kind, what):
    def ok(v) -> bool:
        return isinstance(v, kind) and not isinstance(v, bool)
    ok.what = what
    return ok


_num.what = "a number"
_INT = _is(int, "an integer")
_DICT = _is(dict, "a table")
_STR = _is(str, "a string")
_XY = _is(list, "a list of 2 numbers")
_IMAGE = _optional(lambda v: isinstance(v, np.ndarray) and v.ndim in (2, 3) and v.dtype.kind in "fiu")
_IMAGE.what = "an image array or nil"

CROSSING_SCHEMA = {
    "config": {"config": _DICT},
    "frame": {"seq": _INT, "t_s": _num, "pose_guess": _array(4, 4), "K": _array(3, 3),
              "T_body_cam": _array(4, 4), "baseline_m": _num, "depth": _IMAGE, "left": _IMAGE,
              "right": _IMAGE},
    "result": {"seq": _INT, "pose": _array(4, 4), "stats": _DICT},
    "cloud": {"seq": _INT, "points": _array(None, 3), "T_world_cam": _array(4, 4)},
    "map_update": {"seq": _INT, "ij": _XY, "shape": _XY, "cell_m": _num, "origin_xy": _XY,
                   "heights": _array(None, None), "cost": _array(None, None)},
    "tick": {"t_s": _num, "lateness_s": _num, "compute_s": _num, "est_pos": _optional(_array(3)),
             "true_pos": _optional(_array(3)), "feet": _optional(_array(4, 3)),
             "stance": _optional(_array(4))},
    "map": {"heights": _array(None, None), "cost": _array(None, None),
            "measured": _optional(_array(None, None)), "cell_m": _num, "origin_xy": _XY},
    "truth": {"heights": _array(None, None), "cell_m": _num, "origin_xy": _XY},
    "summary": {"summary": _DICT},
}
SERVICE_SCHEMA = {
    "tick": {"tick": _INT, "mode": _STR, "phase": _STR, "q_cmd": _array(12), "kp": _array(12),
             "tau_ff": _array(12)},
}
_SERVICE_OPTIONAL = {"t_s": _num, "q": _array(12), "qd": _array(12), "tau": _array(12),
                     "faults": _INT}


def _check_records(path, kind: str, recs: list, schema: dict, optional: dict = {}) -> None:
    for i, r in enumerate(recs):
        for key, ok in schema.items():
            if key not in r:
                raise LogError(f"{path}: {kind} record {i + 1} of {len(recs)} has no {key!r} "
                               f"(keys: {', '.join(map(str, r))})")
            if not ok(r[key]):
                raise LogError(f"{path}: {kind} record {i + 1} of {len(recs)}: {key!r} is not "
                               f"{ok.what}")
        for key, ok in optional.items():
            if key in r and not ok(r[key]):
                raise LogError(f"{path}: {kind} record {i + 1} of {len(recs)}: {key!r} is not "
                               f"{ok.what}")


def load_session(path) -> dict:
    """The records of a log by kind, checked against what replay and report read.

    session["source"] is "crossing" (rockstep run) or "serve"; LogError names what is wrong."""
    log = read_run(path)
    if log.header is None and not log.records:
        raise LogError(f"{path}: an empty telemetry log (its run wrote nothing)")
    by_kind: dict[str, list] = {}
    for i, r in enumerate(log.records):
        if not isinstance(r, dict) or not isinstance(r.get("kind"), str):
            keys = ", ".join(map(str, r)) if isinstance(r, dict) else type(r).__name__
            raise LogError(f"{path}: record {i + 1} has no 'kind' ({keys})")
        by_kind.setdefault(r["kind"], []).append(r)
    source = (log.header or {}).get("source")
    ticks = by_kind.get("tick", [])
    if log.header is None and ticks and all("q_cmd" in t and "mode" in t for t in ticks[:10]):
        source = "serve"               # its header was lost to damage: the records tell
    if source == "serve":
        _check_records(path, "tick", by_kind.get("tick", []), SERVICE_SCHEMA["tick"],
                       _SERVICE_OPTIONAL)
    elif "config" in by_kind:
        source = "crossing"
        for kind, schema in CROSSING_SCHEMA.items():
            _check_records(path, kind, by_kind.get(kind, []), schema)
        try:
            config.from_dict(by_kind["config"][0]["config"])
        except config.ConfigError as e:
            raise LogError(f"{path}: its config record is not a valid configuration: {e}") from None
    else:
        raise LogError(f"{path}: a telemetry log, but neither a crossing's (no config record) nor "
                       "the service's (no 'source' in its header)")
    return {"truncated": log.truncated, "damaged": log.damaged, "files": log.files,
            "header": log.header, "source": source, **by_kind}


def damage_lines(session: dict) -> list[str]:
    """One line per damaged stretch (a record that failed its CRC), and the torn tail."""
    lines = [f"{f.name}: {d.describe()}" for f, d in session.get("damaged", [])]
    if session.get("truncated"):
        lines.append("the last record is torn (the run was killed); what is complete is used")
    return lines


def service_summary(session: dict) -> dict:
    """What a service run did, from its tick records."""
    ticks = session.get("tick", [])
    modes: dict[str, int] = {}
    phases: dict[str, int] = {}
    faults = 0
    err = []
    for t in ticks:
        modes[t["mode"]] = modes.get(t["mode"], 0) + 1
        phases[t["phase"]] = phases.get(t["phase"], 0) + 1
        faults |= int(t.get("faults", 0))
        if t.get("q") is not None and t["mode"] == "run":
            err.append(float(np.nanmax(np.abs(t["q_cmd"] - t["q"]))))
    ts = [t["t_s"] for t in ticks if "t_s" in t and math.isfinite(t["t_s"])]
    return {"records": len(ticks), "first_tick": ticks[0]["tick"] if ticks else None,
            "last_tick": ticks[-1]["tick"] if ticks else None,
            "duration_s": (ts[-1] - ts[0]) if len(ts) > 1 else 0.0, "modes": modes,
            "phases": phases, "faults": faults,
            "tracking_err_p50_rad": float(np.median(err)) if err else float("nan"),
            "tracking_err_max_rad": max(err, default=float("nan")),
            "run": (session.get("header") or {}).get("run"), "files": len(session.get("files", []))}


def print_service(path, session: dict) -> None:
    from firmware_iface.messages import Fault
    s = service_summary(session)
    print(f"{path}: service telemetry of run {s['run']} ({s['files']} file(s)): {s['records']} "
          f"tick records, ticks {s['first_tick']}..{s['last_tick']}, {s['duration_s']:.1f} s")
    share = lambda d: ", ".join(f"{k} {v / max(s['records'], 1):.0%}" for k, v in d.items())  # noqa: E731
    print(f"  safety modes: {share(s['modes']) or '-'}")
    print(f"  phases: {share(s['phases']) or '-'}")
    names = [f.name for f in Fault if f.value and s["faults"] & f.value]
    print(f"  faults seen: {' '.join(names) if names else 'none'}")
    print(f"  joint tracking |q_cmd - q| in run: p50 {s['tracking_err_p50_rad']:.4f} rad, "
          f"max {s['tracking_err_max_rad']:.4f} rad")
    print("  no camera frames in a service log: nothing to re-run")


def replay(session: dict) -> dict:
    from perception.worker import OnboardPipeline, stage_durations
    from runtime.assembly import library_file, pipeline_kwargs
    from runtime.onboard import map_spec_for_course

    if session.get("source") != "crossing":
        raise LogError("not a crossing log: there are no camera frames to re-run")
    cfg = config.from_dict(session["config"][0]["config"])
    frames = sorted(session.get("frame", []), key=lambda r: r["seq"])
    if not frames:
        raise LogError("the log has no camera frames (was it a crossing with onboard perception?)")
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
    for line in damage_lines(session):
        print(f"damaged: {line}")
    if session["source"] == "serve":
        print_service(args.log, session)
        return 0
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
