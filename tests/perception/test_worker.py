"""The onboard pipeline's odometry learner: guesses from a calibrated dead reckoning."""
import math
from types import SimpleNamespace

import numpy as np
import pytest

from perception.icp import IcpResult
from perception.poses import pose
from perception.worker import OnboardPipeline


def _pipeline(learn: bool) -> OnboardPipeline:
    spec = SimpleNamespace(shape=(40, 40), origin_xy=(0.0, 0.0), cell_m=0.005)
    return OnboardPipeline(spec, fill=False, learn_odometry=learn)


def _fit():
    A = np.diag([1e5] * 6)
    return IcpResult(np.eye(4), 0.001, 5, True, 0.1, 1.0, 0.0, 0.0, "", A, 0.1, np.zeros((6, 6)))


def test_the_pipeline_learns_the_controllers_stride_scale_from_its_guesses():
    """The controller's estimate runs 6 % long and applies the learnt scale to its progress
    (as control.estimator does); each accepted frame corrects the estimate to the truth within
    1 mm. The pipeline only sees the guesses and its own corrections."""
    rng = np.random.default_rng(3)
    pipe = _pipeline(True)
    T_true, T_est = np.eye(4), np.eye(4)
    scale = 1.0
    for k in range(60):
        D_true = pose((0.02, 0.0, 0.0), (0.0, 0.0, math.radians(0.5) * math.sin(0.3 * k)))
        D_odo = D_true.copy()
        D_odo[:3, 3] *= 1.06 * scale
        D_odo = D_odo @ pose(rng.normal(0, 0.0015, 3) * [1, 1, 0], (0, 0, 0))
        T_true = T_true @ D_true
        guess = T_est @ D_odo
        T_corr = T_true @ pose(rng.normal(0, 0.001, 3), (0, 0, 0))
        st = SimpleNamespace(accepted=k % 7 != 3, icp=_fit())       # some frames rejected
        job = SimpleNamespace(pose_guess=guess, t_capture_s=0.5 * k)
        out = pipe._learn(job, T_corr if st.accepted else guess, st)
        scale = out["odom_scale"]
        T_est = T_corr if st.accepted else guess
    assert abs(scale * 1.06 - 1.0) < 0.01, scale
    assert abs(out["odom_yaw_rate_rad_per_s"]) < math.radians(0.05)


def test_without_learning_the_pipeline_reports_no_calibration():
    pipe = _pipeline(False)
    st = SimpleNamespace(accepted=True, icp=_fit())
    assert pipe._learn(SimpleNamespace(pose_guess=np.eye(4), t_capture_s=0.0), np.eye(4), st) == {}


# -- Fill-Terrain and the cost map on the window a frame changed --------------------------------
def _rocks(shape, seed):
    rng = np.random.default_rng(seed)
    i, j = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
    h = np.zeros(shape)
    for _ in range(12):
        ci, cj, s, a = rng.uniform(0, shape[0]), rng.uniform(0, shape[1]), rng.uniform(4, 10), rng.uniform(0.005, 0.03)
        h += a * np.exp(-((i - ci) ** 2 + (j - cj) ** 2) / (2 * s * s))
    return h


@pytest.fixture
def filled_pipeline(tmp_path):
    lib = tmp_path / "lib.npz"
    np.savez(lib, a=_rocks((60, 60), 1), b=_rocks((60, 60), 2))
    spec = SimpleNamespace(shape=(120, 100), origin_xy=(0.0, 0.0), cell_m=0.005)
    pipe = OnboardPipeline(spec, fill=True, library_path=str(lib), samples=20)
    truth = _rocks(spec.shape, 3)
    H = truth.copy()
    B = np.full(spec.shape, np.inf)
    B[10:110, 10:90] = truth[10:110, 10:90] + 0.02       # the view: sight lines above the ground
    H[~np.isfinite(B)] = np.nan                           # out of view: unknown, no bound
    for i0, j0 in ((30, 30), (60, 50), (80, 20)):
        H[i0:i0 + 6, j0:j0 + 8] = np.nan                  # shadows behind rocks
    pipe.map.heights[...] = H
    pipe.map.firm[...] = np.isfinite(H)                  # confirmed from a second viewpoint
    pipe.map.bound[...] = B
    return pipe


def _nan_equal(a, b, atol=0.0):
    return np.array_equal(np.isnan(a), np.isnan(b)) and np.allclose(a[~np.isnan(a)], b[~np.isnan(b)],
                                                                     atol=atol, rtol=0)


def _step(pipe, win, seq):
    filled, n = pipe._fill_window(win, seq)
    pipe._update_cost(win, filled)
    return n


def test_the_window_fills_its_shadows_and_leaves_what_no_sight_line_crossed(filled_pipeline):
    pipe = filled_pipeline
    win = (slice(5, 100), slice(15, 95))          # reaches out of view
    H0 = pipe.map.heights.copy()
    occluded = ~np.isfinite(H0) & np.isfinite(pipe.map.bound)
    assert _step(pipe, win, 1) == occluded[win].sum() == 3 * 48
    first = pipe.heights.copy()
    kn = np.isfinite(H0[win])
    assert np.array_equal(first[win][kn], H0[win][kn])                      # measured cells kept
    assert np.isfinite(first[win][occluded[win]]).all()                     # shadows filled
    out = ~np.isfinite(pipe.map.bound[win])
    assert out.sum() > 500 and np.isnan(first[win][out]).all()             # out of view: unknown
    assert np.isnan(np.delete(first, np.r_[5:100], axis=0)).all()          # nothing outside


