import numpy as np
import pytest

from firmware_iface.camera import CameraIntrinsics
from perception.lab import terrain_eval as te


def test_paired_t_test_matches_scipy():
    stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(0)
    a = rng.normal(0.1, 0.02, 10)
    b = a + rng.normal(0.01, 0.01, 10)
    t, p = te.paired_t_test(a, b)
    ref = stats.ttest_rel(a, b)
    assert t == pytest.approx(ref.statistic, rel=1e-9)
    assert p == pytest.approx(ref.pvalue, rel=1e-7)


def _camera_down(height_m, pitch_deg):
    a = np.radians(pitch_deg)
    z = np.array([np.cos(a), 0.0, -np.sin(a)])
    x = np.array([0.0, -1.0, 0.0])
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    T[:3, 3] = (0.0, 0.0, height_m)
    return T


def test_range_scan_hits_a_flat_floor_where_geometry_says():
    H = np.zeros((120, 80))
    origin = (-0.1, -0.2)
    T = _camera_down(0.2, 45.0)
    K = CameraIntrinsics.from_fov(16, 12, np.radians(60))
    rays = te.pixel_rays(K)
    pts = te.range_scan(H, origin, 0.005, T, rays, 0.05, 2.0)
    ok = np.isfinite(pts[:, 0])
    assert ok.mean() > 0.9
    np.testing.assert_allclose(pts[ok, 2], 0.0, atol=1e-6)
    # every hit is where its ray meets the plane z = 0
    d = rays[ok] @ T[:3, :3].T
    t = -0.2 / d[:, 2]
    np.testing.assert_allclose(pts[ok, :2], T[:2, 3] + t[:, None] * d[:, :2], atol=1e-6)


def test_observe_shadow_behind_a_block_is_unseen_and_bounded():
    cell = 0.005
    H = np.zeros((120, 40))
    origin = (0.0, -0.1)
    H[30:40, :] = 0.05                       # a 5 cm block across x = 0.15 .. 0.2 m
    T = _camera_down(0.2, 40.0)
    K = CameraIntrinsics.from_fov(160, 120, np.radians(50))
    seen, bound = te.observe(H, origin, cell, [T], te.pixel_rays(K), 0.05, 2.0)
    shadow = ~seen[40:60, 15:25]
    assert shadow[:5].all()                   # just behind the block is occluded ...
    assert np.isfinite(bound[41:45, 15:25]).all()
    assert (bound[41:45, 15:25] < 0.05).all() and (bound[41:45, 15:25] > 0.0).all()
    assert seen[80:100, 15:25].any()          # ... and the floor further on is seen again
    viewed = te.in_view(H, origin, cell, [T], K, 0.05, 2.0)
    masks = te.evaluation_masks(seen, viewed, cell, radii_m=(0.01,))
    assert masks["occluded"][40:45, 15:25].all()
    assert not (masks["visible"] & ~seen).any()
