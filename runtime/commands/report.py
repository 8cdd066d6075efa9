"""`rockstep report LOG --out DIR`: pictures and a short Markdown summary of a crossing log, or a
Markdown summary of a service log (modes, faults, joint tracking, damaged records)."""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from runtime.commands import UsageError
from runtime.commands.replay import damage_lines, load_session, service_summary


def register(sub) -> None:
    p = sub.add_parser("report", help="PNGs and a Markdown summary from a telemetry log")
    p.add_argument("log", help="telemetry log of a crossing or of the service")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.set_defaults(func=run)


def write_report(session: dict, out: Path) -> list[Path]:
    from perception.worker import stage_durations
    from runtime.lab import figures
    from sim_backend.terrain import Terrain

    out.mkdir(parents=True, exist_ok=True)
    ticks = session.get("tick", [])
    files = []
    lat = np.array([t["lateness_s"] for t in ticks]) if ticks else np.zeros(0)
    comp = np.array([t["compute_s"] for t in ticks]) if ticks else np.zeros(0)
    files.append(figures.histogram(out / "loop_lateness.png", lat, "loop lateness"))
    files.append(figures.histogram(out / "loop_compute.png", comp, "controller compute per tick"))
    results = session.get("result", [])
    stages = {}
    for r in results:
        for k, v in stage_durations(r["stats"]).items():
            stages.setdefault(k, []).append(v)
    if stages:
        files.append(figures.stage_bars(out / "perception_stages.png",
                                        {k: {"p50_s": float(np.median(v)), "p95_s": float(np.percentile(v, 95))}
                                         for k, v in stages.items()},
                                        "perception stages, p50 / p95 (ms)"))
    truth = session.get("truth", [None])[-1]
    mp = session.get("map", [None])[-1]
    terrain = None
    if truth is not None:
        terrain = Terrain(truth["heights"], truth["cell_m"], tuple(truth["origin_xy"]))
    if mp is not None and terrain is not None and mp.get("measured") is not None:
        files.append(figures.map_vs_truth(out / "map_vs_truth.png", mp["heights"], mp["measured"],
                                          terrain, mp["cell_m"], tuple(mp["origin_xy"])))
    est = np.array([t["est_pos"] for t in ticks if t.get("est_pos") is not None])
    tru = np.array([t["true_pos"] for t in ticks if t.get("est_pos") is not None])
    if terrain is not None and mp is not None and len(est):
        files.append(figures.path_figure(out / "path.png", terrain, est[:, :2], tru[:, :2],
                                         mp["cell_m"], tuple(mp["origin_xy"]), mp["heights"].shape))
    if mp is not None and ticks:
        feet = [t["feet"][t["stance"]][:, :2] for t in ticks if t.get("feet") is not None]
        if feet:
            pts = np.unique(np.round(np.concatenate(feet), 3), axis=0)
            files.append(figures.footholds_on_cost(out / "footholds.png", mp["cost"], pts,
                                                   mp["cell_m"], tuple(mp["origin_xy"])))
    files.append(_markdown(session, out / "summary.md", files, lat, comp, stages, est, tru))
    return files


def _markdown(session, path: Path, files, lat, comp, stages, est, tru) -> Path:
    s = session.get("summary", [{}])[-1].get("summary", {})
    c, p = s.get("crossing", {}), s.get("perception", {})
    lines = ["# Crossing report", ""]
    if c:
        lines += [f"- result: **{'success' if c.get('success') else 'failure'}** ({c.get('reason')})",
                  f"- distance {c.get('distance_m', 0):.2f} m in {c.get('time_s', 0):.1f} s "
                  f"({c.get('speed_m_s', 0) * 100:.1f} cm/s), {c.get('steps')} steps",
                  f"- final position error {c.get('final_position_error_m', float('nan')) * 1000:.1f} mm"]
    if p:
        lines += [f"- perception: {p.get('frames')} frames, {p.get('rejected')} rejected, "
                  f"capture → cost map p50 {p.get('latency_p50_s', 0) * 1e3:.0f} ms, "
                  f"p95 {p.get('latency_p95_s', 0) * 1e3:.0f} ms",
                  f"- map RMSE on measured cells {p.get('map_rmse_measured_m', 0) * 1000:.2f} mm, "
                  f"on all known cells {p.get('map_rmse_known_m', 0) * 1000:.2f} mm"]
    if lat.size:
        lines += [f"- loop lateness p50/p99 {np.percentile(lat, 50) * 1e6:.0f}/{np.percentile(lat, 99) * 1e6:.0f} µs,"
                  f" controller compute p50/p99 {np.percentile(comp, 50) * 1e6:.0f}/"
                  f"{np.percentile(comp, 99) * 1e6:.0f} µs (sampled every 10th tick)"]
    if len(est):
        err = np.linalg.norm(est[:, :2] - tru[:, :2], axis=1)
        lines += [f"- estimated vs true path: median {np.median(err) * 1000:.1f} mm, max {err.max() * 1000:.1f} mm"]
    lines += [f"- log: {line}" for line in damage_lines(session)]
    lines += ["", "## Pictures", ""] + [f"![{f.stem}]({f.name})" for f in files]
    path.write_text("\n".join(lines) + "\n")
    return path


def write_service_report(session: dict, out: Path) -> list[Path]:
    from firmware_iface.messages import Fault
    out.mkdir(parents=True, exist_ok=True)
    s = service_summary(session)
    n = max(s["records"], 1)
    lines = ["# Service run report", "",
             f"- run {s['run']}, {s['files']} telemetry file(s), {s['records']} tick records "
             f"(ticks {s['first_tick']}..{s['last_tick']}, {s['duration_s']:.1f} s)",
             f"- joint tracking |q_cmd - q| while running: p50 {s['tracking_err_p50_rad']:.4f} rad, "
             f"max {s['tracking_err_max_rad']:.4f} rad",
             "- faults seen: " + (" ".join(f.name for f in Fault if f.value and s["faults"] & f.value)
                                  or "none")]
    lines += [f"- log: {line}" for line in damage_lines(session)]
    lines += ["", "| safety mode | share of records |", "|---|---|"]
    lines += [f"| {k} | {v / n:.1%} |" for k, v in s["modes"].items()]
    lines += ["", "| phase | share of records |", "|---|---|"]
    lines += [f"| {k} | {v / n:.1%} |" for k, v in s["phases"].items()]
    path = out / "summary.md"
    path.write_text("\n".join(lines) + "\n")
    return [path]


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a directory")
    from runtime.progress import Progress
    with Progress(f"reading {args.log}"):
        session = load_session(args.log)
    try:
        with Progress(f"writing the report into {out}"):
            if session["source"] == "serve":
                files = write_service_report(session, out)
            else:
                files = write_report(session, out)
    except OSError as e:
        raise UsageError(f"--out {out}: cannot write the report: {e.strerror or e}") from None
    for f in files:
        print(f"{f}  ({f.stat().st_size / 1024:.0f} KiB)")
    return 0
