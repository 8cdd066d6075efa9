"""Body pose estimate by dead reckoning: IMU orientation plus leg odometry over the stance feet.

Each stance foot's contact point is assumed fixed where it touched down (world frame); the ball
foot rolls on it as the shank turns, so its centre moves by r · (Δθ_y, −Δθ_x) for a shank
rotation Δθ (world, approximated by body tilt plus hip roll and pitch + knee). The body position
is the mean over stance feet of foot_centre_world − R · foot_body(q); a foot that slid (its
residual beyond a threshold) leaves the mean and is re-anchored where it is. A touch-down stores
the new foot's world position from the current estimate. An external correction (ICP, next issue) is a rigid transform
of the estimate's world frame, blended in over a short time so the trajectories never jump; the
stored footholds move with it, so the controller's world stays self-consistent.

A learnt odometry calibration (stride scale and heading-rate bias, from the map's corrections:
perception.odometry_calibration) is applied the same way, continuously: every update lengthens
the horizontal progress since the previous update by (scale - 1) and turns the world by
-bias · dt about the body.
"""
from __future__ import annotations

import math

import numba as nb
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


@nb.njit(cache=True)
def odometry_kernel(feet_body, R, q, stance, anchor, shank0, radius, feet_world, shank, pos, slip):
    """Rolling feet, then the body position from the stance feet; fills feet_world, shank, pos,
    slip. Returns the number of stance feet used (0: pos untouched)."""
    body_roll = math.atan2(R[2, 1], R[2, 2])
    body_pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
    yaw = math.atan2(R[1, 0], R[0, 0])
    c, s = math.cos(yaw), math.sin(yaw)
    for i in range(4):
        shank[i, 0] = body_roll + q[3 * i]
        shank[i, 1] = body_pitch + q[3 * i + 1] + q[3 * i + 2]
        if stance[i] and not math.isnan(shank0[i, 0]):
            dx = radius * (shank[i, 1] - shank0[i, 1])
            dy = -radius * (shank[i, 0] - shank0[i, 0])
            feet_world[i, 0] = anchor[i, 0] + c * dx - s * dy
            feet_world[i, 1] = anchor[i, 1] + s * dx + c * dy
    n = 0
    px = py = pz = 0.0
    for i in range(4):
        if stance[i]:
            n += 1
            for k in range(3):
                r = R[k, 0] * feet_body[i, 0] + R[k, 1] * feet_body[i, 1] + R[k, 2] * feet_body[i, 2]
                v = feet_world[i, k] - r
                if k == 0:
                    px += v
                elif k == 1:
                    py += v
                else:
                    pz += v
    if n == 0:
        return 0
    pos[0], pos[1], pos[2] = px / n, py / n, pz / n
    for i in range(4):
        if stance[i]:
            e = 0.0
            for k in range(3):
                r = R[k, 0] * feet_body[i, 0] + R[k, 1] * feet_body[i, 1] + R[k, 2] * feet_body[i, 2]
                d = feet_world[i, k] - r - pos[k]
                e += d * d
            slip[i] = math.sqrt(e)
        else:
            slip[i] = 0.0
    return n


@nb.njit(cache=True)
def move_world_kernel(feet_world, anchor, pos, shift, dyaw, R, move_body):
    """The estimate's world turned by dyaw about the body position, then shifted (3,): the
    stored footholds and anchors (4, 3) in place; with move_body the body position and
    orientation R (3, 3) too (pos += shift, R = Rz(dyaw) · R), in place."""
    c, s = math.cos(dyaw), math.sin(dyaw)
    cx, cy = pos[0], pos[1]
    for pts in (feet_world, anchor):
        for i in range(pts.shape[0]):
            x, y = pts[i, 0] - cx, pts[i, 1] - cy
            pts[i, 0] = c * x - s * y + cx + shift[0]
            pts[i, 1] = s * x + c * y + cy + shift[1]
            pts[i, 2] = pts[i, 2] + shift[2]
    if move_body:
        for k in range(3):
            pos[k] += shift[k]
        for j in range(3):
            r0, r1 = R[0, j], R[1, j]
            R[0, j] = c * r0 - s * r1
            R[1, j] = s * r0 + c * r1


