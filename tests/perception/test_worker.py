"""The onboard pipeline's odometry learner: guesses from a calibrated dead reckoning."""
import math
from types import SimpleNamespace

import numpy as np

from perception.icp import IcpResult
from perception.mapping import pose
from perception.worker import OnboardPipeline


def _pipeline(learn: bool) -> OnboardPipeline:
    spec = SimpleNamespace(shape=(40, 40), origin_xy=(0.0, 0.0), cell_m=0.005)
    return OnboardPipeline(spec, fill=False, learn_odometry=learn)


def _fit():
    A = np.diag([1e5] * 6)
    return IcpResult(np.eye(4), 0.001, 5, True, 0.1, 1.0, 0.0, 0.0, "", A, 0.1)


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
