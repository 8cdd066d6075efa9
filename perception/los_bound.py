"""Line-of-sight upper bound on terrain height (the geometric constraint of the paper's Fig. 5).

A range measurement means the straight segment from the camera to the measured point is free, so
the terrain under every cell that segment passes over lies below it. The bound of a cell is the
lowest such sight line; +inf where no sight line passes.

The ray's height over a cell is taken at the middle of its passage over the cell (the 2-D grid
traversal of Amanatides and Woo), an unbiased value for the cell centre; a ray crossing a cell
centre gives exactly its height there.
"""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _ray_bound(bound, free, t_free, ox, oy, cell_m, cx, cy, cz, px, py, pz):
    """Lower bound along the ray and, over the cells the ray has left before t_free (its
    fraction; < 0: none), free as well."""
    nx, ny = bound.shape
    # Ray in grid units: cell (i, j) covers [i - 0.5, i + 0.5) x [j - 0.5, j + 0.5).
    ax = (cx - ox) / cell_m + 0.5
    ay = (cy - oy) / cell_m + 0.5
    dx = (px - ox) / cell_m + 0.5 - ax
    dy = (py - oy) / cell_m + 0.5 - ay
    dz = pz - cz
    # Clip t in [0, 1] to the grid rectangle [0, nx] x [0, ny].
    t0, t1 = 0.0, 1.0
    if abs(dx) < 1e-12:
        if ax < 0.0 or ax >= nx:
            return
    else:
        ta, tb = (0.0 - ax) / dx, (nx - ax) / dx
        if ta > tb:
            ta, tb = tb, ta
        t0, t1 = max(t0, ta), min(t1, tb)
    if abs(dy) < 1e-12:
        if ay < 0.0 or ay >= ny:
            return
    else:
        ta, tb = (0.0 - ay) / dy, (ny - ay) / dy
        if ta > tb:
            ta, tb = tb, ta
        t0, t1 = max(t0, ta), min(t1, tb)
    if t0 >= t1:
        return
    # Start in the cell containing a point just inside the clipped segment.
    ts = t0 + 1e-9 * (t1 - t0)
    i = int(np.floor(ax + ts * dx))
    j = int(np.floor(ay + ts * dy))
    if i < 0:
        i = 0
    elif i >= nx:
        i = nx - 1
    if j < 0:
        j = 0
    elif j >= ny:
        j = ny - 1
    inf = np.inf
    if dx > 0:
        step_i, tdx, tnx = 1, 1.0 / dx, (i + 1 - ax) / dx
    elif dx < 0:
        step_i, tdx, tnx = -1, -1.0 / dx, (i - ax) / dx
    else:
        step_i, tdx, tnx = 0, inf, inf
    if dy > 0:
        step_j, tdy, tny = 1, 1.0 / dy, (j + 1 - ay) / dy
    elif dy < 0:
        step_j, tdy, tny = -1, -1.0 / dy, (j - ay) / dy
    else:
        step_j, tdy, tny = 0, inf, inf
    # Walk the cells by their flat index with unsigned offsets (numba then skips its
    # negative-index wrap on every cell), checking only the axis that stepped.
    t = t0
    flat = bound.ravel()
    flat_free = free.ravel()
    k = np.uint64(i * ny + j)
    dk_i = np.uint64(abs(step_i) * ny)
    dk_j = np.uint64(1)
    while t < t1:
        t_exit = min(tnx, tny, t1)
        tm = 0.5 * (t + t_exit)
        z = cz + tm * dz
        if z < flat[k]:
            flat[k] = z
        if t_exit <= t_free and z < flat_free[k]:
            flat_free[k] = z
        if t_exit >= t1:
            break
        if tnx <= tny:
            i += step_i
            if i < 0 or i >= nx:
                break
            k = k + dk_i if step_i > 0 else k - dk_i
            tnx += tdx
        else:
            j += step_j
            if j < 0 or j >= ny:
                break
            k = k + dk_j if step_j > 0 else k - dk_j
            tny += tdy
        t = t_exit


@njit(cache=True)
def _update(bound, free, shorten, ox, oy, cell_m, cam, pts):
    for k in range(pts.shape[0]):
        px, py, pz = pts[k, 0], pts[k, 1], pts[k, 2]
        if np.isfinite(px) and np.isfinite(py) and np.isfinite(pz):
            t_free = -1.0
            if shorten >= 0.0:
                dxy = np.hypot(px - cam[0], py - cam[1])
                if dxy > 2.0 * shorten:
                    t_free = 1.0 - shorten / dxy
            _ray_bound(bound, free, t_free, ox, oy, cell_m, cam[0], cam[1], cam[2], px, py, pz)


def _check_grid(name: str, a: np.ndarray) -> None:
    if not (isinstance(a, np.ndarray) and a.dtype == np.float64 and a.ndim == 2
            and a.flags.c_contiguous and a.flags.writeable):
        raise ValueError(f"{name} must be a writeable C-contiguous 2-D float64 array")


def _inputs(points_world, cam_pos_world, cell_m):
    pts = np.ascontiguousarray(points_world, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points_world must be (N, 3), got shape {pts.shape}")
    cam = np.ascontiguousarray(cam_pos_world, dtype=np.float64).reshape(3)
    if not cell_m > 0:
        raise ValueError(f"cell_m must be > 0, got {cell_m}")
    return pts, cam


_NO_FREE = np.full((1, 1), np.inf)


def update_upper_bound(bound: np.ndarray, origin_xy, cell_m: float, cam_pos_world,
                       points_world: np.ndarray) -> None:
    """Lower `bound` (in place) to every sight line from cam_pos_world to each of points_world.

    bound: (nx, ny) float64 C-contiguous, +inf where unconstrained; origin_xy: world (x, y) of the
    centre of cell (0, 0); points_world: (N, 3) world-frame measured points (NaN rows skipped).
    """
    _check_grid("bound", bound)
    pts, cam = _inputs(points_world, cam_pos_world, cell_m)
    _update(bound, _NO_FREE, -1.0, float(origin_xy[0]), float(origin_xy[1]), float(cell_m), cam, pts)


def update_bound_and_free(bound: np.ndarray, free: np.ndarray, shorten_m: float, origin_xy,
                          cell_m: float, cam_pos_world, points_world: np.ndarray) -> None:
    """update_upper_bound, and in one walk along the same rays lower `free` (same shape) over
    the cells each sight line has left before it comes within shorten_m (horizontally) of its
    point (rays shorter than 2 shorten_m: none)."""
    _check_grid("bound", bound)
    _check_grid("free", free)
    if free.shape != bound.shape:
        raise ValueError(f"free {free.shape} and bound {bound.shape} differ in shape")
    if not shorten_m >= 0:
        raise ValueError(f"shorten_m must be >= 0, got {shorten_m}")
    pts, cam = _inputs(points_world, cam_pos_world, cell_m)
    _update(bound, free, float(shorten_m), float(origin_xy[0]), float(origin_xy[1]),
            float(cell_m), cam, pts)


def warmup() -> None:
    """Compile (or load from the numba cache) before any control loop starts."""
    b = np.full((4, 4), np.inf)
    update_upper_bound(b, (0.0, 0.0), 0.01, np.array([0.0, 0.0, 1.0]), np.array([[0.03, 0.02, 0.0]]))
    update_bound_and_free(b, b.copy(), 0.001, (0.0, 0.0), 0.01, np.array([0.0, 0.0, 1.0]),
                          np.array([[0.03, 0.02, 0.0]]))
