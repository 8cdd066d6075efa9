"""Height-map fusion: numpy agreement, variance and gating, the ICP target, per-frame localisation
with the jump gate, and the line-of-sight bound from real camera rays."""
import dataclasses
import math

import numpy as np
import pytest

from firmware_iface.camera import CameraIntrinsics
from perception.clouds import FrameClouds, clouds_from_depth
from perception.heightmap import (EV_AGREED, EV_GATED, EV_STARTED, FusionParams, HeightMap,
                                  MapperParams, TerrainMapper, warmup)
from perception.icp import pose_error, transform_points


def reference_fuse(H, W, count, conflict, vbest, pts, var, origin, cell, p):
    """Plain numpy: per-cell frame mean (inverse-variance), then a gated Kalman update whose
    weight is capped at var_cap_ratio / (best frame variance); a cell with more conflicts in a
    row than agreeing frames, or gated by a frame override_var_ratio times more precise than
    its best, restarts from the new measurement. Also returns each cell's event."""
    H, W, count, conflict, vbest = H.copy(), W.copy(), count.copy(), conflict.copy(), vbest.copy()
    event = np.zeros(H.shape, np.int8)
    i = np.floor((pts[:, 0] - origin[0]) / cell + 0.5).astype(int)
    j = np.floor((pts[:, 1] - origin[1]) / cell + 0.5).astype(int)
    ok = (i >= 0) & (i < H.shape[0]) & (j >= 0) & (j < H.shape[1])
    for (a, b) in set(zip(i[ok], j[ok])):
        sel = ok & (i == a) & (j == b)
        w = 1.0 / np.maximum(var[sel], p.min_var_m2)
        z_f = np.sum(w * pts[sel, 2]) / w.sum()
        v_f = max(sel.sum() / w.sum(), p.min_var_m2)
        if count[a, b] == 0:
            H[a, b], W[a, b], count[a, b], vbest[a, b] = z_f, 1 / v_f, 1, v_f
            event[a, b] = EV_STARTED
            continue
        dz = z_f - H[a, b]
        if count[a, b] >= p.gate_min_count and abs(dz) > p.gate_floor_m and \
                dz * dz > p.gate_sigma ** 2 * (1 / W[a, b] + v_f):
            conflict[a, b] += 1
            event[a, b] = EV_GATED
            if conflict[a, b] > count[a, b] or (p.override_var_ratio > 0
                                                and v_f * p.override_var_ratio < vbest[a, b]):
                H[a, b], W[a, b], count[a, b], conflict[a, b], vbest[a, b] = z_f, 1 / v_f, 1, 0, v_f
                event[a, b] = EV_STARTED
            continue
        conflict[a, b] = 0
        H[a, b] = (W[a, b] * H[a, b] + z_f / v_f) / (W[a, b] + 1 / v_f)
        W[a, b] += 1 / v_f
        vbest[a, b] = min(vbest[a, b], v_f)
        if p.var_cap_ratio > 0:
            W[a, b] = min(W[a, b], p.var_cap_ratio / vbest[a, b])
        count[a, b] += 1
        event[a, b] = EV_AGREED
    return H, W, count, conflict, vbest, event


def test_fusion_matches_numpy_reference_over_frames():
    rng = np.random.default_rng(0)
    m = HeightMap((12, 10), (0.0, -0.02), 0.01)
    p = FusionParams(gate_floor_m=0.003)
    ref = (m.heights.copy(), m.weight.copy(), m.count.copy(), m.conflict.copy(), m.best_var.copy())
    seen = {EV_STARTED: 0, EV_AGREED: 0, EV_GATED: 0}
    plain = HeightMap((12, 10), (0.0, -0.02), 0.01)       # the same without the override
    for k in range(8):
        pts = np.column_stack([rng.uniform(-0.01, 0.12, 400), rng.uniform(-0.03, 0.08, 400),
                               0.02 + 0.002 * rng.standard_normal(400)])
        if k >= 3:
            pts[:40 * (k - 2), 2] += 0.05         # outliers the gate must reject, then a change
        var = rng.uniform(1e-7, 4e-6, 400)
        if k == 6:
            var[:100] = 1e-10                     # a precise frame: its gated cells override
        m.fuse(pts, var, p)
        plain.fuse(pts, var, dataclasses.replace(p, override_var_ratio=0))
        ref = reference_fuse(*ref[:5], pts, var, m.origin_xy, m.cell_m, p)
        np.testing.assert_array_equal(m._event, ref[5])
        for e in seen:
            seen[e] += int(np.count_nonzero(ref[5] == e))
    np.testing.assert_allclose(m.heights, ref[0], rtol=1e-12, equal_nan=True)
    np.testing.assert_allclose(m.weight, ref[1], rtol=1e-12)
    np.testing.assert_array_equal(m.count, ref[2])
    np.testing.assert_array_equal(m.conflict, ref[3])
    np.testing.assert_allclose(m.best_var, ref[4], rtol=1e-12)
    assert m.conflict.max() >= 1 and min(seen.values()) > 0
    # the precise frame replaced cells the plain map gated it out of
    assert np.count_nonzero(np.abs(m.heights - plain.heights) > 0.01) >= 5