def test_only_the_shadows_within_reach_of_the_body_are_filled(filled_pipeline):
    """With a reach, the shadows further from the body stay unknown; the window's other cells
    are as without one."""
    pipe = filled_pipeline
    pipe.fill_reach_m = 0.2
    win = (slice(5, 100), slice(15, 95))
    body_xy = np.array([0.15, 0.2])                    # cell (30, 40): the first shadow's corner
    H0 = pipe.map.heights.copy()
    filled, n = pipe._fill_window(win, 1, body_xy)
    i, j = np.meshgrid(np.arange(5, 100), np.arange(15, 95), indexing="ij")
    near = np.hypot(i * 0.005 - body_xy[0], j * 0.005 - body_xy[1]) <= 0.2
    occluded = ~np.isfinite(H0[win]) & np.isfinite(pipe.map.bound[win])
    assert n == (occluded & near).sum() and 0 < n < occluded.sum()
    assert np.isfinite(filled[occluded & near]).all()
    assert np.isnan(filled[occluded & ~near]).all()
    assert np.array_equal(filled[~occluded], H0[win][~occluded], equal_nan=True)
    with pytest.raises(ValueError, match="fill_reach_m"):
        OnboardPipeline(pipe.spec, fill=False, fill_reach_m=-1.0)


def test_the_cost_of_a_window_is_the_whole_maps(filled_pipeline):
    """Cells near a window's edge get whole feature squares (the map's own cost_map, up to
    rounding), also outside the window, and in the no-fill ablation."""
    from perception.costmap import cost_map
    pipe = filled_pipeline
    _step(pipe, (slice(20, 70), slice(15, 60)), 1)
    _step(pipe, (slice(50, 110), slice(40, 90)), 2)
    assert _nan_equal(pipe.cost, cost_map(pipe.heights, pipe.spec.cell_m), atol=1e-8)
    assert np.isfinite(pipe.cost).sum() > 2000
    nofill = OnboardPipeline(pipe.spec, fill=False)
    nofill.map.heights[...] = pipe.map.heights
    nofill.map.firm[...] = pipe.map.firm
    nofill.map.bound[...] = pipe.map.bound
    _step(nofill, (slice(20, 70), slice(15, 60)), 1)
    _step(nofill, (slice(50, 110), slice(40, 90)), 2)
    assert _nan_equal(nofill.cost, cost_map(nofill.heights, pipe.spec.cell_m, ignore_missing=True),
                      atol=1e-8)


def test_frames_with_a_left_image_start_from_the_images_motion():
    """A crawl over a flat textured floor: the controller dead-reckons with slip and adopts each
    corrected pose. ICP alone cannot fix x, y or heading on the flat; the images can."""
    from perception.clouds import CloudParams
    from perception.poses import yaw_of
    from tests.perception.test_visual_odometry import INTR, T_BODY_CAM, render

    spec = SimpleNamespace(shape=(240, 120), origin_xy=(-0.2, -0.3), cell_m=0.005)
    finals = {}
    for vo in (False, True):
        rng = np.random.default_rng(5)
        pipe = OnboardPipeline(spec, fill=False, visual_odometry=vo,
                               cloud_params=CloudParams(coarse_stride_px=8, fine_stride_px=4,
                                                        max_range_m=0.8))
        T_true, T_ctrl = pose((0.0, 0.0, 0.14)), pose((0.0, 0.0, 0.14))
        for k in range(20):
            if k:
                D = pose((0.02, 0.0, 0.0), (0.0, 0.0, math.radians(0.8) * math.sin(0.4 * k)))
                T_true = T_true @ D
                T_ctrl = T_ctrl @ D @ pose(rng.normal(0, 0.0015, 3) * [1, 1, 0],
                                           (0, 0, rng.normal(0, math.radians(0.2))))
            grey, depth = render(T_true)
            job = SimpleNamespace(pose_guess=T_ctrl, t_capture_s=0.5 * k, K=INTR.K, seq=k,
                                  T_body_cam=T_BODY_CAM, baseline_m=0.06)
            out = pipe.process(job, depth=depth, left=grey)
            assert out.accepted and out.stats["visual_odometry"] == (vo and k > 0)
            T_ctrl = out.pose
        finals[vo] = (np.linalg.norm(T_ctrl[:3, 3] - T_true[:3, 3]),
                      abs(math.degrees(yaw_of(np.linalg.inv(T_true) @ T_ctrl))))
    assert finals[True][0] < 0.0015 < 0.004 < finals[False][0], finals
    assert finals[True][1] < 0.05 < finals[False][1], finals


def test_stage_durations_leave_out_rates():
    from perception.worker import stage_durations
    stats = {"fill_s": 0.02, "odom_yaw_rate_rad_per_s": 1e-4, "odom_scale": 0.99, "reason": ""}
    assert stage_durations(stats) == {"fill_s": 0.02}


def test_a_cell_seen_from_one_viewpoint_is_filled_not_stood_on(filled_pipeline):
    pipe = filled_pipeline
    pipe.map.heights[50:54, 50:54] += 0.08               # a single-view mismatch, 8 cm high
    pipe.map.firm[50:54, 50:54] = False
    win = (slice(5, 100), slice(15, 95))
    _step(pipe, win, 1)
    truth = _rocks(pipe.spec.shape, 3)
    # filled from its firm neighbours like a shadow: near the truth, not 8 cm up
    assert np.abs(pipe.heights[50:54, 50:54] - truth[50:54, 50:54]).max() < 0.02
