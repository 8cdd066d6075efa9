"""Stride scale and heading-rate bias learned from ICP corrections (synthetic crawls)."""
import math

import numpy as np

from perception.icp import IcpParams, IcpResult, _prior_info, prior_matrix
from perception.poses import pose
from perception.odometry_calibration import CalibrationParams, OdometryCalibrator

PRIOR = IcpParams(prior_sigma_m=0.003, prior_sigma_rad=math.radians(0.3), residual_sigma_m=0.003,
                  prior_tilt_sigma_rad=math.radians(0.1))


def icp_result(constrained=(True,) * 6, strength=1e5, lever_m=0.1):
    A = np.diag([strength if c else 0.0 for c in constrained])
    # the PRIOR on the centroid, in the solver's coordinates
    t_info, yaw_info, tilt_info = _prior_info(PRIOR)
    info = np.array([tilt_info, tilt_info, yaw_info, 0.0, 0.0, 0.0]) / lever_m ** 2
    info[3:] = t_info
    P = prior_matrix(info, np.zeros(3), lever_m)
    return IcpResult(np.eye(4), 0.001, 5, True, 0.1, 1.0, 0.0, 0.0, "", A, lever_m, P)


def crawl(scale, yaw_rate_rad_s, seed, n=60, constrained=(True,) * 6, icp_sigma_m=0.001,
          icp_sigma_rad=math.radians(0.1), cal=None):
    """Odometry with a stride scale (odometry / true) and a heading-rate bias, corrected each
    frame towards the true pose by an ICP that is right to the given noise."""
    rng = np.random.default_rng(seed)
    cal = cal or OdometryCalibrator()
    dt = 0.5
    T_true = np.eye(4)
    T_est = np.eye(4)
    errs = []
    for k in range(n):
        yaw = math.radians(3.0) * math.sin(0.2 * k)
        D_true = pose((0.02, 0.0015 * math.sin(0.9 * k), 0.0), (0.0, 0.0, yaw * 0.05))
        D_odo = D_true.copy()
        D_odo[:3, 3] *= scale
        D_odo = D_odo @ pose(rng.normal(0, 0.0015, 3), (0, 0, rng.normal(0, math.radians(0.2))))
        D_odo = D_odo @ pose((0, 0, 0), (0, 0, yaw_rate_rad_s * dt))
        T_true = T_true @ D_true
        D_used = cal.apply(D_odo, dt)
        T_guess = T_est @ D_used
        T_corr = T_guess.copy()
        noisy = T_true @ pose(rng.normal(0, icp_sigma_m, 3), (0, 0, rng.normal(0, icp_sigma_rad)))
        if constrained[3]:
            T_corr = noisy
        cal.update(T_est, D_used, T_guess, T_corr, icp_result(constrained), dt)
        T_est = T_corr
        errs.append(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]))
    return cal, errs


def test_learns_a_known_stride_scale_from_corrections():
    # 60 corrections of 2 cm strides with 1.5 mm odometry and 1 mm ICP noise; the prior
    # (3 % scale spread) shrinks a 5-6 % error by about a sixth
    for odo_scale in (1.06, 0.95, 1.0):
        errs = np.array([crawl(odo_scale, 0.0, seed)[0].scale * odo_scale - 1.0
                         for seed in range(4)])
        assert np.abs(errs).max() < 0.02, (odo_scale, errs)
        assert abs(errs.mean()) < 0.012, (odo_scale, errs)


def test_learns_a_heading_rate_bias():
    # 0.1 deg a frame against 0.2 deg of white heading noise a frame: after 60 frames the
    # filter's own standard deviation is 0.055 deg/s, and its 0.1 deg/s prior shrinks the
    # estimate by about a quarter
    bias = math.radians(0.2)
    got = np.degrees([crawl(1.0, bias, seed)[0].yaw_rate_rad_s for seed in range(8)])
    assert np.abs(got - 0.2).max() < 0.17 and abs(got.mean() - 0.2) < 0.07, got
    got = np.degrees([crawl(1.0, 0.0, seed)[0].yaw_rate_rad_s for seed in range(4)])
    assert np.abs(got).max() < 0.12 and abs(got.mean()) < 0.05, got