class DeadReckoning:
    def __init__(self, feet_world: np.ndarray, yaw0: float = 0.0, foot_radius_m: float = 0.01,
                 slip_reanchor_m: float = 0.005):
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
        # A stance foot whose residual exceeds this (with at least two others down) has slipped:
        # it is dropped from the estimate and re-anchored where it now is, so one sliding foot
        # does not drag the body estimate along with it.
        self.slip_reanchor_m = slip_reanchor_m
        self.reanchors = 0
        self._corr_from: np.ndarray | None = None   # pending correction (dx, dy, dz, dyaw)
        self._corr_t0 = 0.0
        self._corr_s = 0.0
        self._corr_done = np.zeros(4)
        self.odom_scale = 1.0          # true / odometry horizontal progress
        self.odom_yaw_rate_rad_s = 0.0  # heading drift of the odometry, removed
        self._cal_pos: np.ndarray | None = None   # position after the previous update
        self._cal_shift = np.zeros(3)
        self._cal_t_s = 0.0

    def set_calibration(self, scale: float, yaw_rate_rad_s: float) -> None:
        """Correct the progress from now on by `scale` and the heading by -`yaw_rate_rad_s`."""
        self.odom_scale = float(scale)
        self.odom_yaw_rate_rad_s = float(yaw_rate_rad_s)

    def update(self, feet_body: np.ndarray, quat_xyzw, stance: np.ndarray, t_s: float = 0.0,
               q: np.ndarray | None = None) -> None:
        R_imu = quat_to_matrix(quat_xyzw)
        if not self._imu_started:
            self._yaw_offset = self._yaw0 - yaw_of(R_imu)
            self._imu_started = True
        self._apply_correction(t_s)
        self.R = R = rot_z(self._yaw_offset) @ R_imu
        if q is None:
            shank0 = np.full((4, 2), np.nan)    # no joint angles: no rolling
            q = np.zeros(12)
        else:
            shank0 = self.shank0
        feet_body = np.ascontiguousarray(feet_body, dtype=np.float64)
        q = np.asarray(q, float)
        stance = np.asarray(stance, dtype=np.bool_)
        n = odometry_kernel(feet_body, R, q, stance, self.anchor, shank0, self.radius,
                            self.feet_world, self.shank, self.pos, self.slip_m)
        if n >= 3 and self.slip_m.max() > self.slip_reanchor_m:
            leg = int(np.argmax(self.slip_m))
            slipped = float(self.slip_m[leg])
            keep = stance.copy()
            keep[leg] = False
            odometry_kernel(feet_body, R, q, keep, self.anchor, shank0, self.radius,
                            self.feet_world, self.shank, self.pos, self.slip_m)
            self.feet_world[leg] = self.pos + R @ feet_body[leg]
            self.anchor[leg] = self.feet_world[leg]
            self.shank0[leg] = self.shank[leg]
            self.slip_m[leg] = slipped        # reported, as the residual that set it apart
            self.reanchors += 1
        self._calibrate(t_s, n > 0)

    def _calibrate(self, t_s: float, moved: bool) -> None:
        prev, dt = self._cal_pos, t_s - self._cal_t_s
        self._cal_t_s = t_s
        if prev is None or not moved:
            self._cal_pos = self.pos.copy()
            return
        # every tick while walking with a learnt calibration: one kernel, no temporaries
        shift = self._cal_shift
        shift[0] = (self.odom_scale - 1.0) * (self.pos[0] - prev[0])
        shift[1] = (self.odom_scale - 1.0) * (self.pos[1] - prev[1])
        dyaw = -self.odom_yaw_rate_rad_s * max(dt, 0.0)
        if shift[0] or shift[1] or dyaw:
            move_world_kernel(self.feet_world, self.anchor, self.pos, shift, dyaw, self.R, True)
            self._yaw_offset += dyaw
        prev[:] = self.pos

    def _move_world(self, shift: np.ndarray, dyaw: float) -> None:
        """Rotate the stored footholds by dyaw about the body position, then shift them."""
        move_world_kernel(self.feet_world, self.anchor, self.pos,
                          np.ascontiguousarray(shift, dtype=np.float64), float(dyaw), self.R, False)
        self._yaw_offset += dyaw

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
        self._move_world(step[:3], step[3])
        if self._cal_pos is not None:
            self._cal_pos = self._cal_pos + step[:3]     # a correction is no progress
        if frac >= 1.0:
            self._corr_from = None


def warmup() -> None:
    """Compile (or load from cache) the odometry kernels (registered in runtime.warmup)."""
    from control.kinematics import HOME_Q, forward
    feet = forward(HOME_Q)
    q = np.zeros(12)
    odometry_kernel(feet, np.eye(3), q, np.ones(4, dtype=np.bool_), feet.copy(),
                    np.zeros((4, 2)), 0.01, feet.copy(), np.zeros((4, 2)), np.zeros(3), np.zeros(4))
    move_world_kernel(feet.copy(), feet.copy(), np.zeros(3), np.zeros(3), 0.0, np.eye(3), True)
