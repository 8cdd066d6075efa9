"""Incremental foothold grids: a grid updated from the previous version is the full build's."""
import numpy as np
import pytest

import math

from control.footholds import (FootholdWeights, MapSnapshot, _box_mean, ball_surface, foothold_grid,
                               slide_slope)

CELL, ORIGIN = 0.005, (-0.2, -0.3)


def same_grid(a, b) -> None:
    pairs = [("cost", a.cost, b.cost), ("cost_relaxed", a.cost_relaxed, b.cost_relaxed),
             ("heights", a.heights, b.heights), ("heights_dilated", a.heights_dilated, b.heights_dilated),
             ("foot_heights", a.foot_heights, b.foot_heights)]
    pairs += [(k, a.terms[k], b.terms[k]) for k in a.terms]
    for name, x, y in pairs:
        np.testing.assert_array_equal(x, y, err_msg=name)      # bit for bit, NaN where NaN


def assert_incremental_matches(snaps, w) -> list:
    """Chain incremental updates over snaps, each checked against a full build; returns the grids."""
    grids = [foothold_grid(snaps[0], w)]
    for s in snaps[1:]:
        inc = foothold_grid(s, w, previous=grids[-1])
        same_grid(inc, foothold_grid(s, w))
        assert inc.version == s.version
        grids.append(inc)
    return grids


def growing_maps(n=8, shape=(180, 120), seed=0):
    """A map filling in frame by frame: rocks seen in windows ahead, line-of-sight bounds in
    front of them, refilled cells changing in each window, the highest and lowest known heights
    moving, and a frame that changes nothing."""
    rng = np.random.default_rng(seed)
    truth = np.zeros(shape)
    for _ in range(25):
        cx, cy, r, h = rng.uniform(0, shape[0]), rng.uniform(0, shape[1]), rng.uniform(4, 12), rng.uniform(0.01, 0.07)
        X, Y = np.mgrid[0:shape[0], 0:shape[1]]
        truth = np.maximum(truth, h * np.clip(1 - ((X - cx) ** 2 + (Y - cy) ** 2) / r ** 2, 0, None))
    H = np.full(shape, np.nan)
    ub = np.full(shape, np.inf)
    cost = np.full(shape, np.nan)
    snaps = [MapSnapshot(H.copy(), CELL, ORIGIN, cost=cost.copy(), upper_bound=ub.copy(), version=0)]
    for k in range(1, n):
        x0 = 10 + 18 * k
        win = (slice(x0, min(x0 + 40, shape[0])), slice(20, 100))
        seen = truth[win] + rng.normal(0, 0.0005, truth[win].shape)
        hole = rng.random(seen.shape) < 0.01         # occluded cells
        seen[hole] = np.nan
        H[win] = seen
        ub[x0 + 40:x0 + 50, 30:90] = 0.03 + 0.01 * k        # rays over cells not seen yet
        cost[win] = np.where(np.isfinite(seen), rng.random(seen.shape), np.nan)
        if k == 4:
            H[5, 5] = 0.2           # a new highest known height far from the rest
        if k == 5:
            H[5, 5] = np.nan        # and gone again
            H[170, 110] = -0.01     # a new lowest one
        snaps.append(MapSnapshot(H.copy(), CELL, ORIGIN, cost=cost.copy(), upper_bound=ub.copy(), version=k))
    s = snaps[-1]
    snaps.append(MapSnapshot(s.heights.copy(), CELL, ORIGIN, cost=s.cost.copy(), upper_bound=s.upper_bound.copy(),
                             version=n))                    # a frame that changed nothing
    return snaps


@pytest.mark.parametrize("ignore_missing", [False, True])
def test_incremental_grid_is_the_full_build_bit_for_bit(ignore_missing):
    w = FootholdWeights(ignore_missing=ignore_missing)
    grids = assert_incremental_matches(growing_maps(), w)
    assert np.isfinite(grids[-1].cost).sum() > 1000          # footholds exist: not a trivial map
    assert grids[-1].cost is grids[-2].cost                   # nothing changed: arrays shared


def test_previous_grid_is_not_written_and_another_shape_builds_in_full():
    snaps = growing_maps(n=4)
    g1 = foothold_grid(snaps[1])
    before = {k: np.array(v) for k, v in [("cost", g1.cost), ("dil", g1.heights_dilated)]}
    foothold_grid(snaps[2], previous=g1)
    np.testing.assert_array_equal(g1.cost, before["cost"])
    np.testing.assert_array_equal(g1.heights_dilated, before["dil"])
    small = MapSnapshot(snaps[2].heights[:100], CELL, ORIGIN, version=3)
    same_grid(foothold_grid(small, previous=g1), foothold_grid(small))
    other = foothold_grid(snaps[2], FootholdWeights(ignore_missing=True), previous=g1)
    same_grid(other, foothold_grid(snaps[2], FootholdWeights(ignore_missing=True)))


