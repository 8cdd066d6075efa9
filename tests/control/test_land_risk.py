"""The landing-risk term of the foothold cost: footholds near a rim a ball falls off cost more,
walls and a pocket's flanks cost nothing, and the incremental grid stays the full build's."""
import numpy as np
import pytest

from control.footholds import FootholdWeights, MapSnapshot, foothold_grid
from tests.control.test_footholds import assert_incremental_matches, growing_maps

CELL = 0.005
ON = FootholdWeights(land_risk=1.0)


def _risk(H, w=ON):
    snap = MapSnapshot(H, CELL, (0.0, 0.0))
    on, off = foothold_grid(snap, w).cost, foothold_grid(snap).cost
    # rejected cells are inf in both: their difference is NaN, as a risk that is not there
    return np.where(np.isfinite(off), on - np.where(np.isfinite(off), off, 0.0), np.nan)


def test_a_foothold_costs_more_the_nearer_it_stands_to_a_drop():
    # a 5 cm high block x < 40 cells (20 cm), the floor beyond: a 5 cm drop at x = 0.2 m
    H = np.zeros((80, 40))
    H[:40] = 0.05
    d = _risk(H)[:, 20]
    # on top, k cells back from the last one: the drop's rejected band (2 cm) is k < 4; the
    # term falls off over the next three cells (1.5 cm)
    top = {k: d[39 - k] for k in range(4, 10)}
    assert all(np.isfinite(v) for v in top.values())
    assert top[4] > top[5] > top[6] > 0.0
    assert top[4] > 0.2                             # a fifth of the square lets the ball fall
    assert top[7] == 0.0 and top[9] == 0.0          # 3.5 cm and more: as before
    # the floor at the foot of the block: the wall is rejected but sends the ball back, no risk
    floor = d[46:60]
    assert np.all(floor[np.isfinite(floor)] == 0.0)
    # far from any edge: unchanged
    assert d[10] == 0.0 and d[70] == 0.0


def test_a_pocket_between_rocks_costs_nothing_a_rock_top_does():
    X, Y = np.meshgrid(np.arange(60) - 30.0, np.arange(60) - 30.0, indexing="ij")
    r = np.hypot(X, Y) * CELL
    pocket = np.minimum(0.6 * np.maximum(r - 0.01, 0.0), 0.05)   # a 2 cm wide dip in steep walls
    knob = np.maximum(0.05 - 0.6 * np.maximum(r - 0.01, 0.0), 0.0)  # a 2 cm wide rock top
    dp, dk = _risk(pocket)[30, 30], _risk(knob)[30, 30]
    assert np.isfinite(dp) and dp == 0.0
    assert np.isfinite(dk) and dk > 0.3


def test_off_changes_nothing():
    rng = np.random.default_rng(3)
    H = rng.uniform(0.0, 0.06, (50, 40))
    snap = MapSnapshot(H, CELL, (0.0, 0.0))
    a, b = foothold_grid(snap), foothold_grid(snap, FootholdWeights(land_risk=0.0))
    np.testing.assert_array_equal(a.cost, b.cost)
    np.testing.assert_array_equal(a.cost_relaxed, b.cost_relaxed)


@pytest.mark.parametrize("ignore_missing", [False, True])
def test_incremental_grid_with_land_risk_is_the_full_build_bit_for_bit(ignore_missing):
    w = FootholdWeights(land_risk=0.7, ignore_missing=ignore_missing)
    grids = assert_incremental_matches(growing_maps(), w)
    off = foothold_grid(growing_maps()[-1], FootholdWeights(ignore_missing=ignore_missing))
    fin = np.isfinite(off.cost)
    added = grids[-1].cost[fin] - off.cost[fin]
    assert (added > 0).sum() > 100 and added.min() >= 0.0    # the term is there, never negative
    np.testing.assert_array_equal(np.isfinite(grids[-1].cost), fin)  # it rejects nothing
