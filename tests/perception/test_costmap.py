import numpy as np
import pytest

from perception.costmap import COST_WEIGHTS, FEATURE_SCALES, RADII_M, cost_map, terrain_features

CELL = 0.005


def _reference_features(h, cell_m, radii_m, ignore_missing):
    """Brute force: loop over cells, least squares per window (numpy.linalg)."""
    nx, ny = h.shape
    out = {}
    for r_m in radii_m:
        k = max(1, int(round(r_m / cell_m)))
        mm = f"{r_m * 1000:.0f}mm"
        slope = np.full(h.shape, np.nan)
        diff = np.full(h.shape, np.nan)
        std = np.full(h.shape, np.nan)
        for i in range(nx):
            for j in range(ny):
                win = h[max(0, i - k):i + k + 1, max(0, j - k):j + k + 1]
                di, dj = np.meshgrid(np.arange(max(0, i - k), min(nx, i + k + 1)) - i,
                                     np.arange(max(0, j - k), min(ny, j + k + 1)) - j, indexing="ij")
                ok = np.isfinite(win)
                if not ignore_missing and not ok.all():
                    continue
                if ignore_missing and not np.isfinite(h[i, j]):
                    continue
                v = win[ok]
                std[i, j] = v.std()
                diff[i, j] = h[i, j] - v.mean()
                A = np.stack([np.ones(v.size), di[ok], dj[ok]], axis=1)
                if np.linalg.matrix_rank(A) == 3:
                    coef = np.linalg.lstsq(A, v, rcond=None)[0]
                    slope[i, j] = np.hypot(coef[1], coef[2]) / cell_m
        out[f"slope_r{mm}"], out[f"diff_r{mm}"], out[f"std_r{mm}"] = slope, diff, std
    return out


def test_tilted_plane_features_match_hand_values():
    x = np.arange(40) * CELL
    h = np.broadcast_to(0.2 * x[:, None], (40, 30)).copy()
    f = terrain_features(h, CELL)
    for r_m in RADII_M:
        k = int(round(r_m / CELL))
        mm = f"{r_m * 1000:.0f}mm"
        np.testing.assert_allclose(f[f"slope_r{mm}"], 0.2, atol=1e-9)
        inner = (slice(k, 40 - k), slice(k, 30 - k))
        np.testing.assert_allclose(f[f"diff_r{mm}"][inner], 0.0, atol=1e-12)
        # std of dx over a (2k+1)^2 square: sqrt(k(k+1)/3) cells
        np.testing.assert_allclose(f[f"std_r{mm}"][inner], 0.2 * CELL * np.sqrt(k * (k + 1) / 3), rtol=1e-9)


def test_pit_differential_and_std_match_hand_values():
    h = np.zeros((41, 41))
    d = 0.02
    h[20, 20] = -d
    f = terrain_features(h, CELL)
    z = 0.0
    for ir, r_m in enumerate(RADII_M):
        k = int(round(r_m / CELL))
        n = (2 * k + 1) ** 2
        z += (COST_WEIGHTS["hole"][ir] * d * (1 - 1 / n) / FEATURE_SCALES["hole"]
              + COST_WEIGHTS["std"][ir] * d * np.sqrt((1 / n) * (1 - 1 / n)) / FEATURE_SCALES["std"])
        mm = f"{r_m * 1000:.0f}mm"
        assert f[f"diff_r{mm}"][20, 20] == pytest.approx(-d * (1 - 1 / n), rel=1e-9)
        assert f[f"std_r{mm}"][20, 20] == pytest.approx(d * np.sqrt((1 / n) * (1 - 1 / n)), rel=1e-9)
        assert f[f"slope_r{mm}"][20, 20] == pytest.approx(0.0, abs=1e-9)   # symmetric pit
    c = cost_map(h, CELL)
    assert c[20, 20] == pytest.approx(1 - np.exp(-z), rel=1e-9)
    assert c[0, 0] == 0.0 and c.max() == c[20, 20]


@pytest.mark.parametrize("ignore_missing", [False, True])
def test_features_match_brute_force_with_missing_cells(ignore_missing):
    rng = np.random.default_rng(3)
    h = np.cumsum(rng.normal(0, 0.002, (26, 23)), axis=0)
    h[rng.random(h.shape) < 0.08] = np.nan
    h[10:14, 5:9] = np.nan
    radii = (0.005, 0.015)
    got = terrain_features(h, CELL, radii_m=radii, ignore_missing=ignore_missing)
    ref = _reference_features(h, CELL, radii, ignore_missing)
    for key in ref:
        np.testing.assert_array_equal(np.isnan(got[key]), np.isnan(ref[key]), err_msg=key)
        np.testing.assert_allclose(got[key], ref[key], atol=1e-9, equal_nan=True, err_msg=key)


def test_cost_range_and_nan_behaviour():
    rng = np.random.default_rng(0)
    h = rng.normal(0, 0.01, (60, 60))
    c = cost_map(h, CELL)
    assert np.isfinite(c).all() and c.min() >= 0.0 and c.max() < 1.0
    h[30, 30] = np.nan
    k = int(round(max(RADII_M) / CELL))
    c = cost_map(h, CELL)
    assert np.isnan(c[30 - k:31 + k, 30 - k:31 + k]).all()
    assert np.isfinite(c[30 - k - 1, 30]) and np.isfinite(c[30, 30 + k + 1])
    ci = cost_map(h, CELL, ignore_missing=True)
    assert np.isnan(ci[30, 30]) and np.isfinite(np.delete(ci.ravel(), 30 * 60 + 30)).all()


def test_bad_input():
    with pytest.raises(ValueError, match="no known cell"):
        cost_map(np.full((5, 5), np.nan), CELL)
    with pytest.raises(ValueError, match="2-D"):
        cost_map(np.zeros(5), CELL)


@pytest.mark.parametrize("ignore_missing", [False, True])
def test_the_cost_kernel_matches_the_numpy_cost_map(ignore_missing):
    from perception.costmap import cost_map_numpy
    rng = np.random.default_rng(4)
    i, j = np.meshgrid(np.arange(70), np.arange(55), indexing="ij")
    h = 0.02 * np.sin(i / 6.0) * np.cos(j / 9.0) + rng.normal(0, 0.002, i.shape)
    h[rng.random(h.shape) < 0.002] = np.nan         # scattered holes
    h[20:28, 30:41] = np.nan                         # a shadow
    h[:, 50:] = 0.01                                 # a flat strip: degenerate planes at radius 1
    h[0:3, 50:52] = np.nan
    got = cost_map(h, CELL, ignore_missing=ignore_missing)
    ref = cost_map_numpy(h, CELL, ignore_missing=ignore_missing)
    assert np.array_equal(np.isnan(got), np.isnan(ref))
    assert np.isfinite(got).sum() > 500 and np.isnan(got).sum() >= 90
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12, equal_nan=True)
