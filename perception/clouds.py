"""Point clouds from a depth image: a coarse uniform subsample for ICP and a fine cloud for the map.

The paper aligns a coarse mesh (uniformly sampled at low resolution) because ICP on it converges
in real time, but maps with a fine one, because the coarse model fills small gaps a foot can be
trapped in. Both come from the same depth image; points are camera-frame (OpenCV axes), float64,
C-contiguous, with the per-point depth variance from the stereo noise model.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from firmware_iface.camera import CameraIntrinsics


@dataclass(frozen=True)
class CloudParams:
    coarse_stride_px: int = 5        # 320x240 -> 64x48 = 3072 points before invalid pixels
    fine_stride_px: int = 1
    min_range_m: float = 0.08
    max_range_m: float = 0.8
    disparity_sigma_px: float = 0.25  # stereo matching noise, sets the depth variance model
    # a third cloud, every n-th pixel with its normal from the depth image (0: none): the next
    # frame is aligned to it before the map (frame to frame: no 5 mm cells between them)
    target_stride_px: int = 2
    target_normal_step_px: int = 2


@dataclass
class FrameClouds:
    """The two clouds of one frame, in the camera frame, with the camera mount."""

    t_s: float
    coarse: np.ndarray              # (Nc, 3)
    fine: np.ndarray                # (Nf, 3)
    fine_var_m2: np.ndarray         # (Nf,) depth variance of each fine point
    T_body_cam: np.ndarray
    seq: int = 0
    target: np.ndarray | None = None          # (Nt, 3) for frame-to-frame ICP ...
    target_normals: np.ndarray | None = None  # (Nt, 3) ... unit normals towards the camera
    # the left image, the depth image and the camera matrix, for visual odometry (None: the
    # frame has no image, e.g. ideal depth)
    left_grey: np.ndarray | None = None
    depth_m: np.ndarray | None = None
    K: np.ndarray | None = None
    matched: bool = False            # the depth is matched from a stereo pair (not a range image)


@nb.njit(cache=True)
def _backproject(depth, fx, fy, cx, cy, stride, zmin, zmax, var_k):
    h, w = depth.shape
    n = 0
    for v in range(0, h, stride):
        for u in range(0, w, stride):
            z = depth[v, u]
            if z >= zmin and z <= zmax:     # NaN fails both tests
                n += 1
    pts = np.empty((n, 3))
    var = np.empty(n)
    k = 0
    for v in range(0, h, stride):
        for u in range(0, w, stride):
            z = depth[v, u]
            if z >= zmin and z <= zmax:
                pts[k, 0] = (u - cx) * z / fx
                pts[k, 1] = (v - cy) * z / fy
                pts[k, 2] = z
                var[k] = var_k * z * z * z * z
                k += 1
    return pts, var


@nb.njit(cache=True)
def _unit_normal(ax, ay, az, bx, by, bz, px, py, pz):
    """The unit normal a x b, turned towards the camera at the origin from the point p; NaNs
    when a and b are parallel."""
    nx = ay * bz - az * by
    ny = az * bx - ax * bz
    nz = ax * by - ay * bx
    s = math.sqrt(nx * nx + ny * ny + nz * nz)
    if s == 0.0:
        return np.nan, np.nan, np.nan
    if nx * px + ny * py + nz * pz > 0:
        s = -s
    return nx / s, ny / s, nz / s


@nb.njit(cache=True)
def _backproject_normals(depth, fx, fy, cx, cy, stride, step, zmin, zmax):
    """Points on a `stride` pixel grid with unit normals from the points `step` pixels to
    either side (cross product of the two central differences, towards the camera); pixels
    whose four neighbours are not all valid are left out."""
    h, w = depth.shape
    n = 0
    for v in range(step, h - step, stride):
        for u in range(step, w - step, stride):
            n += 1
    pts = np.empty((n, 3))
    nrm = np.empty((n, 3))
    k = 0
    for v in range(step, h - step, stride):
        for u in range(step, w - step, stride):
            z = depth[v, u]
            zl, zr, zu, zd = depth[v, u - step], depth[v, u + step], depth[v - step, u], depth[v + step, u]
            if not (z >= zmin and z <= zmax and zl >= zmin and zl <= zmax and zr >= zmin
                    and zr <= zmax and zu >= zmin and zu <= zmax and zd >= zmin and zd <= zmax):
                continue
            ax = (u + step - cx) * zr / fx - (u - step - cx) * zl / fx
            ay = (v - cy) * zr / fy - (v - cy) * zl / fy
            az = zr - zl
            bx = (u - cx) * zd / fx - (u - cx) * zu / fx
            by = (v + step - cy) * zd / fy - (v - step - cy) * zu / fy
            bz = zd - zu
            px = (u - cx) * z / fx
            py = (v - cy) * z / fy
            nx, ny, nz = _unit_normal(ax, ay, az, bx, by, bz, px, py, z)
            if nx != nx:                    # NaN: no normal
                continue
            pts[k, 0] = px
            pts[k, 1] = py
            pts[k, 2] = z
            nrm[k, 0] = nx
            nrm[k, 1] = ny
            nrm[k, 2] = nz
            k += 1
    return pts[:k].copy(), nrm[:k].copy()


def backproject_normals(depth_m: np.ndarray, intr: CameraIntrinsics, stride_px: int = 2,
                        step_px: int = 2, min_range_m: float = 0.0,
                        max_range_m: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points on a `stride_px` grid and their unit normals (towards the camera)
    from the depth `step_px` pixels to either side; pixels without all four are left out."""
    d = np.ascontiguousarray(depth_m, dtype=np.float32)
    if d.shape != (intr.height, intr.width):
        raise ValueError(f"depth image {d.shape} does not match intrinsics {intr.height}x{intr.width}")
    if stride_px < 1 or step_px < 1:
        raise ValueError(f"stride_px and step_px must be >= 1, got {stride_px}, {step_px}")
    return _backproject_normals(d, intr.fx, intr.fy, intr.cx, intr.cy, int(stride_px),
                                int(step_px), float(min_range_m), float(max_range_m))