def test_a_first_mismatch_is_replaced_by_consistent_frames():
    m = HeightMap((1, 1), (0.0, 0.0), 0.01)
    m.fuse(np.array([[0.0, 0.0, 0.30]]), 1e-6)          # a stereo mismatch arrives first
    m.fuse(np.array([[0.0, 0.0, 0.30]]), 1e-6)
    for _ in range(3):
        m.fuse(np.array([[0.0, 0.0, 0.02]]), 1e-6)
    assert m.heights[0, 0] == pytest.approx(0.02) and m.count[0, 0] == 1


def test_variance_shrinks_with_frames_and_outliers_are_gated():
    m = HeightMap((3, 3), (0.0, 0.0), 0.01)
    pt = np.array([[0.0, 0.0, 0.10]])
    m.fuse(pt, 1e-6)
    assert m.known_cells == 0 and np.isnan(m.estimate()[0, 0])   # one frame does not confirm
    m.heights[:], m.weight[:], m.count[:] = np.nan, 0.0, 0
    for _ in range(4):
        m.fuse(pt, 1e-6)
    assert m.variance[0, 0] == pytest.approx(0.25e-6)
    f, g = m.fuse(np.array([[0.0, 0.0, 0.2]]), 1e-6)
    assert (f, g) == (0, 1) and m.heights[0, 0] == pytest.approx(0.10)
    assert np.isnan(m.heights[1, 1]) and np.isinf(m.variance[1, 1])


def test_heights_are_moved_to_the_cell_centres():
    """Points covering only the uphill corner of each cell of a 0.4-slope plane: the raw cell mean
    is off by slope x offset; the estimate is the plane at the centre."""
    m = HeightMap((20, 20), (0.0, 0.0), 0.01)
    rng = np.random.default_rng(2)
    i, j = np.meshgrid(np.arange(20), np.arange(20), indexing="ij")
    xy = np.column_stack([(i.ravel() + rng.uniform(0.1, 0.5, (5, 400))).ravel() * 0.01,
                          (j.ravel() + rng.uniform(-0.5, 0.0, (5, 400))).ravel() * 0.01])
    z = 0.4 * xy[:, 0] - 0.2 * xy[:, 1]
    for _ in range(3):
        m.fuse(np.column_stack([xy, z]), 1e-6)
    truth = 0.4 * i * 0.01 - 0.2 * j * 0.01
    inner = (slice(1, -1), slice(1, -1))
    assert np.abs(m.heights[inner] - truth[inner]).max() > 5e-4
    np.testing.assert_allclose(m.estimate()[inner], truth[inner], atol=2.5e-4)


def test_map_target_normals_follow_the_slope():
    m = HeightMap((30, 20), (0.0, 0.0), 0.005)
    xs = np.arange(30) * 0.005
    m.heights[:] = 0.3 * xs[:, None]                 # slope 0.3 along x
    m.count[:] = 3
    m.heights[10, 10] = np.nan
    m.count[10, 10] = 0
    pts, nrm = m.target()
    n = np.array([-0.3, 0.0, 1.0]) / math.hypot(0.3, 1.0)
    np.testing.assert_allclose(nrm, np.broadcast_to(n, nrm.shape), atol=1e-9)
    # the unknown cell and the borders (no 4 known neighbours) are left out
    assert len(pts) == 28 * 18 - 5
    pts_w, _ = m.target((0.02, 0.05), (0.0, 0.03))
    assert pts_w[:, 0].min() >= 0.02 - 1e-9 and pts_w[:, 0].max() <= 0.05 + 1e-9


