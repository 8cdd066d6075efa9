"""The latency regression suite: per-tick control compute and per-stage perception timings.

Absolute times differ between machines and runs, so figures are compared two ways: normalised by
a fixed calibration workload timed in the same run (against a baseline stored in the repo), and
side by side against another git revision run interleaved with this one. Each figure is a setup
function returning a zero-argument callable; a figure whose code does not exist in a revision is
reported as missing, not as an error.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np


@dataclass
class Figure:
    name: str
    setup: Callable[[], Callable[[], object]]
    reps: int          # timed calls per round
    doc: str


def _calibration():
    rng = np.random.default_rng(0)
    a = rng.standard_normal((96, 96))
    v = rng.standard_normal(2000)

    def work():
        b = a @ a
        s = 0.0
        for x in v[:500]:          # some interpreter work, as in a control tick
            s += x * 1.0001
        return b[0, 0] + s + np.sort(v)[0]
    return work


def _standup_step():
    from control.standup import StandUp
    from firmware_iface.messages import RobotState
    ctl = StandUp(0.14, 2.0, 2.0, 2.0, (7.5, 7.5, 6.7), (0.32, 0.32, 0.32), 2.75)
    state = RobotState()
    t = [0.0]

    def step():
        t[0] += 0.002
        return ctl.step(state, 0.3 + (t[0] % 2.0))
    return step


def _ik():
    from control.kinematics import HOME_Q, forward, inverse
    feet = forward(HOME_Q)
    return lambda: inverse(feet)


def _supervised_tick():
    from firmware_iface.messages import JointLimits, RobotState
    from runtime.safety import Supervisor
    from control.standup import StandUp
    sup = Supervisor(JointLimits.littledog(), max_tilt_rad=0.6)
    ctl = StandUp(0.14, 2.0, 2.0, 2.0, (7.5, 7.5, 6.7), (0.32, 0.32, 0.32), 2.75)
    state = RobotState()
    state.t_s = 1.0

    def tick():
        if sup.reading_ok(state):
            return sup.accept(ctl.step(state, state.t_s))
        return sup.fallback()
    return tick


CALIBRATION = Figure("calibration", _calibration, 200, "fixed numpy + interpreter workload")
FIGURES: list[Figure] = [
    Figure("control.ik", _ik, 500, "analytic IK of four legs"),
    Figure("control.standup_step", _standup_step, 500, "stand-up controller step"),
    Figure("control.supervised_tick", _supervised_tick, 500, "supervisor + controller, one tick"),
]


def register(fig: Figure) -> None:
    """Rooms add their stage figures here (perception stages, the crawl tick)."""
    if all(f.name != fig.name for f in FIGURES):
        FIGURES.append(fig)


def _time(fn: Callable[[], object], reps: int) -> np.ndarray:
    fn()                               # warm caches (and any JIT) outside the timing
    out = np.empty(reps)
    for i in range(reps):
        t0 = time.perf_counter()
        fn()
        out[i] = time.perf_counter() - t0
    return out


def run_suite(rounds: int = 5, scale: float = 1.0, only: list[str] | None = None,
              progress: Callable[[str], None] | None = None) -> dict:
    """Median and p99 of every figure, and the same normalised by the calibration workload.

    Rounds interleave the figures with the calibration so that load changes hit both alike.
    """
    figs = [f for f in FIGURES if only is None or f.name in only]
    fns, missing = {}, {}
    for f in [CALIBRATION, *figs]:
        try:
            fns[f.name] = (f, f.setup())
        except (ImportError, AttributeError) as e:
            missing[f.name] = f"{type(e).__name__}: {e}"
    samples: dict[str, list] = {name: [] for name in fns}
    for r in range(rounds):
        for name, (f, fn) in fns.items():
            samples[name].append(_time(fn, max(3, int(f.reps * scale))))
        if progress:
            progress(f"round {r + 1}/{rounds}")
    out = {"figures": {}, "missing": missing}
    calib = float(np.median(np.concatenate(samples["calibration"])))
    for name, s in samples.items():
        a = np.concatenate(s)
        med = float(np.median(a))
        out["figures"][name] = {"median_s": med, "p99_s": float(np.percentile(a, 99)),
                                "normalised": med / calib, "n": int(a.size)}
    return out


def compare(current: dict, reference: dict, threshold: float) -> list[dict]:
    """Per-figure ratio current / reference of the normalised medians; flags slow-downs."""
    rows = []
    for name, cur in current["figures"].items():
        if name == "calibration":
            continue
        ref = reference.get("figures", {}).get(name)
        ratio = cur["normalised"] / ref["normalised"] if ref else float("nan")
        rows.append({"figure": name, "median_s": cur["median_s"], "p99_s": cur["p99_s"],
                     "ref_median_s": ref["median_s"] if ref else float("nan"),
                     "ratio": ratio, "slower": bool(ref) and ratio > threshold})
    return rows
