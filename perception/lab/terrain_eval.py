"""Evaluation helpers for terrain modelling (Table I, Fig. 7): metrics, paired t-test, the ideal
range sensor; the figure is drawn by runtime.lab.figures.fill_panels.

Pure functions on arrays; the `rockstep eval-terrain` command does the walking, I/O and reporting.
"""
from __future__ import annotations

import math

import cv2
import numpy as np
from numba import njit

from perception import fill_terrain as ft
from perception.costmap import RADII_M, cost_map
from perception.los_bound import update_upper_bound


def rmse(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> float:
    """Root mean squared error over mask (NaN if the mask is empty)."""
    m = mask & np.isfinite(truth)
    if not m.any():
        return float("nan")
    d = pred[m] - truth[m]
    return float(np.sqrt(np.mean(d * d)))


def _betacf(a: float, b: float, x: float) -> float:
    # Continued fraction of the incomplete beta function (modified Lentz).
    tiny = 1e-300
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 300):
        m2 = 2 * m
        aa = m * (b - m) * x / ((qam + m2) * (a + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        h *= d * c
        aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        de = d * c
        h *= de
        if abs(de - 1.0) < 1e-14:
            break
    return h


def _betainc(a: float, b: float, x: float) -> float:
    """Regularised incomplete beta I_x(a, b)."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    lbt = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log(1 - x)
    if x < (a + 1) / (a + b + 2):
        return math.exp(lbt) * _betacf(a, b, x) / a
    return 1.0 - math.exp(lbt) * _betacf(b, a, 1 - x) / b


def paired_t_test(a, b) -> tuple[float, float]:
    """Two-sided paired t-test of mean(a - b) = 0: (t, p). Runtime deps exclude scipy."""
    d = np.asarray(a, float) - np.asarray(b, float)
    n = d.size
    if n < 2:
        return float("nan"), float("nan")
    sd = d.std(ddof=1)
    if sd == 0:
        return (0.0, 1.0) if d.mean() == 0 else (math.copysign(math.inf, d.mean()), 0.0)
    t = d.mean() / (sd / math.sqrt(n))
    dof = n - 1
    p = _betainc(dof / 2.0, 0.5, dof / (dof + t * t))
    return float(t), float(p)


# -- the ideal range sensor ------------------------------------------------------------------------
@njit(cache=True)
def _bilinear(H, ox, oy, cell_m, x, y):
    fx = (x - ox) / cell_m
    fy = (y - oy) / cell_m
    nx, ny = H.shape
    if fx < 0.0 or fy < 0.0 or fx > nx - 1 or fy > ny - 1:
        return -np.inf
    i = min(int(fx), nx - 2)
    j = min(int(fy), ny - 2)
    a = fx - i
    b = fy - j
    return ((1 - a) * (1 - b) * H[i, j] + a * (1 - b) * H[i + 1, j]
            + (1 - a) * b * H[i, j + 1] + a * b * H[i + 1, j + 1])


@njit(cache=True)
def _raycast(H, ox, oy, cell_m, h_max, cam, dirs, t_min, t_max, step_m, out):
    for k in range(dirs.shape[0]):
        dx, dy, dz = dirs[k, 0], dirs[k, 1], dirs[k, 2]
        out[k, 0] = np.nan
        out[k, 1] = np.nan
        out[k, 2] = np.nan
        if dz >= 0.0:
            continue
        t = t_min[k]
        # Nothing to hit above the highest terrain: start where the ray comes down to it.
        if cam[2] > h_max:
            t = max(t, (cam[2] - h_max) / -dz)
        t_prev = t
        while t <= t_max[k]:
            x, y, z = cam[0] + t * dx, cam[1] + t * dy, cam[2] + t * dz
            if z <= _bilinear(H, ox, oy, cell_m, x, y):
                lo, hi = t_prev, t
                for _ in range(30):
                    mid = 0.5 * (lo + hi)
                    if cam[2] + mid * dz <= _bilinear(H, ox, oy, cell_m, cam[0] + mid * dx,
                                                     cam[1] + mid * dy):
                        hi = mid
                    else:
                        lo = mid
                out[k, 0] = cam[0] + hi * dx
                out[k, 1] = cam[1] + hi * dy
                out[k, 2] = cam[2] + hi * dz
                break
            t_prev = t
            t += step_m


def pixel_rays(intrinsics, stride: int = 1) -> np.ndarray:
    """Unit-depth ray directions (N, 3) in the camera frame (z = 1), every `stride` pixels."""
    K = intrinsics
    u, v = np.meshgrid(np.arange(0, K.width, stride), np.arange(0, K.height, stride))
    return np.column_stack([(u.ravel() - K.cx) / K.fx, (v.ravel() - K.cy) / K.fy,
                            np.ones(u.size)])


def range_scan(H, origin_xy, cell_m, T_world_cam, rays_cam, min_depth_m, max_depth_m) -> np.ndarray:
    """Ideal range sensor against a height field: world hit points (N, 3), NaN rows for no return
    within [min_depth_m, max_depth_m] of depth along the optical axis."""
    R, cam = T_world_cam[:3, :3], np.ascontiguousarray(T_world_cam[:3, 3], dtype=np.float64)
    length = np.linalg.norm(rays_cam, axis=1)
    dirs = np.ascontiguousarray((rays_cam / length[:, None]) @ R.T)
    # depth = t * (unit ray z component) = t / length for rays with camera z = 1
    t_min = min_depth_m * length
    t_max = max_depth_m * length
    out = np.empty((rays_cam.shape[0], 3))
    _raycast(np.ascontiguousarray(H, dtype=np.float64), float(origin_xy[0]), float(origin_xy[1]),
             float(cell_m), float(np.max(H)), cam, dirs, t_min, t_max, 0.5 * cell_m, out)
    return out


def crawl_camera_poses(H, origin_xy, cell_m, T_body_cam, *, x0_m, x1_m, y_m=0.0,
                       speed_m_s=0.04, frame_dt_s=0.5, body_height_m=0.14) -> list[np.ndarray]:
    """Camera poses of a level body on a straight crawl along x, one every frame_dt_s; the body
    rides body_height_m above the median terrain under its footprint (0.2 m x 0.1 m)."""
    step = speed_m_s * frame_dt_s
    xs = np.arange(x0_m, x1_m + 1e-9, step)
    nx, ny = H.shape
    poses = []
    for x in xs:
        i0 = int(np.clip(round((x - 0.1 - origin_xy[0]) / cell_m), 0, nx - 1))
        i1 = int(np.clip(round((x + 0.1 - origin_xy[0]) / cell_m), 0, nx - 1))
        j0 = int(np.clip(round((y_m - 0.05 - origin_xy[1]) / cell_m), 0, ny - 1))
        j1 = int(np.clip(round((y_m + 0.05 - origin_xy[1]) / cell_m), 0, ny - 1))
        z = float(np.median(H[i0:i1 + 1, j0:j1 + 1])) + body_height_m
        T_wb = np.eye(4)
        T_wb[:3, 3] = (x, y_m, z)
        poses.append(T_wb @ T_body_cam)
    return poses


def observe(H, origin_xy, cell_m, camera_poses, rays_cam, min_depth_m, max_depth_m):
    """What an ideal range sensor sees over the walk: (seen mask, upper bound), same shape as H.

    A cell is seen when a return lands in it; the bound comes from every sight line
    (perception.los_bound), raised to the true height at seen cells so it never contradicts them.
    """
    seen = np.zeros(H.shape, dtype=bool)
    bound = np.full(H.shape, np.inf)
    for T in camera_poses:
        pts = range_scan(H, origin_xy, cell_m, T, rays_cam, min_depth_m, max_depth_m)
        pts = pts[np.isfinite(pts[:, 0])]
        i = np.rint((pts[:, 0] - origin_xy[0]) / cell_m).astype(int)
        j = np.rint((pts[:, 1] - origin_xy[1]) / cell_m).astype(int)
        ok = (i >= 0) & (i < H.shape[0]) & (j >= 0) & (j < H.shape[1])
        seen[i[ok], j[ok]] = True
        update_upper_bound(bound, origin_xy, cell_m, T[:3, 3], pts)
    bound[seen] = np.maximum(bound[seen], H[seen])
    return seen, bound


def in_view(H, origin_xy, cell_m, camera_poses, intrinsics, min_depth_m, max_depth_m) -> np.ndarray:
    """Cells whose true surface point lies in the image and the depth range of some pose: the
    cells the sensor could have seen but for occlusion."""
    nx, ny = H.shape
    X, Y = np.meshgrid(origin_xy[0] + cell_m * np.arange(nx), origin_xy[1] + cell_m * np.arange(ny),
                       indexing="ij")
    P = np.stack([X.ravel(), Y.ravel(), np.asarray(H, float).ravel()], axis=1)
    K = intrinsics
    out = np.zeros(nx * ny, dtype=bool)
    for T in camera_poses:
        q = (P - T[:3, 3]) @ T[:3, :3]          # world to camera frame
        z = q[:, 2]
        ok = (z >= min_depth_m) & (z <= max_depth_m)
        u = K.fx * q[ok, 0] / z[ok] + K.cx
        v = K.fy * q[ok, 1] / z[ok] + K.cy
        inside = (u >= -0.5) & (u <= K.width - 0.5) & (v >= -0.5) & (v <= K.height - 0.5)
        idx = np.flatnonzero(ok)[inside]
        out[idx] = True
    return out.reshape(nx, ny)


# -- Table I metrics -------------------------------------------------------------------------------
def _dilate(mask: np.ndarray, k: int) -> np.ndarray:
    kernel = np.ones((2 * k + 1, 2 * k + 1), np.uint8)
    return cv2.dilate(mask.astype(np.uint8), kernel, borderType=cv2.BORDER_CONSTANT,
                      borderValue=0).astype(bool)


def evaluation_masks(seen: np.ndarray, viewed: np.ndarray, cell_m: float, radii_m=RADII_M):
    """Cells scored on one terrain.

    The region of interest is what came into the sensor's view (`in_view`) or was seen. Scored
    cells keep their whole largest feature neighbourhood inside it, so every cost compared
    depends only on seen or bounded cells. `occluded`: scored and unseen. `visible`: scored, seen,
    and with an unseen cell in the neighbourhood (elsewhere every method computes the true cost
    exactly). `visible_all`: every scored seen cell.
    """
    k = max(1, int(round(max(radii_m) / cell_m)))
    roi = seen | viewed
    scored = ~_dilate(~roi, k)
    missing = ~seen
    return {"occluded": scored & missing,
            "visible": scored & seen & _dilate(missing, k),
            "visible_all": scored & seen}


METHODS = ("fill_terrain", "ignore_missing", "constraints_as_heights", "unconstrained", "inpaint",
           "constant")


def crop_box(roi: np.ndarray, margin: int) -> tuple[slice, slice]:
    """The bounding box of roi grown by margin cells (clipped to the map)."""
    ii, jj = np.nonzero(roi)
    return (slice(max(0, ii.min() - margin), min(roi.shape[0], ii.max() + margin + 1)),
            slice(max(0, jj.min() - margin), min(roi.shape[1], jj.max() + margin + 1)))


def evaluate_terrain(truth, seen, viewed, bound, library, cell_m, *, fill_kwargs=None,
                     methods=METHODS, radii_m=RADII_M) -> tuple[dict, dict]:
    """Table I metrics of each method on one terrain, and the filled height maps (cropped).

    Returns ({method: {cost_visible, cost_occluded, height_occluded, cost_visible_all}},
    {"truth", "observed", "bound", "occluded", method...: arrays over the crop}). "constant" is the
    oracle optimal constant: per metric, the mean true value over the scored cells.
    """
    fill_kwargs = dict(fill_kwargs or {})
    k = max(1, int(round(max(radii_m) / cell_m)))
    box = crop_box(seen | viewed, k)
    T = np.asarray(truth, float)[box]
    S, V, U = seen[box], viewed[box], bound[box]
    obs = np.where(S, T, np.nan)
    masks = evaluation_masks(S, V, cell_m, radii_m)
    true_cost = cost_map(T, cell_m, radii_m=radii_m)
    fills = {"truth": T, "observed": obs, "bound": U, "occluded": masks["occluded"]}
    res = {}
    for m in methods:
        if m == "fill_terrain":
            Hf = ft.fill_terrain(obs, U, library, **fill_kwargs)
        elif m == "unconstrained":
            Hf = ft.fill_unconstrained(obs, library, **{a: b for a, b in fill_kwargs.items()
                                                        if a not in ("bound_tol_m", "clamp_to_bound")})
        elif m == "constraints_as_heights":
            Hf = ft.fill_constraints_as_heights(obs, U)
        elif m == "inpaint":
            Hf = ft.fill_inpaint(obs)
        else:
            Hf = None
        r = {}
        if m == "ignore_missing":
            c = cost_map(obs, cell_m, ignore_missing=True, radii_m=radii_m)
            r["cost_visible"] = rmse(c, true_cost, masks["visible"])
            r["cost_visible_all"] = rmse(c, true_cost, masks["visible_all"])
            r["cost_occluded"] = r["height_occluded"] = float("nan")
        elif m == "constant":
            for key, truth_map, mask in (("cost_visible", true_cost, masks["visible"]),
                                         ("cost_visible_all", true_cost, masks["visible_all"]),
                                         ("cost_occluded", true_cost, masks["occluded"]),
                                         ("height_occluded", T, masks["occluded"])):
                best = float(truth_map[mask].mean()) if mask.any() else 0.0
                r[key] = rmse(np.full(T.shape, best), truth_map, mask)
        else:
            c = cost_map(Hf, cell_m, radii_m=radii_m)
            r["cost_visible"] = rmse(c, true_cost, masks["visible"])
            r["cost_visible_all"] = rmse(c, true_cost, masks["visible_all"])
            r["cost_occluded"] = rmse(c, true_cost, masks["occluded"])
            r["height_occluded"] = rmse(Hf, T, masks["occluded"])
            fills[m] = Hf
        res[m] = r
    return res, fills