def rock_grid(nx=160, ny=120, cell=0.005, seed=3):
    rng = np.random.default_rng(seed)
    x = np.arange(nx) * cell
    y = np.arange(ny) * cell
    X, Y = np.meshgrid(x, y, indexing="ij")
    H = np.zeros_like(X)
    for _ in range(25):
        cx, cy, s, h = rng.uniform(0, nx * cell), rng.uniform(0, ny * cell), rng.uniform(0.02, 0.05), rng.uniform(0.01, 0.04)
        H += h * np.exp(-((X - cx) ** 2 + (Y - cy) ** 2) / (2 * s * s))
    return X, Y, H


def clouds_of(X, Y, H, T_world_cam, rng, n_coarse=3000):
    """World surface samples expressed in a camera frame: a stand-in for a depth frame."""
    pts_w = np.column_stack([X.ravel(), Y.ravel(), H.ravel()])
    inv = np.linalg.inv(T_world_cam)
    fine = transform_points(inv, pts_w)
    coarse = fine[rng.choice(len(fine), n_coarse, replace=False)]
    return FrameClouds(0.0, coarse, fine, np.full(len(fine), 1e-6), np.eye(4))


def test_integrate_corrects_the_guess_and_gates_jumps():
    X, Y, H = rock_grid()
    m = HeightMap(H.shape, (0.0, 0.0), 0.005)
    m.heights[:] = H
    m.weight[:] = 1e6
    m.count[:] = 3
    mapper = TerrainMapper(m, MapperParams(jump_gate_m=0.03))
    T_true = np.eye(4)
    T_true[:3, 3] = (0.3, 0.25, 0.25)
    rng = np.random.default_rng(1)
    inner = (X > 0.15) & (X < 0.65) & (Y > 0.1) & (Y < 0.5)
    frame = clouds_of(X[inner], Y[inner], H[inner], T_true, rng)
    guess = T_true.copy()
    guess[:3, 3] += (0.008, -0.006, 0.004)
    T_est, st = mapper.integrate(frame, guess)
    assert st.accepted and st.icp.converged
    assert np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]) < 5e-4
    far = T_true.copy()
    far[:3, 3] += (0.04, 0.0, 0.0)
    T_rej, st = mapper.integrate(frame, far)
    assert not st.accepted and mapper.rejected == 1
    np.testing.assert_array_equal(T_rej, far)


def test_first_frame_fuses_at_the_guess():
    X, Y, H = rock_grid(40, 30)
    m = HeightMap(H.shape, (0.0, 0.0), 0.005, min_count=1)
    # the stand-in cloud holds the points a real view would not see: no carving by their rays
    mapper = TerrainMapper(m, MapperParams(fusion=FusionParams(carve_tol_m=0)))
    T = np.eye(4)
    T[2, 3] = 0.3
    T_est, st = mapper.integrate(clouds_of(X, Y, H, T, np.random.default_rng(0), 300), T)
    assert st.accepted and "unaligned" in st.reason and mapper.unaligned == 1
    np.testing.assert_allclose(m.heights, H, atol=1e-9)


def test_bound_from_real_camera_rays_over_a_step():
    """A camera at x = 0, 0.3 m up, looks along +x at a floor with a 5 cm high, 5 cm deep block
    at x = 0.20 .. 0.25 m. Behind the block the floor is hidden; the bound there is the sight
    line grazing the block's back top edge, z = 0.3 - 0.25 x / 0.25."""
    cell = 0.005
    m = HeightMap((100, 10), (0.0, -0.0225), cell, min_count=1)
    intr = CameraIntrinsics(4, 400, 200.0, 200.0, 1.5, 199.5)    # a 90 deg vertical fan
    # camera looking straight down the x axis, pitched down 45 deg (OpenCV axes)
    a = math.radians(45)
    z_cam = np.array([math.cos(a), 0.0, -math.sin(a)])
    x_cam = np.array([0.0, -1.0, 0.0])
    T_wc = np.eye(4)
    T_wc[:3, :3] = np.stack([x_cam, np.cross(z_cam, x_cam), z_cam], axis=1)
    T_wc[:3, 3] = (0.0, 0.0, 0.3)
    # exact ray casting against floor + block for every pixel
    v, u = np.mgrid[0:400, 0:4]
    rays = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones((400, 4))], -1)
    dw = rays @ T_wc[:3, :3].T
    depth = np.full((400, 4), np.nan)
    t_floor = -0.3 / dw[..., 2]
    for idx in np.ndindex(400, 4):
        d = dw[idx]
        if d[2] >= 0:
            continue
        best = t_floor[idx]
        t_top = (0.05 - 0.3) / d[2]
        if 0.20 <= t_top * d[0] <= 0.25:
            best = min(best, t_top)
        if d[0] > 0:
            t_front = 0.20 / d[0]
            if 0 <= 0.3 + t_front * d[2] <= 0.05:
                best = min(best, t_front)
        depth[idx] = best                              # depth along the optical axis = t (rays have z = 1)
    c = clouds_from_depth(depth.astype(np.float32), intr, 0.06, np.eye(4))
    pts_w = transform_points(T_wc, c.fine)
    m.fuse(pts_w, c.fine_var_m2)
    m.update_bound(T_wc[:3, 3], pts_w)
    xs = m.origin_xy[0] + cell * np.arange(100)
    j = 4                                              # the row through y = -0.0025 m
    shadow_end = 0.25 * 0.3 / 0.25                     # where the grazing line meets the floor
    hidden = (xs > 0.255) & (xs < shadow_end - 0.01)
    assert np.isnan(m.heights[hidden, j]).all()
    expected = 0.3 - 0.25 * xs[hidden] / 0.25
    np.testing.assert_allclose(m.bound[hidden, j], expected, atol=2.5e-3)
    # seen floor in front of the block: the bound sits on it, never below the truth
    front = (xs > 0.10) & (xs < 0.19)
    assert (m.bound[front, j] >= -1e-6).all() and (m.bound[front, j] < 0.01).all()
    np.testing.assert_allclose(m.heights[front, j], 0.0, atol=1e-6)   # float32 depth


