import numpy as np
import pytest

from perception.fill_terrain import (FEASIBLE, KNOWN, VIOLATING, fill_constant, fill_constraints_as_heights, fill_inpaint,
                                     fill_terrain, fill_terrain_numpy, fill_unconstrained)

# -- fixtures --------------------------------------------------------------------------------------
def _rough(rng, shape):
    """Small rock-like maps: random plateaus (steps) plus a little noise."""
    H = np.zeros(shape)
    for _ in range(shape[0] * shape[1] // 40):
        x, y = rng.integers(0, shape[0]), rng.integers(0, shape[1])
        r = rng.integers(2, 6)
        H[max(0, x - r):x + r, max(0, y - r):y + r] = rng.uniform(0, 0.05)
    return H + rng.normal(0, 0.0005, shape)


@pytest.fixture(scope="module")
def case():
    rng = np.random.default_rng(11)
    library = [_rough(rng, (30, 30)), _rough(rng, (25, 34))]
    truth = _rough(rng, (24, 22))
    heights = truth.copy()
    heights[6:13, 8:15] = np.nan
    heights[rng.random(truth.shape) < 0.05] = np.nan
    bound = np.full(truth.shape, np.inf)
    missing = np.isnan(heights)
    bound[missing] = truth[missing] + rng.uniform(0.0, 0.01, missing.sum())
    bound[18:, :4] = np.inf
    return heights, bound, library, truth


@pytest.mark.parametrize("order", ["scan", "priority"])
def test_numba_fill_agrees_with_numpy_reference(case, order):
    heights, bound, library, _ = case
    got = fill_terrain(heights, bound, library, window=5, samples=12, seed=3, order=order)
    ref = fill_terrain_numpy(heights, bound, library, window=5, samples=12, seed=3, order=order)
    np.testing.assert_allclose(got, ref, atol=1e-12)
    again = fill_terrain(heights, bound, library, window=5, samples=12, seed=3, order=order)
    np.testing.assert_array_equal(got, again)
    other = fill_terrain(heights, bound, library, window=5, samples=12, seed=4, order=order)
    assert np.abs(other - got).max() > 0


@pytest.mark.parametrize("offset_m", [0.0, 3.0])
def test_early_rejection_keeps_the_reference_choice_at_many_samples(case, offset_m):
    """At 200 samples most patches are rejected from their centre cells alone; the choice (and
    so every filled height and status) is still the reference's, also with heights metres away
    from zero, where the sums' rounding is largest."""
    heights, bound, library, _ = case
    lib = [m + 0.5 * offset_m for m in library]
    got, status = fill_terrain(heights + offset_m, bound + offset_m, lib, window=5, samples=200,
                               seed=7, return_status=True)
    ref, ref_status = fill_terrain_numpy(heights + offset_m, bound + offset_m, lib, window=5,
                                         samples=200, seed=7, return_status=True)
    np.testing.assert_allclose(got, ref, atol=1e-12)
    np.testing.assert_array_equal(status, ref_status)


def test_unconstrained_agrees_with_reference(case):
    heights, bound, library, _ = case
    got = fill_unconstrained(heights, library, window=5, samples=8, seed=1)
    ref = fill_terrain_numpy(heights, np.full(heights.shape, np.inf), library, window=5, samples=8, seed=1)
    np.testing.assert_allclose(got, ref, atol=1e-12)


def test_known_cells_unchanged_and_no_nan(case):
    heights, bound, library, _ = case
    known = np.isfinite(heights)
    for out in (fill_terrain(heights, bound, library, window=7, samples=20),
                fill_unconstrained(heights, library, window=7, samples=20),
                fill_constraints_as_heights(heights, bound), fill_constant(heights),
                fill_inpaint(heights)):
        assert np.isfinite(out).all()
        np.testing.assert_array_equal(out[known], heights[known])
    assert np.isnan(heights).sum() > 60          # the input is not modified


@pytest.mark.parametrize("order", ["scan", "priority"])
def test_cells_with_a_feasible_draw_are_under_the_bound(case, order):
    heights, bound, library, truth = case
    out, status = fill_terrain(heights, bound, library, window=5, samples=12, seed=5, order=order,
                               return_status=True)
    ref, ref_status = fill_terrain_numpy(heights, bound, library, window=5, samples=12, seed=5,
                                         order=order, return_status=True)
    np.testing.assert_array_equal(status, ref_status)
    feasible = status == FEASIBLE
    assert feasible.sum() > 20 and (status == VIOLATING).sum() > 0   # both cases occur
    assert (out[feasible] <= bound[feasible] + 1e-12).all()
    assert (status[np.isfinite(heights)] == KNOWN).all()


def test_fill_respects_bound_when_a_feasible_patch_exists():
    # A flat library cannot fit a bound lying below the known rim except by the bias, so every
    # patch is feasible when the bound is above the rim level and the fill must stay under it.
    rng = np.random.default_rng(2)
    library = [rng.normal(0, 0.002, (40, 40))]
    H = np.zeros((30, 30))
    H[10:20, 10:20] = np.nan
    bound = np.full(H.shape, np.inf)
    bound[10:20, 10:20] = np.linspace(0.02, -0.03, 10)[:, None]   # a sight line dipping away
    bound[10:20, 10:20] = np.maximum(bound[10:20, 10:20], 0.01)   # stays above 1 cm: feasible
    out = fill_terrain(H, bound, library, window=5, samples=30)
    assert (out[10:20, 10:20] <= bound[10:20, 10:20] + 1e-12).all()
    # With a bound 5 cm below the rim some patches still violate; the best-effort fill goes down
    # towards the bound while the unconstrained fill stays at the rim level.
    low = np.full(H.shape, np.inf)
    low[10:20, 10:20] = -0.05
    con = fill_terrain(H, low, library, window=5, samples=30)
    unc = fill_unconstrained(H, library, window=5, samples=30)
    assert con[10:20, 10:20].mean() < unc[10:20, 10:20].mean() - 0.002


def test_isolated_region_is_filled_and_flagged():
    library = [np.zeros((20, 20))]
    H = np.full((20, 20), np.nan)
    H[19, 19] = 0.01      # scan order starts at [0, 0], far from the only known cell
    bound = np.full(H.shape, np.inf)
    bound[10:15, 10:15] = -0.02
    out, flags = fill_terrain(H, bound, library, window=3, samples=4, order="scan",
                              return_flags=True)
    assert np.isfinite(out).all() and flags.any()
    assert (out[flags] <= 0.01 + 1e-12).all()
    _, flags_p = fill_terrain(H, bound, library, window=3, samples=4, order="priority",
                              return_flags=True)
    assert not flags_p.any()          # the priority order grows from known cells


@pytest.mark.parametrize("kwargs, message", [
    (dict(upper_bound=np.full((5, 6), np.inf)), "shape"),
    (dict(library=[]), "empty"),
    (dict(library=[np.zeros((4, 30))]), "smaller than"),
    (dict(library=[np.full((30, 30), np.nan)]), "fully known"),
    (dict(window=4), "odd"),
    (dict(heights=np.full((6, 6), np.nan)), "all NaN"),
    (dict(upper_bound=np.full((6, 6), -1.0)), "below a known height"),
])
def test_bad_input_is_a_clear_value_error(kwargs, message):
    H = np.zeros((6, 6))
    H[2, 2] = np.nan
    args = dict(heights=H, upper_bound=np.full((6, 6), np.inf), library=[np.zeros((30, 30))])
    args.update(kwargs)
    window = args.pop("window", 5)
    with pytest.raises(ValueError, match=message):
        fill_terrain(args["heights"], args["upper_bound"], args["library"], window=window)


@pytest.mark.parametrize("order", ["scan", "priority"])
def test_mask_fills_only_its_cells_and_agrees_with_reference(case, order):
    heights, bound, library, _ = case
    missing = np.isnan(heights)
    mask = np.zeros(heights.shape, bool)
    mask[6:13, 8:15] = True                  # the occluded block; scattered holes stay unknown
    got, status = fill_terrain(heights, bound, library, window=5, samples=12, seed=3, order=order,
                               mask=mask, return_status=True)
    ref = fill_terrain_numpy(heights, bound, library, window=5, samples=12, seed=3, order=order,
                             mask=mask)
    np.testing.assert_allclose(got, ref, atol=1e-12, equal_nan=True)
    assert np.isfinite(got[missing & mask]).all()
    assert np.isnan(got[missing & ~mask]).all() and (missing & ~mask).sum() > 5
    assert (status[missing & ~mask] == 4).all()
    np.testing.assert_array_equal(got[~missing], heights[~missing])


def test_warmup_compiles_the_kernels():
    from perception import fill_terrain, los_bound

    fill_terrain.warmup()
    los_bound.warmup()
