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


def _terrain(n: int, cell: float, seed: int = 0) -> np.ndarray:
    """A smooth bumpy test surface H[ix, iy] (deterministic)."""
    x = np.arange(n) * cell
    X, Y = np.meshgrid(x, x, indexing="ij")
    rng = np.random.default_rng(seed)
    H = np.zeros((n, n))
    for _ in range(12):
        cx, cy, r, h = rng.uniform(0, n * cell), rng.uniform(0, n * cell), rng.uniform(0.03, 0.1), rng.uniform(0.01, 0.05)
        H = np.maximum(H, h * np.exp(-((X - cx) ** 2 + (Y - cy) ** 2) / r ** 2))
    return H


def _stereo():
    import cv2
    from perception.stereo import StereoMatcher
    rng = np.random.default_rng(0)
    left = cv2.GaussianBlur(rng.integers(0, 255, (240, 320)).astype(np.uint8), (3, 3), 0)
    right = np.roll(left, -24, axis=1)           # a fronto-parallel plane at 24 px disparity
    m = StereoMatcher()
    return lambda: m.disparity(left, right)


def _depth_image():
    d = np.full((240, 320), 0.5, np.float32)
    d += 0.05 * np.sin(np.arange(320) / 20.0)[None, :].astype(np.float32)
    return d


def _clouds():
    from firmware_iface.camera import CameraIntrinsics
    from perception.clouds import clouds_from_depth
    intr = CameraIntrinsics.from_fov(320, 240, np.radians(62))
    d = _depth_image()
    return lambda: clouds_from_depth(d, intr, 0.06, np.eye(4))


def _icp():
    from perception.icp import TargetCloud, icp_point_to_plane
    H = _terrain(200, 0.005)
    ix, iy = np.nonzero(np.ones_like(H, bool))
    tgt = np.column_stack([ix * 0.005, iy * 0.005, H[ix, iy]])[::2]          # 20k target points
    gx, gy = np.gradient(H, 0.005)
    n = np.column_stack([-gx[ix, iy], -gy[ix, iy], np.ones(ix.size)])[::2]
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    src = tgt[::7][:3000].copy()
    a = np.radians(2.0)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    T[:3, 3] = (0.01, -0.01, 0.005)
    src = src @ T[:3, :3].T + T[:3, 3]
    tc = TargetCloud(tgt, n)
    return lambda: icp_point_to_plane(src, tc)


def _fusion():
    from perception.heightmap import HeightMap
    H = _terrain(280, 0.005, seed=1)
    rng = np.random.default_rng(2)
    xy = rng.uniform(0, 1.39, (77_000, 2))
    pts = np.column_stack([xy, H[(xy[:, 0] / 0.005).astype(int), (xy[:, 1] / 0.005).astype(int)]])
    var = np.full(len(pts), 1e-6)

    def fuse():
        m = HeightMap((280, 280), (0.0, 0.0), 0.005)
        return m.fuse(pts, var)
    return fuse


def _fill():
    from perception.fill_terrain import fill_terrain, prepare_library
    lib = prepare_library([_terrain(200, 0.005, seed=s) for s in (3, 4)], 5)
    H = _terrain(100, 0.005, seed=5)
    H[np.random.default_rng(6).random(H.shape) < 0.3] = np.nan
    U = np.full(H.shape, np.inf)
    return lambda: fill_terrain(H, U, lib, window=5, samples=200)


def _crawl_kernel():
    from control.kinematics import HOME_Q, forward, geometry_array, leg_command_kernel
    g = geometry_array()
    feet = forward(HOME_Q)
    q, qd, tau = np.zeros(12), np.zeros(12), np.zeros(12)
    J, tmp, ok = np.zeros((4, 3, 3)), np.zeros((4, 3)), np.zeros(4, np.bool_)
    lim = np.full(12, 10.0)
    z = np.zeros((4, 3))
    return lambda: leg_command_kernel(feet, z, z, g, -lim, lim, lim, 0.7, q, qd, tau, J, tmp, ok)


CALIBRATION = Figure("calibration", _calibration, 200, "fixed numpy + interpreter workload")
FIGURES: list[Figure] = [
    Figure("control.ik", _ik, 500, "analytic IK of four legs"),
    Figure("control.standup_step", _standup_step, 500, "stand-up controller step"),
    Figure("control.supervised_tick", _supervised_tick, 500, "supervisor + stand-up controller, one tick"),
    Figure("control.crawl_leg_kernel", _crawl_kernel, 500, "the crawl's per-tick IK/Jacobian/torque kernel"),
    Figure("perception.stereo", _stereo, 20, "SGBM 320x240 disparity"),
    Figure("perception.clouds", _clouds, 30, "coarse + fine clouds of a 320x240 depth image"),
    Figure("perception.icp", _icp, 20, "point-to-plane ICP, 3k vs 20k points, 1.5 cm / 2 deg off"),
    Figure("perception.fusion", _fusion, 10, "fuse 77k points into a 280x280 map"),
    Figure("perception.fill", _fill, 3, "Fill-Terrain 100x100, 30 % missing, w 5, n 200"),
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