def test_export_shapes():
    m = HeightMap((5, 4), (0.0, 0.0), 0.01)
    m.heights[1, 2] = 0.02
    img = m.to_image()
    assert img.shape == (4, 5, 3) and img.dtype == np.uint8
    d = m.to_npz_dict()
    assert set(d) >= {"heights", "variance", "bound", "origin_xy", "cell_m"}
    warmup()


def test_seed_resumes_from_a_previous_map():
    from perception.heightmap import HeightMap
    m = HeightMap((20, 30), (0.0, 0.0), 0.01)
    H = np.full((20, 30), np.nan)
    H[5:15, 5:25] = 0.02
    U = np.full((20, 30), np.inf)
    U[15:, :] = 0.05
    m.seed(H, U)
    assert m.known_cells == 200
    np.testing.assert_array_equal(m.heights[5:15, 5:25], 0.02)
    assert np.isnan(m.heights[0, 0]) and (m.bound[15:] == 0.05).all() and np.isinf(m.bound[0]).all()
    with pytest.raises(ValueError, match="do not match"):
        m.seed(H[:10], U)


def test_plane_fit_normals_are_quieter_on_a_noisy_flat_map_and_keep_steps():
    rng = np.random.default_rng(4)
    m = HeightMap((60, 60), (0.0, 0.0), 0.005)
    m.heights[:] = 0.001 * rng.standard_normal((60, 60))     # a flat pad seen by stereo
    m.heights[40:, :] += 0.03                                  # and a 3 cm step at i = 40
    m.count[:] = 3
    _, n_cd = m.target()
    p, n_fit = m.target(normal_radius=2, fit_max_slope=0.3, fit_step_slope=0.6)
    flat = (p[:, 0] < 0.17) | (p[:, 0] > 0.22)
    tilt = lambda n: np.degrees(np.arccos(np.clip(n[:, 2], -1, 1)))
    assert np.median(tilt(n_fit[flat])) < 0.3 * np.median(tilt(n_cd[flat]))
    # cells on the upper level right at the step fit only their own level (a fit across the
    # 3 cm step would tilt them by tens of degrees)
    top_edge = (np.abs(p[:, 0] - 0.205) < 1e-6)
    assert top_edge.any() and np.median(tilt(n_fit[top_edge])) < 5.0


def test_second_frame_aligns_to_cells_seen_once():
    # only the first frame is in the map (every cell seen once): the second is still aligned
    X, Y, H = rock_grid()
    m = HeightMap(H.shape, (0.0, 0.0), 0.005)
    mapper = TerrainMapper(m)
    T0 = np.eye(4)
    T0[:3, 3] = (0.3, 0.25, 0.25)
    rng = np.random.default_rng(2)
    inner = (X > 0.1) & (X < 0.7) & (Y > 0.08) & (Y < 0.52)
    mapper.integrate(clouds_of(X[inner], Y[inner], H[inner], T0, rng), T0)
    assert m.count.max() == 1 and mapper.unaligned == 1
    T1 = T0.copy()
    T1[0, 3] += 0.02
    guess = T1.copy()
    guess[:3, 3] += (0.002, -0.0015, 0.0015)
    inner = (X > 0.15) & (X < 0.65) & (Y > 0.1) & (Y < 0.5)
    T_est, st = mapper.integrate(clouds_of(X[inner], Y[inner], H[inner], T1, rng), guess)
    assert st.accepted and st.icp is not None and st.icp.converged and mapper.unaligned == 1
    assert np.linalg.norm(T_est[:3, 3] - T1[:3, 3]) < 5e-4


