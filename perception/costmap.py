"""Terrain features and the foothold cost map of a height map H[ix, iy] (metres, NaN = unknown).

The features are those of the 2008 LittleDog planner (Kolter, Rodgers, Ng), each computed in square
neighbourhoods of a few radii: the slope of a least-squares plane, the height differential (centre
height minus the neighbourhood mean) and the standard deviation of heights. They are box sums over
integral images, so a 200 x 200 map costs a few milliseconds in plain numpy.

Neighbourhoods are clipped at the map border (cells outside the map are simply absent). Inside the
map an unknown (NaN) cell either makes the feature NaN (default) or is skipped
(`ignore_missing=True`, the "ignore missing heights" baseline of the paper's Table I).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

#: neighbourhood half-widths (m); a square of side 2*round(r/cell_m)+1 cells. The foot radius is 1 cm.
RADII_M = (0.01, 0.02, 0.04)

#: cost weights per feature kind, per radius. A feature is divided by its scale and weighted; the
#: sum z over all features and radii gives cost = 1 - exp(-z). The relative weights favour the
#: small radii (a 1 cm ball foot) and punish cracks more than crests (feet slip into cracks; rims
#: roll them off). The overall level is set so the cost discriminates on both whole-system
#: terrains: median cost about 0.3 on the 6 cm rock boards and about 0.5 on the 12 cm ones.
COST_WEIGHTS = {
    "slope": (0.5, 0.2, 0.1),        # per 1.0 of rise/run
    "hole": (0.6, 0.3, 0.15),        # centre below the neighbourhood mean, per scale
    "crest": (0.2, 0.1, 0.05),       # centre above the neighbourhood mean, per scale
    "std": (0.2, 0.2, 0.1),          # height spread, per scale
}
FEATURE_SCALES = {"slope": 2.2, "hole": 0.011, "crest": 0.022, "std": 0.022}


def _integral(stack: np.ndarray) -> np.ndarray:
    """Summed-area tables of a (q, nx, ny) stack, zero-padded in front: (q, nx + 1, ny + 1)."""
    q, nx, ny = stack.shape
    c = np.zeros((q, nx + 1, ny + 1))
    np.cumsum(stack, axis=1, out=c[:, 1:, 1:])
    np.cumsum(c[:, 1:, 1:], axis=2, out=c[:, 1:, 1:])
    return c


@njit(cache=True)
def _cell_tables(h0, known):
    """The eleven summed-area tables of terrain_features (m, 1 - m, h, h^2, I, J, I^2, J^2, IJ,
    I h, J h), cell-major (nx + 1, ny + 1, 11) so a window's corner sums are contiguous; the same
    sequential sums as _integral's two cumsums."""
    nx, ny = known.shape
    c = np.zeros((nx + 1, ny + 1, 11))
    for i in range(nx):
        fi = float(i)
        for j in range(ny):
            m = 1.0 if known[i, j] else 0.0
            h = h0[i, j]
            I = fi * m
            J = float(j) * m
            v = (m, 1.0 - m, h, h * h, I, J, I * I, J * J, I * J, I * h, J * h)
            for q in range(11):
                c[i + 1, j + 1, q] = c[i, j + 1, q] + v[q]
    for i in range(1, nx + 1):
        for j in range(1, ny + 1):
            for q in range(11):
                c[i, j, q] = c[i, j - 1, q] + c[i, j, q]
    return c


def _box_sums(c: np.ndarray, k: int) -> np.ndarray:
    """From summed-area tables, the sums over the (2k+1)^2 square around each cell, clipped at
    the border (edge padding turns the clipped corner indices into plain slices)."""
    q, nx1, ny1 = c.shape
    nx, ny = nx1 - 1, ny1 - 1
    p = np.pad(c, ((0, 0), (k, k), (k, k)), mode="edge")
    hi_i, hi_j = slice(2 * k + 1, 2 * k + 1 + nx), slice(2 * k + 1, 2 * k + 1 + ny)
    lo_i, lo_j = slice(0, nx), slice(0, ny)
    return p[:, hi_i, hi_j] - p[:, lo_i, hi_j] - p[:, hi_i, lo_j] + p[:, lo_i, lo_j]


def _radius_cells(radius_m: float, cell_m: float) -> int:
    return max(1, int(round(radius_m / cell_m)))


def _check(heights: np.ndarray, cell_m: float) -> np.ndarray:
    h = np.asarray(heights, dtype=np.float64)
    if h.ndim != 2 or min(h.shape) < 1:
        raise ValueError(f"heights must be a 2-D grid, got shape {h.shape}")
    if not cell_m > 0:
        raise ValueError(f"cell_m must be > 0, got {cell_m}")
    return h


