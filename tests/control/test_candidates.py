"""The planner's numba candidate kernels against the plain-numpy reference, bit for bit."""
import numpy as np
import pytest

from control import candidates
from control.body import _BELLY_XY, belly_min_z, body_pose_from_feet_many
from control.footholds import MapSnapshot, foothold_grid
from control.planner import FootstepPlanner, PlannerParams
from control.planner import warmup as planner_warmup

ORDER = (3, 1, 2, 0)      # HR FR HL FL
STAND = np.array([[0.1, 0.075, 0.0], [0.1, -0.075, 0.0], [-0.1, 0.075, 0.0], [-0.1, -0.075, 0.0]])


def _rocks(seed, n_rocks=70, h_max=0.11, unknown=0.0):
    """Blobs up to h_max on flat ground (cells 5 mm), tall enough that bodies pitch and roll; a
    share `unknown` of the cells left unknown."""
    rng = np.random.default_rng(seed)
    nx, ny, cell = 160, 100, 0.005
    X, Y = np.meshgrid(np.arange(nx) * cell - 0.3, np.arange(ny) * cell - 0.25, indexing="ij")
    H = np.zeros((nx, ny))
    for _ in range(n_rocks):
        cx, cy = rng.uniform(-0.3, 0.5), rng.uniform(-0.25, 0.25)
        r, h = rng.uniform(0.02, 0.06), rng.uniform(0.02, h_max)
        H = np.maximum(H, h * np.clip(1 - ((X - cx) ** 2 + (Y - cy) ** 2) / r ** 2, 0, None))
    if unknown:
        H[rng.random(H.shape) < unknown] = np.nan
    return foothold_grid(MapSnapshot(H, cell, (-0.3, -0.25), version=seed))


def _stances(grid, rng, B, x0=0.0):
    """B stances near the standing pose, feet resting on the grid (some on rocks)."""
    feet = np.repeat(STAND[None], B, axis=0)
    feet[:, :, 0] += x0 + rng.uniform(-0.02, 0.03, (B, 4))
    feet[:, :, 1] += rng.uniform(-0.015, 0.015, (B, 4))
    feet[:, :, 2] = grid.foot_height_at(feet[:, :, 0].ravel(), feet[:, :, 1].ravel()).reshape(B, 4) + 0.01
    return feet


@pytest.fixture(scope="module")
def grids():
    return [_rocks(seed) for seed in (1, 2, 3)]


def _same(a, b):
    (out_a, nom_a), counts_a = a
    (out_b, nom_b), counts_b = b
    assert counts_a == counts_b
    assert np.array_equal(nom_a, nom_b) and len(out_a) == len(out_b)
    for (pa, ca), (pb, cb) in zip(out_a, out_b):
        assert np.array_equal(pa, pb) and np.array_equal(ca, cb)


@pytest.mark.parametrize("max_roll", [np.radians(14.0), 0.0])
def test_kernels_score_the_candidates_of_random_stances_exactly_as_numpy(grids, max_roll):
    planner = FootstepPlanner(PlannerParams(max_roll_rad=max_roll), ORDER)
    rng = np.random.default_rng(7)
    rows = feasible = 0
    for grid in grids:
        for tier in FootstepPlanner.TIERS:
            for _ in range(3):
                B = int(rng.integers(1, 7))
                leg = int(rng.integers(4))
                next_leg = leg if rng.random() < 0.15 else int(rng.integers(4))
                stride = float(rng.choice([0.04, 0.08, 0.12]))
                feet = _stances(grid, rng, B, x0=rng.uniform(-0.05, 0.25))
                body_td = feet[0, :, :2].mean(axis=0) + np.array([stride / 4, rng.uniform(-0.03, 0.03)])
                res = []
                for f in (planner._candidates_numpy, planner._candidates_kernels):
                    out = f(grid, feet, leg, body_td, next_leg, tier, stride)
                    res.append((out, planner.last_counts))
                _same(*res)
                rows += res[0][1][0]
                feasible += sum(len(p) for p, _ in res[0][0][0])
    assert rows > 20000 and feasible > 1000     # both outcomes well represented