def _boxes_frame(seed):
    """A map of boxes on wavy ground, and a frame from the true pose whose points include the
    box faces towards the camera (-x) and one side (-y): surfaces with no map cell under them."""
    rng = np.random.default_rng(seed)
    cell, nx, ny = 0.005, 120, 100
    X, Y = np.meshgrid(np.arange(nx) * cell, np.arange(ny) * cell, indexing="ij")
    H = 0.002 * np.sin(X * 40) * np.cos(Y * 30)
    boxes = []
    for _ in range(12):
        x0, y0 = rng.uniform(0.05, 0.5), rng.uniform(0.05, 0.4)
        w, d, h = rng.uniform(0.03, 0.07), rng.uniform(0.03, 0.07), rng.uniform(0.015, 0.04)
        inside = (X >= x0) & (X < x0 + w) & (Y >= y0) & (Y < y0 + d)
        H[inside] = np.maximum(H[inside], h + 0.03 * (X[inside] - x0))
        boxes.append((x0, y0, w, d, h))
    xy = rng.uniform([0.02, 0.02], [0.58, 0.48], (2500, 2))
    i = np.clip(np.round(xy[:, 0] / cell).astype(int), 0, nx - 1)
    j = np.clip(np.round(xy[:, 1] / cell).astype(int), 0, ny - 1)
    pts = [np.column_stack([xy, H[i, j]])]
    for x0, y0, w, d, h in boxes:
        z = rng.uniform(0.002, h, 40)
        pts.append(np.column_stack([np.full(40, x0 - 0.0005), rng.uniform(y0, y0 + d, 40), z]))
        pts.append(np.column_stack([rng.uniform(x0, x0 + w, 40), np.full(40, y0 - 0.0005), z]))
    T = np.eye(4)
    T[2, 3] = 0.3
    cam = transform_points(np.linalg.inv(T), np.vstack(pts))
    return H, FrameClouds(0.0, cam, cam, np.full(len(cam), 1e-6), np.eye(4)), T


def test_points_on_unmapped_walls_barely_move_the_frame():
    from dataclasses import replace
    shifts = {}
    for kernel_m in (0.005, MapperParams().icp.kernel_m):
        errs = []
        for seed in range(4):
            H, frame, T = _boxes_frame(seed)
            m = HeightMap(H.shape, (0.0, 0.0), 0.005)
            m.heights[:] = H
            m.weight[:] = 1e6
            m.count[:] = 3
            p = MapperParams()
            T_est, st = TerrainMapper(m, replace(p, icp=replace(p.icp, kernel_m=kernel_m))).integrate(frame, T)
            assert st.accepted
            errs.append(np.linalg.norm(T_est[:2, 3] - T[:2, 3]))
        shifts[kernel_m] = np.array(errs)
    # measured: 5 mm kernel 2.2-5.0 mm sideways, the default 1 mm 0.5-1.5 mm
    assert MapperParams().icp.kernel_m <= 0.001
    assert shifts[0.005].min() > 0.002
    assert shifts[MapperParams().icp.kernel_m].max() < 0.002
    assert np.all(shifts[MapperParams().icp.kernel_m] < 0.5 * shifts[0.005])