def terrain_features(heights: np.ndarray, cell_m: float, *, radii_m=RADII_M,
                     ignore_missing: bool = False) -> dict[str, np.ndarray]:
    """Per-cell features, keyed `<kind>_r<mm>mm` for kind in slope, diff, std and each radius.

    slope: |gradient| of the least-squares plane through the neighbourhood (rise/run);
    diff: centre height minus the neighbourhood mean, centre included (m; negative in a crack);
    std: population standard deviation of the neighbourhood heights (m).
    A cell whose plane is degenerate (fewer than 3 non-collinear known cells) has NaN slope.
    """
    h = _check(heights, cell_m)
    known = np.isfinite(h)
    if not known.any():
        raise ValueError("heights has no known cell; features cannot be computed")
    nx, ny = h.shape
    # Centre heights on the map mean so the running sums of h and h^2 keep their precision.
    h0 = np.where(known, h - h[known].mean(), 0.0)
    m = known.astype(np.float64)
    I = np.broadcast_to(np.arange(nx, dtype=np.float64)[:, None], h.shape) * m
    J = np.broadcast_to(np.arange(ny, dtype=np.float64)[None, :], h.shape) * m
    i0 = np.arange(nx, dtype=np.float64)[:, None]
    j0 = np.arange(ny, dtype=np.float64)[None, :]
    centre = h0
    # One set of summed-area tables serves every radius.
    tables = _integral(np.stack([m, 1.0 - m, h0, h0 * h0, I, J, I * I, J * J, I * J, I * h0, J * h0]))
    out: dict[str, np.ndarray] = {}
    for r_m in radii_m:
        k = _radius_cells(r_m, cell_m)
        n, n_missing, S, SS, SI, SJ, SII, SJJ, SIJ, SIh, SJh = _box_sums(tables, k)
        if ignore_missing:
            invalid = (n < 1) | ~known
        else:
            # Any unknown cell inside the (clipped) window poisons the feature.
            invalid = n_missing > 0.5
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = S / n
            var = np.maximum(SS / n - mean * mean, 0.0)
            # Plane h = a + b dx + c dy in offsets (dx, dy) from the window's centre cell.
            sx, sy = SI - n * i0, SJ - n * j0
            sxx = SII - 2 * i0 * SI + n * i0 * i0
            syy = SJJ - 2 * j0 * SJ + n * j0 * j0
            sxy = SIJ - i0 * SJ - j0 * SI + n * i0 * j0
            sxh, syh = SIh - i0 * S, SJh - j0 * S
            # Eliminate a with the known-cell means, leaving a 2x2 system for (b, c).
            cxx = sxx - sx * sx / n
            cyy = syy - sy * sy / n
            cxy = sxy - sx * sy / n
            cxh = sxh - sx * S / n
            cyh = syh - sy * S / n
            det = cxx * cyy - cxy * cxy
            ok = det > 1e-9 * np.maximum(cxx * cyy, 1e-30)
            b = np.where(ok, (cyy * cxh - cxy * cyh) / det, np.nan)
            c = np.where(ok, (cxx * cyh - cxy * cxh) / det, np.nan)
            slope = np.hypot(b, c) / cell_m
        diff = centre - mean
        mm = f"{r_m * 1000:.0f}mm"
        for name, v in (("slope", slope), ("diff", diff), ("std", np.sqrt(var))):
            v = np.where(invalid, np.nan, v)
            if name == "diff":
                v = np.where(known, v, np.nan)
            out[f"{name}_r{mm}"] = v
    return out


