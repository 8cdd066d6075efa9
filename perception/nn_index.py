"""Exact nearest-neighbour search in 3-D through a dense uniform grid (counting sort, numba).

Built once per target cloud and reused across ICP calls. A query scans Chebyshev shells of cells
around the query's cell and stops as soon as the best distance found is within the distance from
the query to the boundary of the scanned block, so the answer is exact up to `max_dist`.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

MAX_CELLS = 4_000_000


@nb.njit(cache=True)
def _build(points, normals, has_normals, cell, max_cells):
    """Drop non-finite rows, size the grid, counting-sort the points by cell."""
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
def _scan_cell(c, px, py, pz, pts, start, best_i, best_d2, dij, fz, k, cell):
    if start[c] == start[c + 1]:
        return best_i, best_d2
    dk = _axis_gap(fz, k) * cell
    if dij + dk * dk >= best_d2:
        return best_i, best_d2
    for k in range(start[c], start[c + 1]):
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
    within max_dist. `hint` (a sorted index, e.g. last iteration's match) seeds the bound."""
    fx = (px - lo[0]) / cell
    fy = (py - lo[1]) / cell
    fz = (pz - lo[2]) / cell
    ci = int(math.floor(fx))
    cj = int(math.floor(fy))
    ck = int(math.floor(fz))
    best_i = -1
    best_d2 = max_dist * max_dist
    if hint >= 0:
        dx = pts[hint, 0] - px
        dy = pts[hint, 1] - py
        dz = pts[hint, 2] - pz
        d2 = dx * dx + dy * dy + dz * dz
        if d2 <= best_d2:
            best_i, best_d2 = hint, d2
    max_shell = int(math.ceil(max_dist / cell))
    for s in range(max_shell + 1):
        i0, i1 = max(ci - s, 0), min(ci + s, nx - 1)
        j0, j1 = max(cj - s, 0), min(cj + s, ny - 1)
        k0, k1 = max(ck - s, 0), min(ck + s, nz - 1)
        for i in range(i0, i1 + 1):
            edge_i = i == ci - s or i == ci + s
            di = _axis_gap(fx, i) * cell
            di2 = di * di
            if di2 >= best_d2:
                continue
            for j in range(j0, j1 + 1):
                dj = _axis_gap(fy, j) * cell
                dij = di2 + dj * dj
                if dij >= best_d2:
                    continue
                base = (i * ny + j) * nz
                if edge_i or j == cj - s or j == cj + s:
                    for k in range(k0, k1 + 1):
                        best_i, best_d2 = _scan_cell(base + k, px, py, pz, pts, start, best_i,
                                                     best_d2, dij, fz, k, cell)
                else:
                    k = ck - s
                    if k >= 0 and k < nz:
                        best_i, best_d2 = _scan_cell(base + k, px, py, pz, pts, start, best_i,
                                                     best_d2, dij, fz, k, cell)
                    k = ck + s
                    if s > 0 and k >= 0 and k < nz:
                        best_i, best_d2 = _scan_cell(base + k, px, py, pz, pts, start, best_i,
                                                     best_d2, dij, fz, k, cell)
        # every unscanned point lies outside the block of cells ci-s .. ci+s (per axis)
        gap = min(fx - (ci - s), (ci + s + 1) - fx, fy - (cj - s), (cj + s + 1) - fy,
                  fz - (ck - s), (ck + s + 1) - fz) * cell
        if best_i >= 0 and best_d2 <= gap * gap:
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
