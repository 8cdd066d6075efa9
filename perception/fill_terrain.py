"""Fill-Terrain (the paper's Fig. 6) and the baselines of its Table I.

Fill-Terrain fills each missing cell of a height map from the centre of the library patch that
best matches the cell's w x w neighbourhood, subject to the line-of-sight upper bound:

- n random w x w patches C are drawn from a library of fully known height maps;
- each is biased by b, the mean of (A - C) over the window's known cells, so only relative heights
  matter;
- similarity s = sum W B (C + b - A)^2 over the known cells (B), W a Gaussian of sigma w / 6.4
  (Efros and Leung's choice);
- violation v = sum (1 - B) max(C + b - Abar, 0)^2 over the window's missing cells, Abar the upper
  bound. (The printed formula weights by B, i.e. the known cells, where the bound is the height
  itself: that only repeats an unweighted similarity and never looks at a sight line; the issue
  reports it losing to constraints-as-heights in a trial.)
- the cell takes C_centre + b of the most similar patch with v = 0, else of the least violating.
Filled cells count as known for the cells after them.

Fill orders: "scan" (x outer, y inner, as printed) or "priority" (Efros and Leung: the missing cell
with the most known 8-neighbours first, ties in scan order). The random draws come from a
counter-based generator (splitmix64 of seed, fill step and sample index, mapped onto patches by
multiply-shift), so the plain-numpy `fill_terrain_numpy` reproduces the numba kernel draw for draw.

Baselines: `fill_unconstrained` (texture synthesis without the bound), `fill_constraints_as_heights`,
`fill_constant`, `fill_inpaint` (OpenCV Telea on float32). The "ignore missing heights" baseline
needs no fill: `perception.costmap.cost_map(..., ignore_missing=True)`.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from numba import njit

log = logging.getLogger(__name__)

ORDERS = ("priority", "scan")
KNOWN, FEASIBLE, VIOLATING, ISOLATED, SKIPPED = 0, 1, 2, 3, 4   # per-cell status of a fill
_ORDER_CODE = {"scan": 0, "priority": 1}


@dataclass(frozen=True)
class PatchLibrary:
    """Library maps packed for the kernel: one flat buffer, per-map offsets and shapes, and the
    cumulative count of w x w patch positions (maps are drawn in proportion to it)."""

    window: int
    flat: np.ndarray          # float64, all maps row-major with a common row stride (NaN-padded)
    offset: np.ndarray        # int64 (L,)
    nx: np.ndarray            # int64 (L,)
    ny: np.ndarray            # int64 (L,)
    cum: np.ndarray           # int64 (L + 1,), cum[l] = patches in maps before l
    mean: float               # mean height of the library
    stride: int               # row stride of `flat`
    lut: np.ndarray           # int64 (256,), map holding the patch index of each top-8-bit bucket
    abs_max: float = np.inf   # largest |height| in the library: bounds the rounding of the sums

    @property
    def n_patches(self) -> int:
        return int(self.cum[-1])


def prepare_library(library, window: int) -> PatchLibrary:
    """Validate and pack a list of fully known height maps for patches of side `window`."""
    if isinstance(library, PatchLibrary):
        if library.window != window:
            raise ValueError(f"library was prepared for window {library.window}, not {window}")
        return library
    maps = list(library) if library is not None else []
    if not maps:
        raise ValueError("library is empty: Fill-Terrain needs at least one fully known height map")
    arrays, nxs, nys, counts = [], [], [], []
    for k, m in enumerate(maps):
        a = np.asarray(m, dtype=np.float64)
        if a.ndim != 2:
            raise ValueError(f"library map {k} must be 2-D, got shape {a.shape}")
        if a.shape[0] < window or a.shape[1] < window:
            raise ValueError(f"library map {k} of shape {a.shape} is smaller than the "
                             f"{window}x{window} window")
        if not np.isfinite(a).all():
            raise ValueError(f"library map {k} has unknown (non-finite) cells; library maps "
                             "must be fully known")
        arrays.append(a)
        nxs.append(a.shape[0])
        nys.append(a.shape[1])
        counts.append((a.shape[0] - window + 1) * (a.shape[1] - window + 1))
    if sum(counts) >= 2 ** 32 or max(nxs) > 2 ** 16 or max(nys) > 2 ** 16:
        raise ValueError(f"library too large for the patch draws ({sum(counts)} patches, "
                         f"maps up to {max(nxs)}x{max(nys)})")
    # One row stride for every map, so a window cell is at the same flat offset in all of them
    # (patches never reach the padding).
    stride = max(nys)
    flats, offs, off = [], [], 0
    for a in arrays:
        padded = np.full((a.shape[0], stride), np.nan)
        padded[:, :a.shape[1]] = a
        flats.append(padded.ravel())
        offs.append(off)
        off += padded.size
    flat = np.concatenate(flats)
    cum = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    bucket_start = (np.arange(256, dtype=np.uint64) << np.uint64(24)) * np.uint64(cum[-1]) >> np.uint64(32)
    lut = (np.searchsorted(cum, bucket_start.astype(np.int64), side="right") - 1).astype(np.int64)
    return PatchLibrary(window, flat, np.array(offs, np.int64), np.array(nxs, np.int64),
                        np.array(nys, np.int64), cum,
                        float(np.mean([a.mean() for a in arrays])), int(stride), lut,
                        float(max(np.abs(a).max() for a in arrays)))


def gaussian_weights(window: int) -> np.ndarray:
    """W: a Gaussian of sigma window / 6.4 over the w x w window (Efros and Leung)."""
    half = window // 2
    d = np.arange(window) - half
    sigma = window / 6.4
    g = np.exp(-(d[:, None] ** 2 + d[None, :] ** 2) / (2 * sigma * sigma))
    return g / g.max()


# -- the kernel ------------------------------------------------------------------------------------
@njit(cache=True)
def _splitmix64(x):
    z = np.uint64(x) + np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


@njit(cache=True)
def _draw(seed_mix, step, k, n_samples, cum, lut):
    """Patch of sample k at fill step `step`: (library index, top-left row, top-left column).

    The map is drawn in proportion to its patch count (top 32 bits, multiply-shift onto the
    patch index, a 256-entry table then at most a step or two along `cum`); row and column come
    from the low 16-bit halves by multiply-shift. No division anywhere: this runs 100 times per
    filled cell.
    """
    z = _splitmix64(seed_mix ^ np.uint64(step * n_samples + k))
    hi = z >> np.uint64(32)
    p = np.int64((hi * np.uint64(cum[cum.shape[0] - 1])) >> np.uint64(32))
    lib = lut[np.int64(hi >> np.uint64(24))]
    while cum[lib + 1] <= p:
        lib += 1
    return lib, (z >> np.uint64(16)) & np.uint64(0xFFFF), z & np.uint64(0xFFFF)


@njit(cache=True, fastmath=True)
def _similarity_sums(flat, base, kn_off, kn_w, kn_a, nk):
    """Sums over the known cells of e = C - A: (sum e, sum W e, sum W e^2). Only finite values
    reach here, so fastmath may reassociate (and vectorise) the three reductions."""
    se = 0.0
    swe = 0.0
    swe2 = 0.0
    for t in range(nk):
        e = flat[base + kn_off[t]] - kn_a[t]
        we = kn_w[t] * e
        se += e
        swe += we
        swe2 += we * e
    return se, swe, swe2


@njit(cache=True)
def _near_bound(flat, base, pr_off, pr_w, pr_a, npr):
    """(q, sw) over the known cells next to the centre: q = sw * sum W e^2 - (sum W e)^2, i.e.
    sw times the smallest sum W (e + b)^2 any bias b gives these cells, so q / sw is a lower
    bound of the similarity s whatever the bias (and whatever the other cells add)."""
    sw = 0.0
    swe = 0.0
    swe2 = 0.0
    for t in range(npr):
        e = flat[base + pr_off[t]] - pr_a[t]
        we = pr_w[t] * e
        sw += pr_w[t]
        swe += we
        swe2 += we * e
    return swe2 * sw - swe * swe, sw


@njit(cache=True)
def _fill_cell(H, known, U, x, y, step, seed_mix, n_samples, use_bound, clamp, W,
               flat, offset, lnx, lny, stride, cum, lut, window, kn_off, kn_w, kn_a, ms_off, ms_u,
               pr_off, pr_w, pr_a, lib_abs):
    """Fill H[x, y]. Returns FEASIBLE or VIOLATING (which patch was used), or ISOLATED if the
    window has no known cell (then nothing was written)."""
    nx, ny = H.shape
    half = window // 2
    nk = 0
    nm = 0
    npr = 0
    sw = 0.0
    a_abs = 0.0
    for i in range(window):
        xi = x - half + i
        if xi < 0 or xi >= nx:
            continue
        for j in range(window):
            yj = y - half + j
            if yj < 0 or yj >= ny:
                continue
            if known[xi, yj]:
                kn_off[nk] = i * stride + j
                kn_w[nk] = W[i, j]
                kn_a[nk] = H[xi, yj]
                sw += W[i, j]
                nk += 1
                a_abs = max(a_abs, abs(H[xi, yj]))
                if abs(i - half) <= 1 and abs(j - half) <= 1:
                    pr_off[npr] = i * stride + j
                    pr_w[npr] = W[i, j]
                    pr_a[npr] = H[xi, yj]
                    npr += 1
            elif use_bound and U[xi, yj] < np.inf:
                ms_off[nm] = i * stride + j
                ms_u[nm] = U[xi, yj]
                nm += 1
    if nk == 0:
        return ISOLATED
    # Early rejection, exact: once a feasible patch is held, a patch whose cells next to the
    # centre alone give (at their best bias) more than the best s cannot be taken, so its
    # other cells are never read (about 4 patches in 5 at 200 samples). `slack` exceeds the
    # rounding of both sums (every |e| <= e_max), so no patch the full sums would take is
    # rejected: the fill is the one without the test, bit for bit.
    e_max = a_abs + lib_abs
    slack = 96.0 * (nk + 8) * 2.220446049250313e-16 * sw * e_max * e_max
    prune = npr >= 2
    # unsigned offsets: numba then skips the negative-index wrap on every library read
    centre_off = np.uint64(half * stride + half)
    best_s = np.inf
    best_v = np.inf
    best_h = 0.0
    feasible = False
    for k in range(n_samples):
        lib, zr, zc = _draw(seed_mix, step, k, n_samples, cum, lut)
        row = np.int64((zr * np.uint64(lnx[lib] - window + 1)) >> np.uint64(16))
        col = np.int64((zc * np.uint64(lny[lib] - window + 1)) >> np.uint64(16))
        base = np.uint64(offset[lib] + row * stride + col)
        if feasible and prune:
            q, swp = _near_bound(flat, base, pr_off, pr_w, pr_a, npr)
            if q > (best_s + slack) * swp:
                continue
        # b = mean over known cells of (A - C); s expanded around e = C - A.
        se, swe, swe2 = _similarity_sums(flat, base, kn_off, kn_w, kn_a, nk)
        b = -se / nk
        s = swe2 + 2.0 * b * swe + b * b * sw
        if feasible and not s < best_s:
            continue
        v = 0.0
        for t in range(nm):
            d = flat[base + ms_off[t]] + b - ms_u[t]
            if d > 0.0:
                v += d * d
                if feasible or v > best_v:
                    break
        if v == 0.0:
            feasible = True
            best_s = s
            best_h = flat[base + centre_off] + b
        elif not feasible and v < best_v:
            best_v = v
            best_h = flat[base + centre_off] + b
    if clamp and best_h > U[x, y]:
        best_h = U[x, y]
    H[x, y] = best_h
    known[x, y] = True
    return FEASIBLE if feasible else VIOLATING


_DEBRUIJN = 0x03F79D71B4CB0A89
_CTZ = np.zeros(64, np.int64)
for _i in range(64):
    _CTZ[((1 << _i) * _DEBRUIJN & 0xFFFFFFFFFFFFFFFF) >> 58] = _i


@njit(cache=True)
def _bucket_add(bits, size, first, c, i):
    w = i >> 6
    bits[c, w] |= np.uint64(1) << np.uint64(i & 63)
    size[c] += 1
    if w < first[c]:
        first[c] = w


@njit(cache=True)
def _bucket_remove(bits, size, c, i):
    bits[c, i >> 6] &= ~(np.uint64(1) << np.uint64(i & 63))
    size[c] -= 1


@njit(cache=True)
def _bucket_pop(bits, size, first, c):
    """Remove and return the lowest index in bucket c (not empty)."""
    w = first[c]
    while bits[c, w] == 0:
        w += 1
    first[c] = w
    v = bits[c, w]
    low = v & (~v + np.uint64(1))
    i = (w << 6) + _CTZ[np.int64((low * np.uint64(_DEBRUIJN)) >> np.uint64(58))]
    bits[c, w] = v ^ low
    size[c] -= 1
    return i


@njit(cache=True)
def _set_isolated(H, known, U, x, y, fallback_level, use_bound):
    """No known cell in the window: take the mean known height, capped by the bound."""
    h = fallback_level
    if use_bound and U[x, y] < h:
        h = U[x, y]
    H[x, y] = h
    known[x, y] = True


@njit(cache=True)
def _fill(H, U, order, n_samples, seed, use_bound, clamp, W, flat, offset, lnx, lny, stride, cum,
          lut, window, fallback_level, status, lib_abs):
    nx, ny = H.shape
    known = np.empty((nx, ny), dtype=np.bool_)
    for x in range(nx):
        for y in range(ny):
            known[x, y] = np.isfinite(H[x, y])
    ww = window * window
    kn_off = np.empty(ww, np.uint64)
    kn_w = np.empty(ww)
    kn_a = np.empty(ww)
    ms_off = np.empty(ww, np.uint64)
    ms_u = np.empty(ww)
    pr_off = np.empty(9, np.uint64)
    pr_w = np.empty(9)
    pr_a = np.empty(9)
    seed_mix = _splitmix64(np.uint64(seed))
    step = 0
    if order == 0:
        for x in range(nx):
            for y in range(ny):
                if not known[x, y] and status[x, y] != SKIPPED:
                    r = _fill_cell(H, known, U, x, y, step, seed_mix, n_samples, use_bound, clamp,
                                   W, flat, offset, lnx, lny, stride, cum, lut, window, kn_off,
                                   kn_w, kn_a, ms_off, ms_u, pr_off, pr_w, pr_a, lib_abs)
                    if r == ISOLATED:
                        _set_isolated(H, known, U, x, y, fallback_level, use_bound)
                    status[x, y] = r
                    step += 1
        return
    # Priority order: the missing cell with the most known neighbours, lowest scan index first.
    # One bitmap over the scan index per neighbour count (0..8): a cell moves up a bucket when a
    # neighbour is filled, and the next cell is the lowest set bit of the highest non-empty
    # bucket (a heap of stale keys cost 9 pushes and pops per cell).
    N = nx * ny
    n_words = (N + 63) >> 6
    bits = np.zeros((9, n_words), np.uint64)
    size = np.zeros(9, np.int64)
    first = np.full(9, n_words, np.int64)      # no set bit below this word
    count = np.zeros((nx, ny), np.int64)
    top = -1
    for x in range(nx):
        for y in range(ny):
            if not known[x, y] and status[x, y] != SKIPPED:
                c = 0
                for dx in range(-1, 2):
                    for dy in range(-1, 2):
                        xi, yj = x + dx, y + dy
                        if (dx != 0 or dy != 0) and 0 <= xi < nx and 0 <= yj < ny and known[xi, yj]:
                            c += 1
                count[x, y] = c
                _bucket_add(bits, size, first, c, x * ny + y)
                top = max(top, c)
    while True:
        while top >= 0 and size[top] == 0:
            top -= 1
        if top < 0:
            break
        idx = _bucket_pop(bits, size, first, top)
        x, y = idx // ny, idx % ny
        r = _fill_cell(H, known, U, x, y, step, seed_mix, n_samples, use_bound, clamp, W,
                       flat, offset, lnx, lny, stride, cum, lut, window, kn_off, kn_w, kn_a,
                       ms_off, ms_u, pr_off, pr_w, pr_a, lib_abs)
        if r == ISOLATED:
            _set_isolated(H, known, U, x, y, fallback_level, use_bound)
        status[x, y] = r
        step += 1
        for dx in range(-1, 2):
            for dy in range(-1, 2):
                xi, yj = x + dx, y + dy
                if (dx != 0 or dy != 0) and 0 <= xi < nx and 0 <= yj < ny and not known[xi, yj] \
                        and status[xi, yj] != SKIPPED:
                    c = count[xi, yj]
                    j = xi * ny + yj
                    _bucket_remove(bits, size, c, j)
                    count[xi, yj] = c + 1
                    _bucket_add(bits, size, first, c + 1, j)
                    top = max(top, c + 1)


# -- public API ------------------------------------------------------------------------------------
def _check_inputs(heights, upper_bound, bound_tol_m):
    H = np.asarray(heights, dtype=np.float64)
    if H.ndim != 2 or min(H.shape) < 1:
        raise ValueError(f"heights must be a non-empty 2-D grid, got shape {H.shape}")
    U = np.asarray(upper_bound, dtype=np.float64)
    if U.shape != H.shape:
        raise ValueError(f"upper_bound shape {U.shape} does not match heights shape {H.shape}")
    if np.isnan(U).any():
        raise ValueError("upper_bound has NaN cells; use +inf for unconstrained cells")
    known = np.isfinite(H)
    if np.isinf(H).any():
        raise ValueError("heights has infinite cells; use NaN for unknown cells")
    if not known.any():
        raise ValueError("heights has no known cell (all NaN); there is nothing to fill from")
    below = known & (U < H - bound_tol_m)
    if below.any():
        i, j = np.argwhere(below)[0]
        raise ValueError(f"upper_bound is below a known height at {below.sum()} cells, e.g. "
                         f"[{i}, {j}]: bound {U[i, j]:.4f} m < height {H[i, j]:.4f} m")
    return H, U


def _run(heights, upper_bound, library, window, samples, seed, order, use_bound, return_flags,
         bound_tol_m, clamp=False, return_status=False, mask=None):
    if not (isinstance(window, (int, np.integer)) and window >= 3 and window % 2 == 1):
        raise ValueError(f"window must be an odd integer >= 3, got {window!r}")
    if not (isinstance(samples, (int, np.integer)) and samples >= 1):
        raise ValueError(f"samples must be an integer >= 1, got {samples!r}")
    if order not in _ORDER_CODE:
        raise ValueError(f"order must be one of {', '.join(ORDERS)}, got {order!r}")
    if not (isinstance(seed, (int, np.integer)) and 0 <= seed < 2 ** 63):
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    H, U = _check_inputs(heights, upper_bound, bound_tol_m)
    lib = prepare_library(library, int(window))
    out = np.ascontiguousarray(H.copy())
    status = np.zeros(H.shape, dtype=np.int8)
    known = np.isfinite(H)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != H.shape:
            raise ValueError(f"mask shape {mask.shape} does not match heights shape {H.shape}")
        status[~known & ~mask] = SKIPPED
    fallback = float(H[known].mean())
    if (~known).any():
        _fill(out, np.ascontiguousarray(U), _ORDER_CODE[order], int(samples), int(seed),
              bool(use_bound), bool(clamp and use_bound), gaussian_weights(int(window)),
              lib.flat, lib.offset, lib.nx, lib.ny, lib.stride, lib.cum, lib.lut, int(window),
              fallback, status, lib.abs_max)
    flags = status == ISOLATED
    if flags.any():
        log.warning("%d cells had no known cell within the %dx%d window and were set from the "
                    "bound / the mean known height", int(flags.sum()), window, window)
    if return_status:
        return out, status
    return (out, flags) if return_flags else out


def fill_terrain(heights: np.ndarray, upper_bound: np.ndarray, library, *, window: int = 9,
                 samples: int = 100, seed: int = 0, order: str = "priority",
                 return_flags: bool = False, bound_tol_m: float = 1e-6,
                 clamp_to_bound: bool = False, return_status: bool = False, mask=None):
    """Fill every NaN cell of `heights` (Fill-Terrain), respecting `upper_bound` (+inf = free).

    library: a list of fully known height maps at the same cell size (or a PatchLibrary from
    prepare_library). Known cells are returned unchanged. With return_flags, also returns a bool
    mask of cells that had no known cell in their window and were set from the bound or the mean
    known height instead (only possible in scan order). With return_status, returns instead an
    int8 map: KNOWN (input), FEASIBLE (a non-violating patch was used, so the cell is at or
    under its bound), VIOLATING (every drawn patch violated; the least violating one was used) or
    ISOLATED. clamp_to_bound caps each filled cell at its bound (off by default: measured no
    gain). A bound below a known height by more than bound_tol_m is an error (clip the bound up
    to the fused heights first). With `mask` (bool, same shape), only unknown cells inside the
    mask are filled; the others stay NaN (status SKIPPED) and count as unknown in every patch
    (onboard, the mask is the occluded cells: out-of-view cells are not invented).
    """
    return _run(heights, upper_bound, library, window, samples, seed, order, True, return_flags,
                bound_tol_m, clamp_to_bound, return_status, mask)


def fill_unconstrained(heights: np.ndarray, library, *, window: int = 9, samples: int = 100,
                       seed: int = 0, order: str = "priority", return_flags: bool = False):
    """Baseline: texture synthesis without the geometric constraints (the same kernel, no bound)."""
    return _run(heights, np.full(np.shape(heights), np.inf), library, window, samples, seed,
                order, False, return_flags, 0.0)


def fill_constant(heights: np.ndarray, value: float | None = None) -> np.ndarray:
    """Baseline: every missing cell set to one value (default: the mean known height)."""
    H = np.array(heights, dtype=np.float64)
    known = np.isfinite(H)
    if not known.any():
        raise ValueError("heights has no known cell (all NaN)")
    H[~known] = float(H[known].mean()) if value is None else float(value)
    return H


def fill_constraints_as_heights(heights: np.ndarray, upper_bound: np.ndarray) -> np.ndarray:
    """Baseline: a missing cell takes its upper bound; cells with no bound take the mean known
    height."""
    H, U = _check_inputs(heights, upper_bound, np.inf)
    out = H.copy()
    missing = ~np.isfinite(H)
    out[missing] = U[missing]
    rest = ~np.isfinite(out)
    out[rest] = float(H[~missing].mean())
    return out


def fill_inpaint(heights: np.ndarray, radius_cells: int = 5) -> np.ndarray:
    """Baseline: OpenCV's Telea inpainting on float32 (what elevation-mapping stacks ship, in
    8-bit). Heights are mapped onto 0 .. 255 first: on float32 metres (values well below 1) this
    OpenCV build's Telea returned values of +-1 m inside a 5 cm ramp."""
    import cv2

    H = np.asarray(heights, dtype=np.float64)
    known = np.isfinite(H)
    if not known.any():
        raise ValueError("heights has no known cell (all NaN)")
    lo, hi = float(H[known].min()), float(H[known].max())
    span = hi - lo if hi > lo else 1.0
    src = np.where(known, (H - lo) * (255.0 / span), 0.0).astype(np.float32)
    mask = (~known).astype(np.uint8)
    filled = cv2.inpaint(src, mask, float(radius_cells), cv2.INPAINT_TELEA).astype(np.float64)
    out = H.copy()
    out[~known] = filled[~known] * (span / 255.0) + lo
    return out