@njit(cache=True)
def _cost_kernel(tables, known, h0, ks, wts, cell_m, ignore_missing, out):
    """cost_map_numpy's arithmetic cell by cell, straight from the summed-area tables: one pass
    over the map instead of some fifty whole-array temporaries per radius."""
    nx, ny = known.shape
    vals = np.empty(11)
    for i in range(nx):
        for j in range(ny):
            z = 0.0
            nan = False
            kn = known[i, j]
            fi, fj = float(i), float(j)
            for r in range(ks.shape[0]):
                k = ks[r]
                lo_i, hi_i = max(i - k, 0), min(i + k + 1, nx)
                lo_j, hi_j = max(j - k, 0), min(j + k + 1, ny)
                for q in range(11):
                    vals[q] = (tables[hi_i, hi_j, q] - tables[lo_i, hi_j, q]
                               - tables[hi_i, lo_j, q] + tables[lo_i, lo_j, q])
                n, n_missing, S, SS = vals[0], vals[1], vals[2], vals[3]
                SI, SJ, SII, SJJ, SIJ, SIh, SJh = vals[4], vals[5], vals[6], vals[7], vals[8], vals[9], vals[10]
                if ignore_missing:
                    invalid = n < 1 or not kn
                else:
                    invalid = n_missing > 0.5
                if invalid:
                    if not ignore_missing:
                        nan = True
                    continue
                # n >= 1 here (a valid window holds a known cell)
                mean = S / n
                var = max(SS / n - mean * mean, 0.0)
                sx, sy = SI - n * fi, SJ - n * fj
                sxx = SII - 2 * fi * SI + n * fi * fi
                syy = SJJ - 2 * fj * SJ + n * fj * fj
                sxy = SIJ - fi * SJ - fj * SI + n * fi * fj
                sxh, syh = SIh - fi * S, SJh - fj * S
                cxx = sxx - sx * sx / n
                cyy = syy - sy * sy / n
                cxy = sxy - sx * sy / n
                cxh = sxh - sx * S / n
                cyh = syh - sy * S / n
                det = cxx * cyy - cxy * cxy
                if det > 1e-9 * max(cxx * cyy, 1e-30):
                    b = (cyy * cxh - cxy * cyh) / det
                    c = (cxx * cyh - cxy * cxh) / det
                    z += wts[0, r] * (math.hypot(b, c) / cell_m)
                elif not ignore_missing:
                    nan = True
                if kn:
                    diff = h0[i, j] - mean
                    z += wts[1, r] * max(-diff, 0.0)
                    z += wts[2, r] * max(diff, 0.0)
                elif not ignore_missing:
                    nan = True
                z += wts[3, r] * math.sqrt(var)
            if (ignore_missing and not kn) or (not ignore_missing and nan):
                out[i, j] = np.nan
            else:
                out[i, j] = 1.0 - math.exp(-z)


def cost_map(heights: np.ndarray, cell_m: float, *, ignore_missing: bool = False,
             radii_m=RADII_M, weights=None) -> np.ndarray:
    """Foothold cost in [0, 1) per cell: 1 - exp(-z), z the weighted sum of scaled features.

    With ignore_missing=False a cell is NaN when any unknown cell lies in its largest
    neighbourhood; with ignore_missing=True only unknown cells themselves are NaN, and a
    degenerate plane fit contributes no slope term. (A numba kernel; cost_map_numpy is its
    plain-numpy reference.)
    """
    w = COST_WEIGHTS if weights is None else weights
    h = _check(heights, cell_m)
    known = np.isfinite(h)
    if not known.any():
        raise ValueError("heights has no known cell; features cannot be computed")
    h0 = np.where(known, h - h[known].mean(), 0.0)
    tables = _cell_tables(h0, known)
    ks = np.array([_radius_cells(r, cell_m) for r in radii_m], np.int64)
    wts = np.array([[w[kind][ir] / FEATURE_SCALES[kind] for ir in range(len(radii_m))]
                    for kind in ("slope", "hole", "crest", "std")])
    out = np.empty(h.shape)
    _cost_kernel(tables, known, h0, ks, wts, float(cell_m), bool(ignore_missing), out)
    return out


def warmup() -> None:
    """Compile (or load from the numba cache) before any control loop starts."""
    h = np.zeros((12, 12))
    h[3, 4] = np.nan
    for ignore in (False, True):
        cost_map(h, 0.005, ignore_missing=ignore)


def cost_map_numpy(heights: np.ndarray, cell_m: float, *, ignore_missing: bool = False,
                   radii_m=RADII_M, weights=None) -> np.ndarray:
    """The plain-numpy cost map (terrain_features, then the weighted sum): cost_map's reference."""
    w = COST_WEIGHTS if weights is None else weights
    f = terrain_features(heights, cell_m, radii_m=radii_m, ignore_missing=ignore_missing)
    z = np.zeros(np.shape(heights))
    nan = np.zeros(np.shape(heights), dtype=bool)
    for ir, r_m in enumerate(radii_m):
        mm = f"{r_m * 1000:.0f}mm"
        slope, diff, std = f[f"slope_r{mm}"], f[f"diff_r{mm}"], f[f"std_r{mm}"]
        terms = (
            (w["slope"][ir] / FEATURE_SCALES["slope"], slope),
            (w["hole"][ir] / FEATURE_SCALES["hole"], np.maximum(-diff, 0.0)),
            (w["crest"][ir] / FEATURE_SCALES["crest"], np.maximum(diff, 0.0)),
            (w["std"][ir] / FEATURE_SCALES["std"], std),
        )
        for weight, v in terms:
            if ignore_missing:
                z += weight * np.nan_to_num(v, nan=0.0)
            else:
                nan |= np.isnan(v)
                z += weight * np.where(np.isnan(v), 0.0, v)
    cost = 1.0 - np.exp(-z)
    if ignore_missing:
        cost[~np.isfinite(np.asarray(heights, float))] = np.nan
    else:
        cost[nan] = np.nan
    return cost
