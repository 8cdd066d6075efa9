"""Point-to-plane ICP and its nearest-neighbour index: recovery, degeneracy, numpy agreement, bad input."""
import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from perception import icp as icp_mod
from perception.icp import IcpParams, TargetCloud, icp_point_to_plane, pose_error, transform_points
from perception.nn_index import GridIndex


def rock_surface(seed, n_rocks=25, extent=0.7):
    """Smooth synthetic rock field z(x, y) with its analytic gradient."""
    rng = np.random.default_rng(seed)
    c = rng.uniform(0, extent, (n_rocks, 2))
    s = rng.uniform(0.03, 0.08, n_rocks)
    h = rng.uniform(0.01, 0.06, n_rocks)

    def f(x, y):
        z, gx, gy = np.zeros_like(x), np.zeros_like(x), np.zeros_like(x)
        for (cx, cy), si, hi in zip(c, s, h):
            e = hi * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * si * si))
            z += e
            gx -= e * (x - cx) / si ** 2
            gy -= e * (y - cy) / si ** 2
        return z, gx, gy
    return f


def scene(seed=1, n_target_side=141, n_source=3000):
    f = rock_surface(seed)
    g = np.arange(n_target_side) * 0.005
    X, Y = np.meshgrid(g, g, indexing="ij")
    Z, GX, GY = f(X, Y)
    tgt = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])
    nrm = np.column_stack([-GX.ravel(), -GY.ravel(), np.ones(X.size)])
    nrm /= np.linalg.norm(nrm, axis=1)[:, None]
    rng = np.random.default_rng(seed + 100)
    xy = rng.uniform(0.1, 0.6, (n_source, 2))
    src = np.column_stack([xy, f(xy[:, 0], xy[:, 1])[0]])
    return tgt, nrm, src


def rotation(axis, angle):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def offset(rng, centre, trans_m=0.02, rot_deg=3.0):
    T = np.eye(4)
    T[:3, :3] = rotation(rng.normal(size=3), math.radians(rot_deg))
    d = rng.normal(size=3)
    T[:3, 3] = trans_m * d / np.linalg.norm(d) + centre - T[:3, :3] @ centre
    return T


def test_recovers_known_transforms_on_synthetic_terrain():
    tgt, nrm, src_true = scene()
    tc = TargetCloud(tgt, nrm, 0.02)
    rng = np.random.default_rng(5)
    errs = []
    for _ in range(8):
        T = offset(rng, src_true.mean(axis=0))
        src = transform_points(np.linalg.inv(T), src_true)
        r = icp_point_to_plane(src, tc, init=np.eye(4))
        assert r.converged, r.reason
        et, er = pose_error(r.transform, T)
        errs.append((et, math.degrees(er)))
        assert r.rmse < 1e-4 and r.fitness > 0.99
    errs = np.array(errs)
    assert np.median(errs[:, 0]) < 0.3e-3 and np.median(errs[:, 1]) < 0.05
    assert errs[:, 0].max() < 1e-3


def test_same_answer_with_arrays_or_a_reused_index():
    tgt, nrm, src_true = scene(n_source=500)
    T = offset(np.random.default_rng(1), src_true.mean(axis=0), 0.01, 1.0)
    src = transform_points(np.linalg.inv(T), src_true)
    a = icp_point_to_plane(src, tgt, nrm, np.eye(4), index_cell_m=0.02)
    b = icp_point_to_plane(src, TargetCloud(tgt, nrm, 0.02), init=np.eye(4))
    np.testing.assert_allclose(a.transform, b.transform, atol=1e-12)


def _bare_plane(rng):
    """A 0.5 m square of flat target with up normals, and 2000 near-flat source points on it."""
    g = np.arange(100) * 0.005
    X, Y = np.meshgrid(g, g, indexing="ij")
    tgt = np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size)])
    nrm = np.tile([0.0, 0.0, 1.0], (X.size, 1))
    src = np.column_stack([rng.uniform(0.1, 0.4, (2000, 2)), 1e-4 * rng.standard_normal(2000)])
    return tgt, nrm, src