def test_learned_scale_shrinks_drift_on_unconstrained_frames():
    # 50 frames over rocks, then 12 over a flat pad where the corrections are zero: nothing is
    # learnt there, and the increments use the scale learnt before
    finals = {}
    for learn in (False, True):
        cal = OdometryCalibrator(CalibrationParams(scale_sigma=0.03 if learn else 1e-12,
                                                   scale_walk=0.002 if learn else 0.0))
        cal, _ = crawl(1.07, 0.0, 3, n=50, cal=cal)
        if learn:
            assert abs(cal.scale * 1.07 - 1.0) < 0.005, cal.scale
        s, e = cal.scale, []
        for seed in range(4, 9):
            pad = OdometryCalibrator()
            pad.x, pad.P = cal.x.copy(), cal.P.copy()
            pad, err = crawl(1.07, 0.0, seed, n=12, constrained=(True, True) + (False,) * 3 + (True,),
                             cal=pad)
            assert pad.scale == s
            e.append(err[-1])
        finals[learn] = float(np.mean(e))
    # 24 cm at 7 % is 17 mm; what is left is the odometry's white noise (1.5 mm a frame)
    assert finals[False] > 0.014 and finals[True] < 0.6 * finals[False], finals


def test_flat_views_teach_nothing_and_limits_hold():
    cal, _ = crawl(1.1, 0.0, 7, constrained=(True, True, False, False, False, True))
    assert cal.scale == 1.0 and cal.yaw_rate_rad_s == 0.0 and cal.used_along == 0
    cal = OdometryCalibrator()
    cal.x[:] = (5.0, 1.0)
    cal.update(np.eye(4), pose((0.02, 0, 0)), pose((0.02, 0, 0)), pose((0.021, 0, 0)),
               icp_result(), 0.5)
    lo, hi = CalibrationParams().scale_range
    assert lo <= cal.scale <= hi and abs(cal.yaw_rate_rad_s) <= CalibrationParams().max_yaw_rate_rad_s


def test_imu_tilt_model_is_absolute_after_the_start_calibration():
    from perception.lab.mapping import DriftingOdometry, DriftParams, tilt_of, with_tilt
    T0 = pose((0, 0, 0.2), (0.01, -0.02, 0.3))
    errs = []
    for seed in range(20):
        odo = DriftingOdometry(seed)
        off = odo.start_tilt_offset(T0)
        for k in range(76):
            odo.advance()
            T = pose((0.02 * k, 0, 0.2), (0.02 * math.sin(k), 0.015 * math.cos(k), 0.1))
            r = odo.tilt(T)
            errs.append(np.array(r) - off - np.array(tilt_of(T)))
    errs = np.degrees(np.array(errs))
    # what is left: 0.05 deg noise, 0.05/sqrt(10) of start calibration, the bias drift
    # (0.005 deg a frame, 0.03 deg rms over the run): absolute, it does not grow per frame
    assert 0.05 < errs.std() < 0.08 and np.abs(errs).max() < 0.35
    assert DriftingOdometry(0, DriftParams(imu_tilt=False)).tilt(T0) is None
    # the increments do not depend on the IMU model: the same seed draws the same steps
    a = DriftingOdometry(4).increment(T0, pose((0.02, 0, 0.2)))
    b = DriftingOdometry(4, DriftParams(imu_tilt=False)).increment(T0, pose((0.02, 0, 0.2)))
    np.testing.assert_array_equal(a, b)
    T = with_tilt(pose((1, 2, 3), (0.1, 0.2, 0.3)), (-0.05, 0.04))
    np.testing.assert_allclose(tilt_of(T), (-0.05, 0.04), atol=1e-12)
    assert abs(math.atan2(T[1, 0], T[0, 0]) - 0.3) < 1e-12


def test_a_measured_correction_counts_where_the_icp_saw_nothing():
    # flat ground: ICP fixed nothing horizontal, but visual odometry measured the step, so the
    # whole correction is a measurement of the stride scale
    rng = np.random.default_rng(3)
    blind, measured = OdometryCalibrator(), OdometryCalibrator()
    for cal, flag in ((blind, False), (measured, True)):
        T_est = np.eye(4)
        for _ in range(60):
            D_true = pose((0.02, 0.0, 0.0))
            D_odo = D_true.copy()
            D_odo[:3, 3] *= 1.05
            D_used = cal.apply(D_odo, 0.5)
            T_guess = T_est @ D_used
            T_corr = T_est @ D_true @ pose(rng.normal(0, 0.0002, 3))
            cal.update(T_est, D_used, T_guess, T_corr, icp_result((False,) * 6), 0.5,
                       measured=flag)
            T_est = T_corr
    assert blind.used_along == 0 and blind.scale == 1.0
    assert measured.used_along == 60 and abs(measured.scale * 1.05 - 1.0) < 0.02
