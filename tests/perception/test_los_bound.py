import numpy as np
import pytest

from perception.los_bound import update_upper_bound

CELL = 0.01


def _reference_bound(shape, origin, cell_m, cam, pts, samples=20001):
    """Dense sampling of each ray: a cell's bound is the ray height at the middle of its passage."""
    b = np.full(shape, np.inf)
    t = np.linspace(0.0, 1.0, samples)
    for p in pts:
        xyz = cam[None, :] + t[:, None] * (p - cam)[None, :]
        i = np.floor((xyz[:, 0] - origin[0]) / cell_m + 0.5).astype(int)
        j = np.floor((xyz[:, 1] - origin[1]) / cell_m + 0.5).astype(int)
        inside = (i >= 0) & (i < shape[0]) & (j >= 0) & (j < shape[1])
        for ci, cj in set(zip(i[inside], j[inside])):
            sel = inside & (i == ci) & (j == cj)
            tm = 0.5 * (t[sel].min() + t[sel].max())
            b[ci, cj] = min(b[ci, cj], cam[2] + tm * (p[2] - cam[2]))
    return b


def test_cells_behind_a_step_are_bounded_by_the_sight_line():
    # Ground z = 0, a 10 cm block over x in [0.2, 0.3] m, camera at x = 0, z = 0.3 m.
    # The sight line over the block's far edge (0.3, 0.1) reaches the ground at x = 0.45 m.
    nx, ny = 70, 5
    origin = (0.0, -0.02)
    cam = np.array([0.0, 0.0, 0.3])
    xs = origin[0] + CELL * np.arange(nx)
    top = [(x, 0.0, 0.1) for x in xs if 0.2 <= x <= 0.3 + 1e-9]
    ground = [(x, 0.0, 0.0) for x in xs if 0.45 - 1e-9 <= x <= 0.6 + 1e-9]
    pts = np.array(top + ground)
    bound = np.full((nx, ny), np.inf)
    update_upper_bound(bound, origin, CELL, cam, pts)
    jy = 2   # the cell row y = 0 the rays run along
    line = 0.3 - (0.2 / 0.3) * xs            # the grazing sight line
    occluded = (xs > 0.3 + 1e-9) & (xs < 0.45 - 1e-9)
    np.testing.assert_allclose(bound[occluded, jy], line[occluded], atol=1e-9)
    assert (bound[occluded, jy] > 0.0).all()            # the true ground is below the bound
    truth = np.where((xs >= 0.2 - 1e-9) & (xs <= 0.3 + 1e-9), 0.1, 0.0)
    seen = np.isfinite(bound[:, jy])
    assert (bound[seen, jy] >= truth[seen] - 1e-9).all()
    assert np.isinf(bound[:, [0, 1, 3, 4]]).all()       # no ray passes over other rows
    assert np.isinf(bound[xs > 0.6 + 0.5 * CELL, jy]).all()   # nothing seen beyond the last point


def test_matches_dense_reference_on_random_rays():
    rng = np.random.default_rng(1)
    shape = (23, 17)
    origin = (-0.05, 0.02)
    cam = np.array([0.04, 0.1, 0.25])
    pts = np.column_stack([rng.uniform(-0.2, 0.3, 40), rng.uniform(-0.1, 0.3, 40),
                           rng.uniform(-0.05, 0.05, 40)])
    got = np.full(shape, np.inf)
    update_upper_bound(got, origin, CELL, cam, pts)
    ref = _reference_bound(shape, origin, CELL, cam, pts)
    np.testing.assert_array_equal(np.isinf(got), np.isinf(ref))
    fin = np.isfinite(ref)
    # the reference's t sampling limits its agreement to about dz / samples
    np.testing.assert_allclose(got[fin], ref[fin], atol=2e-4)


def test_bound_only_decreases_and_skips_nan_points():
    bound = np.full((10, 10), 0.01)
    pts = np.array([[0.05, 0.05, 0.0], [np.nan, 0.0, 0.0]])
    update_upper_bound(bound, (0.0, 0.0), CELL, np.array([0.0, 0.0, 1.0]), pts)
    assert bound.max() == 0.01


def test_bad_input():
    with pytest.raises(ValueError, match="bound"):
        update_upper_bound(np.full((3, 3), np.inf, dtype=np.float32), (0, 0), CELL,
                           np.zeros(3), np.zeros((1, 3)))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        update_upper_bound(np.full((3, 3), np.inf), (0, 0), CELL, np.zeros(3), np.zeros((4, 2)))


def _reference_free(shape, origin, cell_m, cam, pts, shorten_m, samples=20001):
    """The bound's mid-passage heights, over the cells each ray has left before it comes
    within shorten_m (horizontally) of its point."""
    f = np.full(shape, np.inf)
    t = np.linspace(0.0, 1.0, samples)
    for p in pts:
        dxy = np.hypot(*(p - cam)[:2])
        if dxy <= 2 * shorten_m:
            continue
        t_free = 1.0 - shorten_m / dxy
        xyz = cam[None, :] + t[:, None] * (p - cam)[None, :]
        i = np.floor((xyz[:, 0] - origin[0]) / cell_m + 0.5).astype(int)
        j = np.floor((xyz[:, 1] - origin[1]) / cell_m + 0.5).astype(int)
        inside = (i >= 0) & (i < shape[0]) & (j >= 0) & (j < shape[1])
        for ci, cj in set(zip(i[inside], j[inside])):
            sel = inside & (i == ci) & (j == cj)
            if t[sel].max() > t_free:
                continue
            tm = 0.5 * (t[sel].min() + t[sel].max())
            f[ci, cj] = min(f[ci, cj], cam[2] + tm * (p[2] - cam[2]))
    return f


def test_free_space_walk_matches_dense_reference_and_leaves_the_bound_as_it_was():
    from perception.los_bound import update_bound_and_free
    rng = np.random.default_rng(2)
    shape, origin = (23, 17), (-0.05, 0.02)
    cam = np.array([0.04, 0.1, 0.25])
    pts = np.column_stack([rng.uniform(-0.2, 0.3, 40), rng.uniform(-0.1, 0.3, 40),
                           rng.uniform(-0.05, 0.05, 40)])
    pts[3] = [0.05, 0.11, 0.0]                      # shorter than 2 shorten_m: no free cells
    bound, free = np.full(shape, np.inf), np.full(shape, np.inf)
    update_bound_and_free(bound, free, 0.015, origin, CELL, cam, pts)
    alone = np.full(shape, np.inf)
    update_upper_bound(alone, origin, CELL, cam, pts)
    np.testing.assert_array_equal(bound, alone)
    ref = _reference_free(shape, origin, CELL, cam, pts, 0.015)
    np.testing.assert_array_equal(np.isinf(free), np.isinf(ref))
    fin = np.isfinite(ref)
    np.testing.assert_allclose(free[fin], ref[fin], atol=2e-4)
    assert fin.sum() > 50 and (free >= bound).all()
    with pytest.raises(ValueError, match="differ in shape"):
        update_bound_and_free(bound, np.full((3, 3), np.inf), 0.01, origin, CELL, cam, pts)