def depth_variance_coeff(intr: CameraIntrinsics, baseline_m: float, disparity_sigma_px: float) -> float:
    """k such that var(z) = k z^4: z = f B / d, so sigma_z = z^2 sigma_d / (f B)."""
    return (disparity_sigma_px / (intr.fx * baseline_m)) ** 2


def backproject(depth_m: np.ndarray, intr: CameraIntrinsics, stride_px: int = 1,
                min_range_m: float = 0.0, max_range_m: float = np.inf,
                var_coeff: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points of the valid pixels on a `stride_px` grid, and their depth variance."""
    d = np.ascontiguousarray(depth_m, dtype=np.float32)
    if d.shape != (intr.height, intr.width):
        raise ValueError(f"depth image {d.shape} does not match intrinsics {intr.height}x{intr.width}")
    if stride_px < 1:
        raise ValueError(f"stride_px must be >= 1, got {stride_px}")
    return _backproject(d, intr.fx, intr.fy, intr.cx, intr.cy, int(stride_px), float(min_range_m),
                        float(max_range_m), float(var_coeff))


def clouds_from_depth(depth_m: np.ndarray, intr: CameraIntrinsics, baseline_m: float,
                      T_body_cam: np.ndarray, params: CloudParams = CloudParams(),
                      t_s: float = 0.0, seq: int = 0) -> FrameClouds:
    k = depth_variance_coeff(intr, baseline_m, params.disparity_sigma_px)
    coarse, _ = backproject(depth_m, intr, params.coarse_stride_px, params.min_range_m,
                            params.max_range_m)
    fine, var = backproject(depth_m, intr, params.fine_stride_px, params.min_range_m,
                            params.max_range_m, k)
    target = normals = None
    if params.target_stride_px > 0:
        target, normals = backproject_normals(depth_m, intr, params.target_stride_px,
                                              params.target_normal_step_px, params.min_range_m,
                                              params.max_range_m)
    return FrameClouds(t_s, coarse, fine, var, np.asarray(T_body_cam, dtype=np.float64), seq,
                       target, normals)


@nb.njit(cache=True)
def _organized_normals(P, valid, step):
    h, w = valid.shape
    N = np.full((h, w, 3), np.nan)
    for v in range(step, h - step):
        for u in range(step, w - step):
            if not (valid[v, u] and valid[v, u - step] and valid[v, u + step]
                    and valid[v - step, u] and valid[v + step, u]):
                continue
            ax = P[v, u + step, 0] - P[v, u - step, 0]
            ay = P[v, u + step, 1] - P[v, u - step, 1]
            az = P[v, u + step, 2] - P[v, u - step, 2]
            bx = P[v + step, u, 0] - P[v - step, u, 0]
            by = P[v + step, u, 1] - P[v - step, u, 1]
            bz = P[v + step, u, 2] - P[v - step, u, 2]
            N[v, u, 0], N[v, u, 1], N[v, u, 2] = _unit_normal(ax, ay, az, bx, by, bz, P[v, u, 0],
                                                              P[v, u, 1], P[v, u, 2])
    return N


def organized_normals(depth_m: np.ndarray, intr: CameraIntrinsics, step_px: int = 2) -> np.ndarray:
    """(H, W, 3) camera-frame unit normals of a depth image from central differences; NaN where
    a neighbour is missing. For ICP against another frame's cloud rather than the map."""
    d = np.asarray(depth_m, dtype=np.float64)
    v, u = np.mgrid[0:d.shape[0], 0:d.shape[1]]
    P = np.stack([(u - intr.cx) * d / intr.fx, (v - intr.cy) * d / intr.fy, d], axis=-1)
    return _organized_normals(np.ascontiguousarray(P), np.isfinite(d), int(step_px))


def warmup() -> None:
    intr = CameraIntrinsics(8, 6, 5.0, 5.0, 3.5, 2.5)
    d = np.full((6, 8), 0.5, np.float32)
    clouds_from_depth(d, intr, 0.06, np.eye(4))
    backproject_normals(d, intr, 1, 1)
    organized_normals(d, intr, 1)
