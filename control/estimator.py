"""Body pose estimate by dead reckoning: IMU orientation plus leg odometry over the stance feet.

Each stance foot's contact point is assumed fixed where it touched down (world frame); the ball
foot rolls on it as the shank turns, so its centre moves by r · (Δθ_y, −Δθ_x) for a shank
rotation Δθ (world, approximated by body tilt plus hip roll and pitch + knee). The body position
is the mean over stance feet of foot_centre_world − R · foot_body(q). A touch-down stores the new foot's world
position from the current estimate. An external correction (ICP, next issue) is a rigid transform
of the estimate's world frame, blended in over a short time so the trajectories never jump; the
stored footholds move with it, so the controller's world stays self-consistent.
"""
from __future__ import annotations

import math

import numpy as np


def quat_to_matrix(q_xyzw) -> np.ndarray:
    x, y, z, w = (float(v) for v in q_xyzw)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def yaw_of(R: np.ndarray) -> float:
    return math.atan2(R[1, 0], R[0, 0])


def rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class DeadReckoning:
    def __init__(self, feet_world: np.ndarray, yaw0: float = 0.0, foot_radius_m: float = 0.01):
        self.feet_world = np.asarray(feet_world, float).copy()     # (4, 3) foot centres
        self.anchor = self.feet_world.copy()     # foot centre at touch-down (before rolling)
        self.shank0 = np.full((4, 2), np.nan)    # shank angles (about x, about y) at touch-down
        self.shank = np.zeros((4, 2))
        self.radius = foot_radius_m
        self.pos = np.zeros(3)
        self.R = np.eye(3)
        self._yaw_offset = 0.0       # IMU yaw → estimate yaw (set at start and by corrections)
        self._yaw0 = yaw0
        self._imu_started = False
        self.slip_m = np.zeros(4)    # leg-odometry residual per stance foot (a slip indicator)
        self._corr_from: np.ndarray | None = None   # pending correction (dx, dy, dz, dyaw)
        self._corr_t0 = 0.0
        self._corr_s = 0.0
        self._corr_done = np.zeros(4)

    def update(self, feet_body: np.ndarray, quat_xyzw, stance: np.ndarray, t_s: float = 0.0,
               q: np.ndarray | None = None) -> None:
        R_imu = quat_to_matrix(quat_xyzw)
        if not self._imu_started:
            self._yaw_offset = self._yaw0 - yaw_of(R_imu)
            self._imu_started = True
        self._apply_correction(t_s)
        self.R = R = rot_z(self._yaw_offset) @ R_imu
        if q is not None:
            self._roll_feet(R, q, stance)
        rel = feet_body @ self.R.T                       # R · foot_body per leg
        n = int(stance.sum())
        if n == 0:
            return
        cand = self.feet_world - rel
        self.pos = cand[stance].mean(axis=0)
        self.slip_m = np.where(stance, np.linalg.norm(cand - self.pos, axis=1), 0.0)

    def _roll_feet(self, R: np.ndarray, q: np.ndarray, stance: np.ndarray) -> None:
        body_roll = math.atan2(R[2, 1], R[2, 2])
        body_pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
        sh = self.shank
        sh[:, 0] = body_roll + q[0::3]
        sh[:, 1] = body_pitch + q[1::3] + q[2::3]
        c, s = math.cos(yaw_of(R)), math.sin(yaw_of(R))
        for i in range(4):
            if not stance[i] or math.isnan(self.shank0[i, 0]):
                continue
            dx = self.radius * (sh[i, 1] - self.shank0[i, 1])
            dy = -self.radius * (sh[i, 0] - self.shank0[i, 0])
            self.feet_world[i, 0] = self.anchor[i, 0] + c * dx - s * dy
            self.feet_world[i, 1] = self.anchor[i, 1] + s * dx + c * dy

    def start_rolling(self) -> None:
        """Take the current shank angles as the reference of every foot (after the first update)."""
        self.anchor = self.feet_world.copy()
        self.shank0 = self.shank.copy()

    def touchdown(self, leg: int, foot_body: np.ndarray) -> np.ndarray:
        """Store where a foot landed (world, from the current estimate) and return it."""
        self.feet_world[leg] = self.pos + self.R @ foot_body
        self.anchor[leg] = self.feet_world[leg]
        self.shank0[leg] = self.shank[leg]
        return self.feet_world[leg].copy()

    def correct(self, dxyz, dyaw: float, t_s: float, blend_s: float = 0.2) -> None:
        """Blend in a correction of the world frame: a shift dxyz (3,) and a yaw dyaw (rad)."""
        self._corr_from = np.array([dxyz[0], dxyz[1], dxyz[2], dyaw], float)
        self._corr_t0 = t_s
        self._corr_s = max(blend_s, 1e-6)
        self._corr_done = np.zeros(4)

    def _apply_correction(self, t_s: float) -> None:
        if self._corr_from is None:
            return
        frac = min(1.0, (t_s - self._corr_t0) / self._corr_s)
        want = self._corr_from * frac
        step = want - self._corr_done
        self._corr_done = want
        # rotate the stored footholds about the current body position, then shift them
        c = self.pos.copy()
        Rz = rot_z(step[3])
        self.feet_world = (self.feet_world - c) @ Rz.T + c + step[:3]
        self.anchor = (self.anchor - c) @ Rz.T + c + step[:3]
        self._yaw_offset += step[3]
        if frac >= 1.0:
            self._corr_from = None