def test_align_leaves_the_map_and_one_step_measures_each_frame():
    from perception.lab.mapping import one_step_errors, run_one_step
    X, Y, H = rock_grid()
    m = HeightMap(H.shape, (0.0, 0.0), 0.005, min_count=1)
    mapper = TerrainMapper(m)
    rng = np.random.default_rng(4)
    poses = []
    for k in range(4):
        T = np.eye(4)
        T[:3, 3] = (0.25 + 0.02 * k, 0.25, 0.25)
        poses.append(T)
    poses = np.array(poses)
    inner = [(X > 0.1 + 0.02 * k) & (X < 0.6 + 0.02 * k) & (Y > 0.08) & (Y < 0.52) for k in range(4)]
    frames = [clouds_of(X[inner[k]], Y[inner[k]], H[inner[k]], poses[k], rng) for k in range(4)]
    mapper.integrate(frames[0], poses[0])
    before = (m.heights.copy(), m.count.copy())
    guess = poses[1].copy()
    guess[:3, 3] += (0.003, -0.002, 0.001)
    st = mapper.align(frames[1], guess)
    assert st.accepted and st.icp is not None and mapper.frames == 1
    np.testing.assert_array_equal(m.count, before[1])
    np.testing.assert_array_equal(m.heights, before[0])
    assert np.linalg.norm((st.correction @ guess)[:3, 3] - poses[1][:3, 3]) < 5e-4
    # one-step: frames from their true poses against the true-pose map are right to well under
    # a mm and a few hundredths of a degree on exact data
    run = run_one_step(poses, np.arange(4) * 0.5, lambda k, T: frames[k],
                       TerrainMapper(HeightMap(H.shape, (0.0, 0.0), 0.005, min_count=1)))
    e = one_step_errors(run)
    assert e["frames"] == 3
    assert e["xy_rms_m"] < 3e-4 and e["yaw_rms_deg"] < 0.03


def _with_target(frame, X, Y, H, T_world_cam, noise_m=0.0, rng=None):
    """The frame with a target cloud: its surface points and their normals (camera frame)."""
    gx, gy = np.gradient(H, X[:, 0], Y[0, :])
    n_w = np.column_stack([-gx.ravel(), -gy.ravel(), np.ones(H.size)])
    n_w /= np.linalg.norm(n_w, axis=1, keepdims=True)
    p_w = np.column_stack([X.ravel(), Y.ravel(), H.ravel()])
    if noise_m:
        p_w = p_w + np.column_stack([np.zeros((H.size, 2)), rng.normal(0, noise_m, H.size)])
    inv = np.linalg.inv(T_world_cam)
    frame.target = transform_points(inv, p_w)
    frame.target_normals = np.ascontiguousarray(n_w @ inv[:3, :3].T)
    return frame


def test_frame_to_frame_alignment_before_the_map():
    X, Y, H = rock_grid()
    rng = np.random.default_rng(4)
    poses = []
    for dx in (0.0, 0.02, 0.04):
        T = np.eye(4)
        T[:3, 3] = (0.3 + dx, 0.3, 0.3)
        poses.append(T)
    inner = [(X > 0.1 + dx) & (X < 0.55 + dx) & (Y > 0.1) & (Y < 0.5) for dx in (0.0, 0.02, 0.04)]

    def frame(k, noise_m=0.0):
        f = clouds_of(X[inner[k]], Y[inner[k]], H[inner[k]], poses[k], rng)
        Xi, Yi, Hi = (A[inner[k]].reshape(-1, inner[k].sum(axis=1).max()) for A in (X, Y, H))
        return _with_target(f, Xi, Yi, Hi, poses[k], noise_m, rng)

    yaw = math.radians(0.3)
    off = np.array([[math.cos(yaw), -math.sin(yaw), 0, 0.003], [math.sin(yaw), math.cos(yaw), 0, -0.002],
                    [0, 0, 1, 0.001], [0, 0, 0, 1.0]])
    mapper = TerrainMapper(HeightMap(H.shape, (0.0, 0.0), 0.005), MapperParams(f2f_frames=1))
    mapper.integrate(frame(0), poses[0])
    T1, st = mapper.integrate(frame(1), off @ poses[1])
    assert st.accepted and st.frame_icp is not None and st.frame_icp.converged
    t_err, r_err = pose_error(T1, poses[1])
    assert t_err < 3e-4 and math.degrees(r_err) < 0.02
    # past f2f_frames, the map alone aligns the frame
    T2, st = mapper.integrate(frame(2), off @ poses[2])
    assert st.accepted and st.frame_icp is None and st.icp.converged
    # a frame-to-frame fit noisier than f2f_max_residual_m (stereo) is not used
    mapper = TerrainMapper(HeightMap(H.shape, (0.0, 0.0), 0.005), MapperParams())
    mapper.integrate(frame(0, noise_m=0.001), poses[0])
    T1, st = mapper.integrate(frame(1, noise_m=0.001), off @ poses[1])
    assert st.accepted and st.frame_icp is None and st.icp is not None
    # depth matched from a stereo pair is not aligned frame to frame at all (its fits never pass
    # the residual test), unless f2f_stereo: the same precise frames, marked matched
    for f2f_stereo, aligned in ((False, False), (True, True)):
        mapper = TerrainMapper(HeightMap(H.shape, (0.0, 0.0), 0.005),
                               MapperParams(f2f_frames=1, f2f_stereo=f2f_stereo))
        assert mapper.wants_frame_target(matched=True) is f2f_stereo
        f0, f1 = frame(0), frame(1)
        f0.matched = f1.matched = True
        mapper.integrate(f0, poses[0])
        T1, st = mapper.integrate(f1, off @ poses[1])
        assert st.accepted and (st.frame_icp is not None) is aligned
        assert ("f2f_s" in st.timings_s) is aligned