def test_bare_plane_does_not_diverge_and_is_flagged_degenerate():
    rng = np.random.default_rng(2)
    tgt, nrm, src = _bare_plane(rng)
    init = np.eye(4)
    init[:3, :3] = rotation([0.3, 1.0, 0.2], math.radians(2.0))
    init[:3, 3] = (0.01, -0.008, 0.012)
    r = icp_point_to_plane(src, tgt, nrm, init)
    assert r.degeneracy < 1e-3 and r.degenerate
    # observable: height, roll, pitch go to the plane; unobservable x, y, yaw stay at the guess
    moved = transform_points(r.transform, src)
    assert np.abs(moved[:, 2]).max() < 1e-3
    guess = transform_points(init, src)
    assert np.abs(moved[:, :2] - guess[:, :2]).max() < 2e-3
    assert r.cost <= r.initial_cost


def test_grid_index_is_exact_against_a_kd_tree():
    rng = np.random.default_rng(3)
    pts = rng.uniform(0, 0.3, (5000, 3)) * [1, 1, 0.2]
    q = rng.uniform(-0.05, 0.35, (2000, 3)) * [1, 1, 0.3]
    for cell in (0.005, 0.02, 0.07):
        idx = GridIndex(pts, cell)
        i, d = idx.query(q, 0.04)
        dk, ik = cKDTree(pts).query(q, distance_upper_bound=0.04)
        found = np.isfinite(dk)
        np.testing.assert_array_equal(i >= 0, found)
        np.testing.assert_allclose(d[found], dk[found], atol=1e-12)
        np.testing.assert_array_equal(i[found], ik[found])