def test_box_mean_matches_the_plain_mean_of_each_square():
    rng = np.random.default_rng(1)
    H = rng.normal(size=(23, 17))
    r = 3
    p = np.pad(H, r, mode="edge")
    ref = np.array([[p[i:i + 2 * r + 1, j:j + 2 * r + 1].mean() for j in range(17)] for i in range(23)])
    np.testing.assert_allclose(_box_mean(H, r), ref, rtol=0, atol=1e-12)
    # a window gives the same bits as the whole array, away from the window's edge
    np.testing.assert_array_equal(_box_mean(H[4:20, 2:15], r)[r:-r, r:-r], _box_mean(H, r)[4 + r:20 - r, 2 + r:15 - r])


def plain_disc_reduce(H, r, op):
    """The reference: op over every cell of the disc, one shift at a time."""
    p = np.pad(H, r, mode="edge")
    nx, ny = H.shape
    out = None
    for dx in range(-r, r + 1):
        for dy in range(-r, r + 1):
            if dx * dx + dy * dy <= r * r:
                v = p[r + dx:r + dx + nx, r + dy:r + dy + ny]
                out = v.copy() if out is None else op(out, v)
    return out


@pytest.mark.parametrize("r", [1, 2, 3, 4, 8])
@pytest.mark.parametrize("op", [np.maximum, np.minimum, np.fmax, np.fmin])
def test_disc_reduce_by_rows_is_the_plain_disc_reduction(r, op):
    from control.footholds import _disc_reduce
    rng = np.random.default_rng(r)
    H = rng.normal(size=(31, 19))
    H[rng.random(H.shape) < 0.3] = np.nan
    H[:8, :8] = np.nan                          # a patch with no value in reach
    np.testing.assert_array_equal(_disc_reduce(H, r, op), plain_disc_reduce(H, r, op))


# -- the ball foot ----------------------------------------------------------------------------
R = 0.01


def _ball_xy(n=60):
    x = (np.arange(n) - n // 2) * CELL
    return np.meshgrid(x, x, indexing="ij")


def test_the_ball_rests_on_a_plane_and_slides_at_its_slope():
    X, Y = _ball_xy()
    for s in (0.0, 0.2, 0.5, 1.0):
        H = s * X
        B = ball_surface(H, CELL, R)
        inner = (slice(10, -10), slice(10, -10))
        # on a plane the ball's lowest point is the plane under its centre, lifted by
        # R (1/cos - 1) where the ball touches uphill of its centre (its bottom point is no
        # longer the contact); the grid's discrete offsets see a little less of that lift
        lift = R * (math.sqrt(1 + s * s) - 1)
        assert np.all(B[inner] - H[inner] >= -1e-12)
        assert np.all(B[inner] - H[inner] <= lift + 1e-9)
        k = slide_slope(B, CELL, 0.015)[inner]
        assert np.allclose(k, s, atol=1e-9)


def test_a_pocket_holds_the_ball_and_a_rim_does_not():
    X, Y = _ball_xy()
    flank = 1.0                                   # 45° rock faces
    pocket = flank * np.abs(X)                    # a V groove along y
    ridge = -flank * np.abs(X)                    # a rock's rim along y
    Bp = ball_surface(pocket, CELL, R)
    # the ball sits on both faces above the groove's bottom: R (√2 − 1) for 45° faces
    assert abs(Bp[30, 30] - R * (math.sqrt(2) - 1)) < 1.5e-3
    assert slide_slope(Bp, CELL, 0.015)[30, 30] < 0.05
    kr = slide_slope(ball_surface(ridge, CELL, R), CELL, 0.015)[30, 30]
    assert kr > 0.5
    # on the groove both measures differ: the steepest cell within the foot rejects the
    # pocket, the ball's slide keeps it
    w_old = FootholdWeights(ball_slope=False)
    snap = MapSnapshot(pocket, CELL, (0.0, 0.0))
    assert np.isinf(foothold_grid(snap, w_old).cost[30, 30])
    g = foothold_grid(snap)
    assert np.isfinite(g.cost[30, 30])
    # the planner's foothold height is where the ball rests, not the groove's bottom
    x0, y0 = g.origin_xy[0] + 30 * CELL, g.origin_xy[1] + 30 * CELL
    assert abs(g.foot_height_at(np.array([x0]), np.array([y0]))[0] - Bp[30, 30]) < 1e-12
    assert g.height_at(np.array([x0]), np.array([y0]))[0] == 0.0


def test_without_discs_strikes_off_footholds_near_a_lost_one_and_leaves_the_grid_alone():
    from control.footholds import without_discs
    H = np.zeros((80, 120))
    grid = foothold_grid(MapSnapshot(H, CELL, ORIGIN, version=1))
    assert np.isfinite(grid.cost).all()
    out = without_discs(grid, [(0.0, 0.0)], 0.05)
    xs = ORIGIN[0] + CELL * np.arange(80)
    ys = ORIGIN[1] + CELL * np.arange(120)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    near = X ** 2 + Y ** 2 <= 0.05 ** 2
    assert near.sum() > 250
    assert np.isinf(out.cost[near]).all() and np.isinf(out.cost_relaxed[near]).all()
    assert np.isfinite(out.cost[~near]).all()
    assert np.isfinite(grid.cost).all()              # the map's own grid is not written to
    assert without_discs(grid, [], 0.05) is grid