def cam_at(deg, dist=0.4, cell=(0.0, 0.0, 0.02)):
    """A camera dist from the cell, its sight line deg above the horizontal (along -x)."""
    a = math.radians(deg)
    return np.array(cell) + dist * np.array([-math.cos(a), 0.0, math.sin(a)])


def test_a_single_view_outlier_never_becomes_firm():
    """A mismatch repeats from the same viewpoint; only a frame whose sight line to the cell is
    turned by confirm_angle_deg (8) from the first one's and agrees makes a cell firm, and a
    contradicting one does not confirm the outlier."""
    m = HeightMap((2, 1), (0.0, 0.0), 0.01)
    ground = np.array([[0.0, 0.0, 0.02], [0.01, 0.0, 0.02]])
    outlier = np.array([[0.0, 0.0, 0.09], [0.01, 0.0, 0.02]])   # cell 0 mismatched, 7 cm high
    for k in range(4):                        # nearly the same view, four frames 2 deg apart
        m.fuse(outlier, 1e-6, cam_pos_world=cam_at(30 + 2 * k))
    assert m.count[0, 0] == 4 and not m.firm.any()
    assert np.isnan(m.firm_heights()).all()
    m.fuse(ground, 1e-6, cam_pos_world=cam_at(40))             # a view 10 deg off disagrees
    assert not m.firm[0, 0] and m.firm[1, 0]
    assert np.isnan(m.firm_heights()[0, 0]) and m.firm_heights()[1, 0] == pytest.approx(0.02)
    # the outlier never becomes firm: outvoted by the second view's frames (the fifth, at 43
    # deg, replaces it), and its new estimate needs a view 8 deg off the one that replaced it
    for k in range(6):
        m.fuse(ground, 1e-6, cam_pos_world=cam_at(40 + k))
    assert m.heights[0, 0] == pytest.approx(0.02) and not m.firm[0, 0]
    np.testing.assert_allclose(m.first_cam[0, 0], cam_at(43))
    m.fuse(ground, 1e-6, cam_pos_world=cam_at(52))
    assert m.firm[0, 0] and m.firm_heights()[0, 0] == pytest.approx(0.02)


def test_a_cell_replaced_after_one_view_is_vouched_for_by_the_replacing_view():
    """A cell seen once (far, imprecise) is replaced by a precise mismatch from another
    viewpoint; a frame from next to the mismatch's viewpoint repeats it. That repetition is
    not a second view, however far it is from the cell's first (replaced) observation."""
    m = HeightMap((1, 1), (0.0, 0.0), 0.01)
    pt = lambda z: np.array([[0.0, 0.0, z]])
    m.fuse(pt(0.02), 0.01 ** 2, cam_pos_world=cam_at(20, 0.7))    # the right height, far
    m.fuse(pt(0.09), 0.001 ** 2, cam_pos_world=cam_at(45, 0.3))   # 100x more precise: replaces
    assert m.heights[0, 0] == pytest.approx(0.09) and m.count[0, 0] == 1
    np.testing.assert_allclose(m.first_cam[0, 0], cam_at(45, 0.3))
    m.fuse(pt(0.09), 0.001 ** 2, cam_pos_world=cam_at(47, 0.3))   # the same mismatch again
    assert m.count[0, 0] == 2 and not m.firm[0, 0]