# -- plain-numpy reference -----------------------------------------------------------------------
def _splitmix64_np(x):
    with np.errstate(over="ignore"):
        z = np.asarray(x, dtype=np.uint64) + np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return z ^ (z >> np.uint64(31))


def _patches_np(library, window, seed_mix, step, samples):
    counts = [(m.shape[0] - window + 1) * (m.shape[1] - window + 1) for m in library]
    cum = np.concatenate([[0], np.cumsum(counts)])
    k = np.arange(samples, dtype=np.uint64)
    z = _splitmix64_np(seed_mix ^ (np.uint64(step * samples) + k))
    with np.errstate(over="ignore"):
        p = (((z >> np.uint64(32)) * np.uint64(cum[-1])) >> np.uint64(32)).astype(np.int64)
    out = np.empty((samples, window, window))
    for s, ps in enumerate(p):
        lib = int(np.searchsorted(cum, ps, side="right") - 1)
        m = library[lib]
        x0 = int((int(z[s] >> np.uint64(16)) & 0xFFFF) * (m.shape[0] - window + 1) >> 16)
        y0 = int((int(z[s]) & 0xFFFF) * (m.shape[1] - window + 1) >> 16)
        out[s] = m[x0:x0 + window, y0:y0 + window]
    return out


def fill_terrain_numpy(heights, upper_bound, library, *, window=9, samples=100, seed=0,
                       order="priority", use_bound=True, return_status=False, mask=None):
    """Plain-numpy Fill-Terrain, the reference the numba kernel must match draw for draw (slow:
    for tests and the benchmark's ratio only; no input checks, no isolated-cell fallback)."""
    bound = np.asarray(upper_bound, float)
    library = [np.asarray(m, float) for m in library]
    H = np.asarray(heights, float).copy()
    nx, ny = H.shape
    half = window // 2
    W = gaussian_weights(window)
    known = np.isfinite(H)
    status = np.zeros(H.shape, np.int8)
    todo = ~known if mask is None else ~known & np.asarray(mask, bool)
    status[~known & ~todo] = SKIPPED
    seed_mix = _splitmix64_np(np.uint64(seed))

    def pad(a, v):
        return np.pad(a, half, constant_values=v)

    step = 0
    while todo.any():
        if order == "scan":
            x, y = np.argwhere(todo)[0]
        else:
            kp = np.pad(known, 1).astype(int)
            cnt = sum(kp[1 + dx:1 + dx + nx, 1 + dy:1 + dy + ny]
                      for dx in (-1, 0, 1) for dy in (-1, 0, 1) if dx or dy)
            score = np.where(todo, cnt, -1)
            best = score.max()
            x, y = np.argwhere(score == best)[0]
        A = pad(np.where(known, H, 0.0), 0.0)[x:x + window, y:y + window]
        B = pad(known, False)[x:x + window, y:y + window]
        Ub = pad(bound if use_bound else np.full(H.shape, np.inf), np.inf)[x:x + window, y:y + window]
        C = _patches_np(library, window, seed_mix, step, samples)
        m = B.sum()
        b = ((A - C) * B).sum(axis=(1, 2)) / m
        h = C[:, half, half] + b
        s = (W * B * (C - A + b[:, None, None]) ** 2).sum(axis=(1, 2))
        free = ~B & np.isfinite(Ub)
        over = np.where(free, C + b[:, None, None] - np.where(free, Ub, 0.0), 0.0)
        v = (np.maximum(over, 0.0) ** 2).sum(axis=(1, 2))
        feasible = v == 0
        k = np.flatnonzero(feasible)[np.argmin(s[feasible])] if feasible.any() else np.argmin(v)
        H[x, y] = h[k]
        known[x, y] = True
        todo[x, y] = False
        status[x, y] = FEASIBLE if feasible.any() else VIOLATING
        step += 1
    return (H, status) if return_status else H


def warmup() -> None:
    """Compile (or load from the numba cache) both fill orders before any control loop starts."""
    lib = [np.zeros((12, 12))]
    H = np.zeros((8, 8))
    H[3:5, 3:5] = np.nan
    for order in ORDERS:
        fill_terrain(H, np.full(H.shape, np.inf), lib, window=3, samples=2, order=order)
