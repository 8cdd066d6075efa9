"""Coarse and fine clouds from a depth image, their variance model, organised normals."""
import math

import numpy as np
import pytest

from firmware_iface.camera import CameraIntrinsics
from perception.clouds import (CloudParams, backproject, backproject_normals, clouds_from_depth,
                               depth_variance_coeff, organized_normals)

INTR = CameraIntrinsics.from_fov(64, 48, math.radians(60))


def test_backprojection_matches_numpy_and_skips_invalid():
    rng = np.random.default_rng(0)
    d = rng.uniform(0.2, 1.0, (48, 64)).astype(np.float32)
    d[5, 7] = np.nan
    d[10, 10] = 5.0
    pts, var = backproject(d, INTR, 1, 0.1, 2.0, var_coeff=2.0)
    v, u = np.mgrid[0:48, 0:64]
    ok = np.isfinite(d) & (d >= 0.1) & (d <= 2.0)
    z = d[ok].astype(float)
    ref = np.column_stack([(u[ok] - INTR.cx) * z / INTR.fx, (v[ok] - INTR.cy) * z / INTR.fy, z])
    np.testing.assert_allclose(pts, ref, rtol=1e-12)
    np.testing.assert_allclose(var, 2.0 * z ** 4, rtol=1e-12)
    assert pts.flags.c_contiguous and pts.dtype == np.float64


def test_coarse_is_a_uniform_subsample_of_the_fine_cloud():
    d = np.full((48, 64), 0.5, np.float32)
    c = clouds_from_depth(d, INTR, 0.06, np.eye(4), CloudParams(coarse_stride_px=4))
    assert c.fine.shape == (48 * 64, 3) and c.coarse.shape == (12 * 16, 3)
    fine = {tuple(p) for p in np.round(c.fine, 12)}
    assert all(tuple(p) in fine for p in np.round(c.coarse, 12))
    # sigma_z = z^2 sigma_d / (f B)
    k = depth_variance_coeff(INTR, 0.06, 0.25)
    assert np.sqrt(c.fine_var_m2[0]) == pytest.approx(0.25 * 0.25 / (INTR.fx * 0.06))
    assert k == pytest.approx((0.25 / (INTR.fx * 0.06)) ** 2)


def test_organized_normals_of_a_tilted_plane():
    # plane n . X = 0.5 with n tilted 20 deg about the camera x axis, facing the camera
    a = math.radians(20)
    n = np.array([0.0, math.sin(a), -math.cos(a)])
    v, u = np.mgrid[0:48, 0:64]
    rays = np.stack([(u - INTR.cx) / INTR.fx, (v - INTR.cy) / INTR.fy, np.ones((48, 64))], -1)
    depth = (-0.5 / (rays @ n)).astype(np.float32)
    N = organized_normals(depth, INTR, 2)
    ok = np.isfinite(N[..., 0])
    assert ok.sum() > 0.8 * (44 * 60)
    np.testing.assert_allclose(N[ok], np.broadcast_to(n, N[ok].shape), atol=1e-4)


def _normals_numpy(d, intr, stride, step, zmin, zmax):
    v, u = np.mgrid[0:d.shape[0], 0:d.shape[1]]
    z = d.astype(float)
    P = np.stack([(u - intr.cx) * z / intr.fx, (v - intr.cy) * z / intr.fy, z], -1)
    ok = np.isfinite(z) & (z >= zmin) & (z <= zmax)
    pts, nrm = [], []
    for vv in range(step, d.shape[0] - step, stride):
        for uu in range(step, d.shape[1] - step, stride):
            if not (ok[vv, uu] and ok[vv, uu - step] and ok[vv, uu + step] and ok[vv - step, uu]
                    and ok[vv + step, uu]):
                continue
            n = np.cross(P[vv, uu + step] - P[vv, uu - step], P[vv + step, uu] - P[vv - step, uu])
            n /= np.linalg.norm(n)
            if n @ P[vv, uu] > 0:
                n = -n
            pts.append(P[vv, uu])
            nrm.append(n)
    return np.array(pts), np.array(nrm)


def test_target_cloud_normals_match_numpy_and_a_tilted_plane():
    rng = np.random.default_rng(3)
    d = (0.5 + 0.05 * np.sin(np.arange(64) / 5.0)[None, :] * np.cos(np.arange(48) / 7.0)[:, None]
         + rng.normal(0, 1e-3, (48, 64))).astype(np.float32)
    d[20, 30] = np.nan
    d[5:8, 40:45] = 3.0                       # out of range
    pts, nrm = backproject_normals(d, INTR, 2, 2, 0.1, 2.0)
    ref_p, ref_n = _normals_numpy(d, INTR, 2, 2, 0.1, 2.0)
    assert len(pts) == len(ref_p) > 500
    np.testing.assert_allclose(pts, ref_p, rtol=1e-6)
    np.testing.assert_allclose(nrm, ref_n, atol=1e-6)
    a = math.radians(20)
    n = np.array([0.0, math.sin(a), -math.cos(a)])
    v, u = np.mgrid[0:48, 0:64]
    rays = np.stack([(u - INTR.cx) / INTR.fx, (v - INTR.cy) / INTR.fy, np.ones((48, 64))], -1)
    plane = (-0.5 / (rays @ n)).astype(np.float32)
    pts, nrm = backproject_normals(plane, INTR, 1, 2)
    assert len(pts) == 44 * 60
    np.testing.assert_allclose(nrm, np.broadcast_to(n, nrm.shape), atol=1e-4)
    c = clouds_from_depth(plane, INTR, 0.06, np.eye(4), CloudParams(target_stride_px=3))
    assert c.target.shape == c.target_normals.shape and len(c.target) == len(range(2, 46, 3)) * len(range(2, 62, 3))
    assert clouds_from_depth(plane, INTR, 0.06, np.eye(4), CloudParams(target_stride_px=0)).target is None


def test_bad_shapes_are_errors():
    with pytest.raises(ValueError, match="does not match"):
        backproject(np.zeros((10, 10)), INTR)
    with pytest.raises(ValueError, match="stride"):
        backproject(np.zeros((48, 64)), INTR, 0)
