"""Learning the odometry's stride scale and heading-rate bias from accepted ICP corrections.

Leg odometry mis-scales progress (feet slip, the rolling contact is not the modelled one) and a
gyro's heading drifts at a bias rate; both are systematic, so the map's corrections of one frame
predict those of the next. A two-state Kalman filter (inverse stride scale a, heading-rate bias b)
takes each accepted ICP correction as a measurement of what the increment it started from got
wrong:

- along the horizontal direction of travel u, the position correction is about
  (a - â) · L / â for a stride of L m corrected by â;
- the heading correction is about -(b - b̂) · dt.

Only what the map itself constrained counts: the share of the correction that came from the
points rather than from the ICP's prior on the guess (a flat view leaves x, y and yaw to the
guess, and its zero correction says nothing about the stride). A frame where that share is low
along a direction is skipped for that state; otherwise its correction is divided by the share
(the prior shrinks a constrained correction by about that much).

Pure computation: the caller applies `apply()` to the increments the next frames start from.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from perception.icp import IcpResult


@dataclass(frozen=True)
class CalibrationParams:
    scale_sigma: float = 0.03              # prior on the stride scale error (1 sigma)
    yaw_rate_sigma_rad_s: float = math.radians(0.1)    # prior on the heading-rate bias
    # per-frame process noise (the slip changes with the ground)
    scale_walk: float = 0.002
    yaw_rate_walk_rad_s: float = math.radians(0.002)
    # one correction's noise: the odometry's own per-step noise plus ICP's error of this and the
    # previous frame (measured on the crawl: ~1.5 mm and ~0.2 deg of odometry, ~1 mm and ~0.1 deg
    # of ICP)
    along_sigma_m: float = 0.002
    # the odometry's own per-step noise (each horizontal axis): the noisy stride's direction
    # leans towards its noise, so its projection on that direction is long by about
    # sigma^2 / L, a bias the correction would otherwise read as a short stride
    odometry_sigma_m: float = 0.0015
    yaw_sigma_rad: float = math.radians(0.25)
    min_share: float = 0.7                 # data share of the ICP correction needed to use it
    min_stride_m: float = 0.005            # shorter increments say too little about the scale
    scale_range: tuple[float, float] = (0.8, 1.25)
    max_yaw_rate_rad_s: float = math.radians(1.0)


def data_share(result: IcpResult) -> tuple[np.ndarray, float]:
    """(3x3 translation share matrix, yaw share) of an ICP result for the pose its prior is on
    (the body): G = I - Σ·P, with Σ the posterior covariance of points and prior together and P
    the prior's information in the solver's coordinates, taken to the body's as J G J^-1 (the
    correction it scales is the body's). 1 along a direction the points fixed, 0 where the prior
    alone held the guess."""
    A, P = result.information, result.prior_information
    if A is None or P is None or not (np.isfinite(A).all() and np.isfinite(P).all()):
        return np.zeros((3, 3)), 0.0
    if not P.any():
        return np.eye(3), 1.0                 # no prior: the correction is all the points'
    try:
        S = np.linalg.inv(A + P)
    except np.linalg.LinAlgError:
        return np.zeros((3, 3)), 0.0
    J = result.body_jacobian()
    G = J @ (np.eye(6) - S @ P) @ np.linalg.inv(J)
    return G[3:, 3:], float(G[2, 2])


class OdometryCalibrator:
    """Stride scale and heading-rate bias of the odometry, learned online from the map."""

    def __init__(self, params: CalibrationParams = CalibrationParams()):
        self.p = params
        self.x = np.array([1.0, 0.0])         # inverse stride scale a, heading-rate bias b (rad/s)
        self.P = np.diag([params.scale_sigma ** 2, params.yaw_rate_sigma_rad_s ** 2])
        self.used_along = 0
        self.used_yaw = 0

    @property
    def scale(self) -> float:
        """The factor the odometry's strides are multiplied by (true / odometry)."""
        return float(self.x[0])

    @property
    def yaw_rate_rad_s(self) -> float:
        """The odometry's heading-rate bias (subtracted from its increments)."""
        return float(self.x[1])

    def apply(self, D: np.ndarray, dt_s: float) -> np.ndarray:
        """A body-frame odometry increment (4x4) corrected by the current scale and bias."""
        out = np.array(D, dtype=np.float64)
        out[:3, 3] *= self.x[0]
        a = -self.x[1] * dt_s
        c, s = math.cos(a), math.sin(a)
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        out[:3, :3] = out[:3, :3] @ Rz
        return out

    def update(self, T_prev: np.ndarray, D_used: np.ndarray, T_guess: np.ndarray,
               T_corrected: np.ndarray, result: IcpResult, dt_s: float,
               measured: bool = False) -> None:
        """Fold in one accepted frame: T_guess = T_prev · D_used was corrected to T_corrected.

        measured: T_corrected is measured in every direction whatever the ICP's data share
        (ICP started from a visual-odometry increment, which fixes x, y and heading where the
        terrain does not), so the whole correction counts."""
        p = self.p
        self.P[0, 0] += p.scale_walk ** 2
        self.P[1, 1] += p.yaw_rate_walk_rad_s ** 2
        G_t, g_yaw = (np.eye(3), 1.0) if measured else data_share(result)
        step_w = np.asarray(T_prev, float)[:3, :3] @ np.asarray(D_used, float)[:3, 3]
        L = float(math.hypot(step_w[0], step_w[1]))
        delta = np.asarray(T_corrected, float)[:3, 3] - np.asarray(T_guess, float)[:3, 3]
        if L >= p.min_stride_m:
            u = np.array([step_w[0] / L, step_w[1] / L, 0.0])
            share = float(u @ G_t @ u)
            if share >= p.min_share:
                z = float(delta @ u) / share + p.odometry_sigma_m ** 2 / L
                # z = (a - â) L / â: a measurement of a with H = L / â about the current â
                self._update(np.array([L / self.x[0], 0.0]), z, (p.along_sigma_m / share) ** 2)
                self.used_along += 1
        if g_yaw >= p.min_share and dt_s > 0:
            C = np.asarray(T_corrected, float) @ np.linalg.inv(np.asarray(T_guess, float))
            dyaw = math.atan2(C[1, 0], C[0, 0]) / g_yaw
            self._update(np.array([0.0, -dt_s]), dyaw, (p.yaw_sigma_rad / g_yaw) ** 2)
            self.used_yaw += 1
        lo, hi = p.scale_range
        self.x[0] = min(max(self.x[0], lo), hi)
        self.x[1] = min(max(self.x[1], -p.max_yaw_rate_rad_s), p.max_yaw_rate_rad_s)

    def _update(self, H: np.ndarray, innovation: float, r: float) -> None:
        PH = self.P @ H
        s = float(H @ PH) + r
        K = PH / s
        self.x = self.x + K * innovation
        self.P = self.P - np.outer(K, PH)