def test_the_body_pose_kernels_follow_body_pose_from_feet_many(grids):
    """Feet spanning up to 12 cm: pitch, roll (every fraction) and height as numpy gives them."""
    p = PlannerParams()
    rng = np.random.default_rng(3)
    feet_b = np.repeat(STAND[None], 1, axis=0)
    xy1 = np.column_stack([rng.uniform(0.0, 0.2, 4000), rng.uniform(0.02, 0.12, 4000)])
    z1 = rng.uniform(-0.02, 0.12, 4000)
    feet_b[0, :, 2] = rng.uniform(0.0, 0.08, 4)
    feet4, yx = np.empty((4000, 4, 3)), np.empty((2, 8000))
    candidates.pose_args_kernel(feet_b, 0, xy1, z1, p.foot_radius_m, feet4, yx)
    from control.body import (HIP_ABOVE_HIGHEST_MIN_M, HIP_ABOVE_LOWEST_MAX_M, HIP_X_M,
                              ROLL_FRACTIONS, ROLL_SPAN_M)
    atan = np.arctan2(yx[0], yx[1])
    pitch, full, level = np.empty(4000), np.empty(4000), np.empty((4000, 4))
    need = candidates.level_kernel(feet4, atan, p.foot_radius_m, p.max_pitch_rad, p.max_roll_rad,
                                   HIP_X_M, ROLL_SPAN_M, pitch, full, level)
    tan_f = np.tan(ROLL_FRACTIONS[1:, None] * full[need][None, :])
    roll, gmin, z = np.empty(4000), np.empty(4000), np.empty(4000)
    candidates.pose_kernel(feet4, level, pitch, full, need, tan_f, ROLL_FRACTIONS, p.foot_radius_m,
                           p.body_height_m, HIP_X_M, ROLL_SPAN_M, HIP_ABOVE_LOWEST_MAX_M,
                           HIP_ABOVE_HIGHEST_MIN_M, roll, gmin, z)
    z_ref, pitch_ref, roll_ref = body_pose_from_feet_many(feet4, p.body_height_m, p.foot_radius_m,
                                                          p.max_pitch_rad, p.max_roll_rad)
    assert np.array_equal(pitch, pitch_ref) and np.array_equal(roll, roll_ref)
    assert np.array_equal(z, z_ref)
    fractions = np.abs(roll[need] / full[need])
    assert len(np.unique(np.round(fractions, 6))) >= 5      # many roll fractions exercised
    belly = np.empty(4000)
    grid = grids[0]
    candidates.belly_kernel(np.ascontiguousarray(grid.heights_dilated), *grid.origin_xy, grid.cell_m,
                            0.1, 0.02, 1.0, 0.0, _BELLY_XY,
                            pitch, roll, 0.025, 0.02, belly)
    assert np.array_equal(belly, belly_min_z(grid, np.array([0.1, 0.02]), 0.0, pitch, 0.02, roll))


def test_plans_with_kernels_and_memo_are_the_numpy_plans(grids, monkeypatch):
    planner = FootstepPlanner(PlannerParams(), ORDER)
    wide_beams = []
    plan_tier = planner._plan_tier
    monkeypatch.setattr(planner, "_plan_tier", lambda *a: wide_beams.append(len(a) > 6) or plan_tier(*a))
    rng = np.random.default_rng(11)
    steps = deep = 0
    for grid in grids:
        for index in range(4):
            feet = _stances(grid, rng, 1, x0=rng.uniform(0.0, 0.2))[0]
            stride, path_y = float(rng.choice([0.06, 0.08])), float(rng.uniform(-0.03, 0.03))
            plans = []
            for kernels in (False, True):
                planner.kernels = planner.memo = kernels
                plan = planner.plan(grid, feet, index, stride, path_y)
                plans.append((plan.ok, plan.tier, plan.reason,
                              [(s.leg, s.target.tolist(), s.cost, s.nominal.tolist()) for s in plan.steps]))
            assert plans[0] == plans[1]
            steps += len(plans[0][3])
            deep += plans[0][1] > 0 or len(plans[0][3]) < 2
    assert steps >= 20 and deep >= 1      # whole horizons, and some searches that went deeper
    assert sum(wide_beams) >= 2           # the 4× beam (its stances partly memoised) included


def test_a_replan_compiles_nothing_after_the_warm_up(grids):
    planner_warmup()
    kernels = [getattr(candidates, n) for n in dir(candidates) if n.endswith("_kernel")]
    before = {k: len(k.signatures) for k in kernels}
    planner = FootstepPlanner(PlannerParams(), ORDER)
    planner.plan(grids[1], _stances(grids[1], np.random.default_rng(0), 1)[0], 0)
    assert all(before[k] == len(k.signatures) == 1 for k in kernels), before