def test_a_sight_line_below_a_cell_clears_it_once_two_views_prove_it():
    m = HeightMap((40, 1), (0.0, 0.0), 0.005)
    m.fuse(np.array([[0.10, 0.0, 0.09]]), 1e-6, cam_pos_world=np.array([0.0, 0.0, 0.3]))
    m.fuse(np.array([[0.10, 0.0, 0.09]]), 1e-6, cam_pos_world=np.array([0.07, 0.0, 0.3]))
    assert m.firm[20, 0]                                       # seen from 2 views, 9 cm high (wrongly)
    cam = np.array([0.0, 0.0, 0.3])
    # a ray to the ground 0.18 m ahead passes the cell at 0.3 - 0.28 * 0.1 / 0.18 = 0.14 m: no proof
    assert m.carve(cam, np.array([[0.18, 0.0, 0.02]])) == 0 and m.firm[20, 0]
    # one from lower down passes it at 0.057 m, 3.3 cm below the cell: proof from one view ...
    low = np.array([0.0, 0.0, 0.12])
    assert m.carve(low, np.array([[0.19, 0.0, 0.0]])) == 0 and m.firm[20, 0]
    # ... the same again from 1 cm further (its sight line turned 2 deg) is no second view ...
    assert m.carve(low + [0.01, 0, 0], np.array([[0.19, 0.0, 0.0]])) == 0
    # ... one from the other side (the ray passes it at 0.05 m) is: cleared
    other = np.array([0.30, 0.0, 0.10])
    assert m.carve(other, np.array([[0.05, 0.0, 0.0]])) == 1
    assert not m.firm[20, 0] and m.count[20, 0] == 0 and np.isnan(m.heights[20, 0])
    # the ray's own end is not carved: a wall's cell holds points above its foot
    m2 = HeightMap((40, 1), (0.0, 0.0), 0.005)
    m2.fuse(np.array([[0.10, 0.0, 0.06]]), 1e-6, cam_pos_world=low)
    assert m2.carve(low, np.array([[0.10, 0.0, 0.0]])) == 0 and m2.count[20, 0] == 1


def test_carving_is_per_frame_an_old_frame_ray_does_not_clear_a_later_estimate():
    """Each frame's sight lines prove only against the map as it is then: a ray of an early
    frame (that may itself end at a mismatch) that passed under a cell before it was seen does
    not clear the cell's later estimate, together with a later frame's ray that passes above it."""
    m = HeightMap((40, 1), (0.0, 0.0), 0.005)
    low = np.array([0.0, 0.0, 0.12])
    assert m.carve(low, np.array([[0.19, 0.0, 0.0]])) == 0     # nothing there yet
    for x in (0.0, 0.07):
        m.fuse(np.array([[0.10, 0.0, 0.09]]), 1e-6, cam_pos_world=np.array([x, 0.0, 0.3]))
    # a later ray from the other side passes 1 cm below the cell: within carve_tol_m, no proof
    assert m.carve(np.array([0.30, 0.0, 0.20]), np.array([[0.0, 0.0, 0.02]])) == 0
    assert m.firm[20, 0] and m.count[20, 0] == 2
    # the old map's running minimum would have cleared it with the first ray
    assert np.isnan(m.carve_cam[20, 0]).all()


def test_a_nearer_view_corrects_a_cell_many_far_views_agreed_on():
    """Twenty far frames (1.5 cm sigma) agree on a height 3 cm off; the first near frame (1 mm)
    passes the gate and outweighs them, where uncapped weights would gate it out; 8 cm off, it
    is gated but, over twice as precise as any frame before, replaces the cell."""
    pt = lambda z: np.array([[0.0, 0.0, z]])
    for off in (0.03, 0.08):
        capped, plain = (HeightMap((1, 1), (0.0, 0.0), 0.01) for _ in range(2))
        for m, p in ((capped, FusionParams()),
                     (plain, FusionParams(var_cap_ratio=0, override_var_ratio=0))):
            for _ in range(20):
                m.fuse(pt(0.02 + off), 0.015 ** 2, p)
            m.fuse(pt(0.02), 0.001 ** 2, p)
        assert capped.heights[0, 0] == pytest.approx(0.02, abs=0.001)
        assert plain.heights[0, 0] == pytest.approx(0.02 + off)
    # a frame less than twice as precise as the cell's best is gated, as before
    m = HeightMap((1, 1), (0.0, 0.0), 0.01)
    for _ in range(5):
        m.fuse(pt(0.02), 0.001 ** 2)
    assert m.fuse(pt(0.10), 0.0008 ** 2) == (0, 1) and m.heights[0, 0] == pytest.approx(0.02)
    # ... and one twice as precise replaces it, not firm until a second viewpoint agrees
    m.fuse(pt(0.10), 0.0007 ** 2, cam_pos_world=np.array([0.0, -0.3, 0.3]))
    assert m.heights[0, 0] == pytest.approx(0.10) and not m.firm[0, 0]