def test_linearisation_matches_a_numpy_reference():
    tgt, nrm, src = scene(n_source=400)
    idx = GridIndex(tgt, 0.02, normals=nrm)
    T = offset(np.random.default_rng(4), src.mean(axis=0), 0.003, 0.5)
    centre, lever, kernel, max_dist = src.mean(axis=0), 0.12, 0.01, 0.05
    A, b = np.zeros((6, 6)), np.zeros(6)
    cost, matched, rss = icp_mod.linearize(src, T, idx.points, idx.normals, idx.start, idx.lo,
                                           idx.cell_m, *idx.dims, max_dist, np.inf, kernel,
                                           centre, lever, A, b, np.full(len(src), -1))
    # numpy: kd-tree association, Cauchy weights, J = [((p - c) x n) / lever, n]
    p = transform_points(T, src)
    d, j = cKDTree(tgt).query(p)
    ok = d <= max_dist
    n = nrm[j[ok]]
    r = np.einsum("ij,ij->i", p[ok] - tgt[j[ok]], n)
    w = 1.0 / (1.0 + (r / kernel) ** 2)
    J = np.hstack([np.cross(p[ok] - centre, n) / lever, n])
    np.testing.assert_allclose(A, (J * w[:, None]).T @ J, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(b, J.T @ (w * r), rtol=1e-9, atol=1e-15)
    assert matched == ok.sum()
    assert rss == pytest.approx(np.sum(r ** 2), rel=1e-9)
    ref_cost = 0.5 * kernel ** 2 * np.log1p((r / kernel) ** 2).sum()
    assert cost == pytest.approx(ref_cost, rel=1e-9)
    match = np.full(len(src), -1)
    icp_mod.linearize(src, T, idx.points, idx.normals, idx.start, idx.lo, idx.cell_m, *idx.dims,
                      max_dist, np.inf, kernel, centre, lever, A, b, match)
    assert icp_mod.pair_cost(src, T, idx.points, idx.normals, match, kernel) == pytest.approx(cost, rel=1e-12)


def test_small_linear_algebra_matches_numpy():
    rng = np.random.default_rng(6)
    for _ in range(20):
        M = rng.normal(size=(6, 6))
        A = M @ M.T + 1e-3 * np.eye(6)
        b = rng.normal(size=6)
        np.testing.assert_allclose(icp_mod.solve_spd6(A, b), np.linalg.solve(A, b), rtol=1e-7)
        w, V = icp_mod.eigh_sym(A)
        np.testing.assert_allclose(w, np.linalg.eigvalsh(A), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(A @ V, V * w, atol=1e-9)
    assert np.isnan(icp_mod.solve_spd6(-np.eye(6), np.ones(6))).all()


def test_bad_input_reports_failure_not_a_pose():
    tgt, nrm, src = scene(n_source=1000)
    tc = TargetCloud(tgt, nrm, 0.02)
    # non-finite rows are dropped, the rest still aligns
    dirty = src.copy()
    dirty[::7] = np.nan
    dirty[3] = np.inf
    r = icp_point_to_plane(dirty, tc)
    et, er = pose_error(r.transform, np.eye(4))
    assert r.converged and et < 1e-4 and math.degrees(er) < 0.01
    for bad in (np.empty((0, 3)), src[:5], np.full((100, 3), np.nan)):
        r = icp_point_to_plane(bad, tc)
        assert not r.converged and "too few" in r.reason
    assert not icp_point_to_plane(src, tgt[:3], nrm[:3]).converged
    # a wild guess (1 m away) finds no overlap
    wild = np.eye(4)
    wild[:3, 3] = (1.0, 0.5, 0.3)
    r = icp_point_to_plane(src, tc, init=wild)
    assert not r.converged
    assert not icp_point_to_plane(src, tc, init=np.full((4, 4), np.nan)).converged


def test_warmup_runs():
    icp_mod.warmup()


def test_guess_prior_holds_unconstrained_directions_and_yields_to_constrained_ones():
    prior = IcpParams(weak_ratio=0.0, prior_sigma_m=0.003, prior_sigma_rad=math.radians(0.3),
                      residual_sigma_m=0.003)
    # a bare plane: x, y and yaw have no data, so they stay exactly at the guess
    rng = np.random.default_rng(8)
    tgt, nrm, src = _bare_plane(rng)
    init = np.eye(4)
    init[:3, :3] = rotation([0.3, 1.0, 0.2], math.radians(0.5))
    init[:3, 3] = (0.004, -0.003, 0.006)
    r = icp_point_to_plane(src, tgt, nrm, init, prior)
    moved, guess = transform_points(r.transform, src), transform_points(init, src)
    assert np.abs(moved[:, 2]).max() < 1e-3                    # height, roll, pitch: the data
    assert np.abs(moved[:, :2] - guess[:, :2]).max() < 2e-4    # x, y, yaw: the guess
    # rock terrain constrains all six: a 3 mm / 0.3 deg guess error (the prior's own size) is
    # still removed to within a small fraction
    tgt, nrm, src_true = scene(n_source=2000)
    tc = TargetCloud(tgt, nrm, 0.02)
    errs = []
    for k in range(5):
        T = offset(np.random.default_rng(20 + k), src_true.mean(axis=0), 0.003, 0.3)
        r = icp_point_to_plane(transform_points(np.linalg.inv(T), src_true), tc, init=np.eye(4),
                               params=prior)
        assert r.converged
        errs.append(pose_error(r.transform, T))
    errs = np.array(errs)
    assert errs[:, 0].max() < 0.3e-3 and math.degrees(errs[:, 1].max()) < 0.03


def test_tilt_prior_and_returned_information():
    from perception.odometry_calibration import data_share
    rng = np.random.default_rng(9)
    tgt, nrm, src = _bare_plane(rng)
    init = np.eye(4)
    init[:3, :3] = rotation([1.0, 0.4, 0.0], math.radians(0.5))
    init[:3, 3] = (0.0, 0.0, 0.004)
    base = dict(weak_ratio=0.0, prior_sigma_m=0.003, prior_sigma_rad=math.radians(0.3),
                residual_sigma_m=0.003)
    free = icp_point_to_plane(src, tgt, nrm, init, IcpParams(**base))
    held = icp_point_to_plane(src, tgt, nrm, init, IcpParams(**base, prior_tilt_sigma_rad=1e-7))
    assert free.converged and held.converged
    # the plane fixes height and tilt; a (near) certain tilt prior keeps the guess's tilt
    assert np.abs(transform_points(free.transform, src)[:, 2]).max() < 1e-3
    tilt_left = held.transform[:3, 2] @ init[:3, 2]
    assert math.degrees(math.acos(min(1.0, tilt_left))) < 0.01
    # the information is the points' normal matrix: symmetric, PSD, blind to x, y and yaw
    A = free.information
    assert A.shape == (6, 6) and np.allclose(A, A.T)
    ev = np.linalg.eigvalsh(A)
    assert ev[0] > -1e-9 * ev[-1] and ev[2] < 1e-9 * ev[-1] and ev[3] > 1e-3 * ev[-1]
    G_t, g_yaw = data_share(free)
    assert abs(G_t[0, 0]) < 1e-6 and abs(G_t[1, 1]) < 1e-6 and G_t[2, 2] > 0.999
    assert abs(g_yaw) < 1e-6
    # rock terrain constrains every direction: the shares are all close to 1
    tgt, nrm, src_true = scene(n_source=2000)
    T = offset(np.random.default_rng(30), src_true.mean(axis=0), 0.003, 0.3)
    r = icp_point_to_plane(transform_points(np.linalg.inv(T), src_true), tgt, nrm, np.eye(4),
                           IcpParams(**base))
    G_t, g_yaw = data_share(r)
    assert np.diag(G_t).min() > 0.95 and g_yaw > 0.95


def test_prior_matrix_matches_numpy():
    from perception.icp import prior_matrix
    rng = np.random.default_rng(11)
    for _ in range(5):
        info, d, lever = rng.uniform(0.1, 10, 6), rng.normal(0, 0.3, 3), rng.uniform(0.05, 0.3)
        Sd = np.array([[0, -d[2], d[1]], [d[2], 0, -d[0]], [-d[1], d[0], 0]])
        J = np.eye(6)
        J[3:, :3] = -Sd / lever
        np.testing.assert_allclose(prior_matrix(info, d, lever), J.T @ np.diag(info) @ J,
                                   rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(prior_matrix(np.arange(1.0, 7.0), np.zeros(3), 0.1),
                               np.diag(np.arange(1.0, 7.0)))


def test_the_prior_holds_the_guessed_body_not_the_clouds_centroid():
    # a body 0.35 m behind and 0.14 m above the flat patch it looks at, its guessed pitch 0.3 deg
    # off (the IMU's), its position right: the plane corrects the pitch, and the prior decides
    # what stays put along the unobservable x
    rng = np.random.default_rng(12)
    tgt, nrm, src = _bare_plane(rng)
    body = np.array([-0.1, 0.25, 0.14])
    R = rotation([0.0, 1.0, 0.0], math.radians(0.3))
    init = np.eye(4)
    init[:3, :3] = R
    init[:3, 3] = body - R @ body                          # the tilt is about the body
    moved_body = {}
    # the weak-direction cut is off under a prior (it would undo the body's hold)
    for name, centre, weak in (("centroid", None, 0.0), ("body", body, 0.0), ("body weak", body, 1e-3)):
        params = IcpParams(weak_ratio=weak, prior_sigma_m=0.003, prior_sigma_rad=math.radians(0.3),
                           residual_sigma_m=0.003)
        r = icp_point_to_plane(src, tgt, nrm, init, params, prior_centre=centre)
        tilt_deg = math.degrees(math.acos(min(1.0, r.transform[2, 2])))
        assert r.converged and tilt_deg < 0.02, tilt_deg             # the pitch is corrected
        # the corrected pose's body against the guess's (both start at the guessed body)
        moved_body[name] = np.linalg.norm((r.transform @ np.linalg.inv(init))[:3] @ np.r_[body, 1] - body)
        assert r.prior_information.shape == (6, 6)
    assert moved_body["body"] < 1e-4 and moved_body["body weak"] < 1e-4, moved_body
    assert moved_body["centroid"] > 5e-4, moved_body      # 0.3 deg times the body's 0.14 m height
    # the data's share is the body's: on the plane its height is fixed, x, y and heading are not
    from perception.odometry_calibration import data_share
    G_t, g_yaw = data_share(r)
    assert abs(G_t[0, 0]) < 1e-3 and abs(G_t[1, 1]) < 1e-3 and G_t[2, 2] > 0.99 and abs(g_yaw) < 1e-3
    # ... and it is the share of the prior and points expressed on the body: I - (A_b + D)^-1 D
    J = r.body_jacobian()
    Ji = np.linalg.inv(J)
    A_b, D = Ji.T @ r.information @ Ji, Ji.T @ r.prior_information @ Ji
    assert np.allclose(D, np.diag(np.diag(D)), atol=1e-9 * np.abs(D).max())
    G_b = np.eye(6) - np.linalg.solve(A_b + D, D)
    np.testing.assert_allclose(G_t, G_b[3:, 3:], atol=1e-9)
