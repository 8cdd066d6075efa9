"""Exact nearest-neighbour search in 3-D through a dense uniform grid (counting sort, numba).

Built once per target cloud and reused across ICP calls. Points are sorted by cell with z
fastest, so each (x, y) column of cells is one contiguous run. A query scans square rings of
columns around its own, reads in each column only the z range within the best distance so far,
and stops as soon as that distance is within the distance from the query to the boundary of the
scanned block, so the answer is exact up to `max_dist`. (Against 3-D shells of cells this reads
the same points but skips most per-cell bookkeeping: 0.5 instead of 0.65 ms for 3000 queries.)
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

MAX_CELLS = 4_000_000


@nb.njit(cache=True)
def _build(points, normals, has_normals, cell, max_cells):
    """Drop non-finite rows, size the grid, counting-sort the points by cell (z fastest)."""
    n = points.shape[0]
    ok = np.empty(n, np.bool_)
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    m = 0
    for i in range(n):
        good = True
        for a in range(3):
            if not np.isfinite(points[i, a]):
                good = False
            if has_normals and not np.isfinite(normals[i, a]):
                good = False
        ok[i] = good
        if good:
            m += 1
            for a in range(3):
                lo[a] = min(lo[a], points[i, a])
                hi[a] = max(hi[a], points[i, a])
    if m == 0:
        lo[:] = 0.0
        hi[:] = 0.0
    lo -= 1e-9
    dims = np.ones(3, np.int64)
    # coarsen the grid rather than allocate a huge one for a widely spread cloud
    while True:
        total = 1
        for a in range(3):
            dims[a] = int((hi[a] - lo[a]) / cell) + 1
            total *= dims[a]
        if total <= max_cells:
            break
        cell *= 1.5
    nx, ny, nz = dims[0], dims[1], dims[2]
    inv = 1.0 / cell
    cell_of = np.empty(n, np.int64)
    counts = np.zeros(nx * ny * nz + 1, np.int64)
    for i in range(n):
        if not ok[i]:
            cell_of[i] = -1
            continue
        ix = min(int((points[i, 0] - lo[0]) * inv), nx - 1)
        iy = min(int((points[i, 1] - lo[1]) * inv), ny - 1)
        iz = min(int((points[i, 2] - lo[2]) * inv), nz - 1)
        c = (ix * ny + iy) * nz + iz
        cell_of[i] = c
        counts[c + 1] += 1
    for c in range(nx * ny * nz):
        counts[c + 1] += counts[c]
    fill = counts[:-1].copy()
    perm = np.empty(m, np.int64)
    pts = np.empty((m, 3))
    nrm = np.empty((m if has_normals else 0, 3))
    for i in range(n):
        c = cell_of[i]
        if c < 0:
            continue
        k = fill[c]
        fill[c] += 1
        perm[k] = i
        for a in range(3):
            pts[k, a] = points[i, a]
            if has_normals:
                nrm[k, a] = normals[i, a]
    return pts, nrm, counts, perm, lo, dims, cell


@nb.njit(cache=True, inline="always")
def _axis_gap(f, i):
    """Distance (in cells) from coordinate f to the cell interval [i, i + 1)."""
    if f < i:
        return i - f
    if f > i + 1:
        return f - i - 1
    return 0.0


@nb.njit(cache=True, inline="always")
def _scan_column(base, dij, px, py, pz, lo_z, inv, nz, pts, start, best_i, best_d2):
    """Scan the points of column `base` whose z cell can hold a point nearer than best_d2.

    Cells are sorted z-fastest, so the z cells of a column form one contiguous run of points."""
    rz = math.sqrt(best_d2 - dij)
    k0 = int(math.floor((pz - rz - lo_z) * inv))
    k1 = int(math.floor((pz + rz - lo_z) * inv))
    if k0 < 0:
        k0 = 0
    if k1 > nz - 1:
        k1 = nz - 1
    if k0 > k1:
        return best_i, best_d2
    for k in range(start[base + k0], start[base + k1 + 1]):
        dx = pts[k, 0] - px
        dy = pts[k, 1] - py
        dz = pts[k, 2] - pz
        d2 = dx * dx + dy * dy + dz * dz
        if d2 < best_d2:
            best_d2 = d2
            best_i = k
    return best_i, best_d2


@nb.njit(cache=True)
def nearest(px, py, pz, pts, start, lo, cell, nx, ny, nz, max_dist, hint=-1):
    """Index (into the sorted points) and squared distance of the nearest point; -1 if none
    within max_dist. `hint` (a sorted index, e.g. last iteration's match) seeds the bound.

    Searches square rings of (x, y) columns outward; in each column only the z range within
    the current best distance is read, so z needs no rings of its own."""
    inv = 1.0 / cell
    fx = (px - lo[0]) * inv
    fy = (py - lo[1]) * inv
    ci = int(math.floor(fx))
    cj = int(math.floor(fy))
    best_i = -1
    best_d2 = max_dist * max_dist
    max_shell = int(math.ceil(max_dist * inv))
    fz = (pz - lo[2]) * inv
    if not (fx > -max_shell and fx < nx + max_shell and fy > -max_shell and fy < ny + max_shell
            and fz > -max_shell and fz < nz + max_shell):
        # farther than max_dist from the grid's box (or not finite): nothing to find
        return best_i, best_d2
    if hint >= 0:
        dx = pts[hint, 0] - px
        dy = pts[hint, 1] - py
        dz = pts[hint, 2] - pz
        d2 = dx * dx + dy * dy + dz * dz
        if d2 <= best_d2:
            best_i, best_d2 = hint, d2
    for s in range(max_shell + 1):
        i0, i1 = max(ci - s, 0), min(ci + s, nx - 1)
        j0, j1 = max(cj - s, 0), min(cj + s, ny - 1)
        for i in range(i0, i1 + 1):
            di = _axis_gap(fx, i) * cell
            di2 = di * di
            if di2 >= best_d2:
                continue
            # the ring's first and last rows whole; the rows between only at its two ends
            edge = i == ci - s or i == ci + s
            for j in range(j0 if edge else cj - s, (j1 if edge else cj + s) + 1,
                           1 if edge else 2 * s):
                if j < 0 or j >= ny:
                    continue
                dj = _axis_gap(fy, j) * cell
                dij = di2 + dj * dj
                if dij < best_d2:
                    best_i, best_d2 = _scan_column((i * ny + j) * nz, dij, px, py, pz, lo[2],
                                                   inv, nz, pts, start, best_i, best_d2)
        # every unscanned point lies in a column outside the block ci-s .. ci+s, cj-s .. cj+s
        gap = min(fx - (ci - s), (ci + s + 1) - fx, fy - (cj - s), (cj + s + 1) - fy) * cell
        if best_d2 <= gap * gap:
            break
    return best_i, best_d2


@nb.njit(cache=True)
def _query(queries, pts, start, lo, cell, nx, ny, nz, max_dist, out_i, out_d2):
    for q in range(queries.shape[0]):
        out_i[q], out_d2[q] = nearest(queries[q, 0], queries[q, 1], queries[q, 2], pts, start,
                                      lo, cell, nx, ny, nz, max_dist)


class GridIndex:
    """Nearest-neighbour index over a fixed (N, 3) cloud; non-finite points are dropped.

    `points` and `normals` (if given) are stored sorted by cell; `perm[k]` is the input row of
    sorted row k.
    """

    def __init__(self, points: np.ndarray, cell_m: float = 0.01, normals: np.ndarray | None = None):
        pts = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        if normals is None:
            nrm = np.zeros((0, 3))
        else:
            nrm = np.ascontiguousarray(np.asarray(normals, dtype=np.float64).reshape(-1, 3))
            if nrm.shape != pts.shape:
                raise ValueError(f"normals shape {nrm.shape} does not match points {pts.shape}")
        if not cell_m > 0:
            raise ValueError(f"cell_m must be > 0, got {cell_m}")
        (self.points, nrm_sorted, self.start, self.perm, self.lo, dims,
         cell) = _build(pts, nrm, normals is not None, float(cell_m), MAX_CELLS)
        self.normals = None if normals is None else nrm_sorted
        self.cell_m = float(cell)
        self.dims = (int(dims[0]), int(dims[1]), int(dims[2]))

    def __len__(self) -> int:
        return self.points.shape[0]

    def query(self, queries: np.ndarray, max_dist: float) -> tuple[np.ndarray, np.ndarray]:
        """(indices into the input cloud, distances); -1 and inf where nothing is within max_dist."""
        q = np.ascontiguousarray(np.asarray(queries, dtype=np.float64).reshape(-1, 3))
        out_i = np.empty(q.shape[0], np.int64)
        out_d2 = np.empty(q.shape[0])
        _query(q, self.points, self.start, self.lo, self.cell_m, *self.dims, float(max_dist),
               out_i, out_d2)
        found = out_i >= 0
        idx = np.full(q.shape[0], -1, np.int64)
        idx[found] = self.perm[out_i[found]]
        return idx, np.where(found, np.sqrt(out_d2), np.inf)


def warmup() -> None:
    rng = np.random.default_rng(0)
    GridIndex(rng.random((50, 3)), 0.2).query(rng.random((5, 3)), 0.5)
