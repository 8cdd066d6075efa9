"""Swing-foot trajectories: lift, clear the terrain along the path, descend, then feel for contact.

The foot rises to an apex a clearance above the highest map point near its straight path (the map's
uncertainty, e.g. the line-of-sight bound, is added by the caller), travels while high, and comes
down onto the target. If the ground is not there yet (late touchdown), the foot keeps lowering
slowly until contact or a search depth; an early contact ends the swing where the foot is.
"""
from __future__ import annotations

import numpy as np

from control.trajectory import min_jerk


class SwingPath:
    """Foot position and velocity (world) over the swing; eval(t) after t0_s."""

    RISE = 0.35     # fraction of the swing spent rising (travel starts part-way up)
    FALL = 0.35     # fraction spent descending

    def __init__(self, start: np.ndarray, target: np.ndarray, apex_z: float, t0_s: float,
                 duration_s: float):
        self.start = np.asarray(start, float).copy()
        self.target = np.asarray(target, float).copy()
        self.apex_z = max(float(apex_z), self.start[2], self.target[2])
        self.t0 = t0_s
        self.T = duration_s

    def phase(self, t_s: float) -> float:
        return (t_s - self.t0) / self.T

    def eval(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        s = min(max(self.phase(t_s), 0.0), 1.0)
        T = self.T
        pos = np.empty(3)
        vel = np.zeros(3)
        # horizontal travel between 20 % and 80 % of the swing, while the foot is high
        a, b = 0.2, 0.8
        u = (s - a) / (b - a)
        f, df = min_jerk(u)
        if not 0.0 < u < 1.0:
            df = 0.0
        d = self.target[:2] - self.start[:2]
        pos[:2] = self.start[:2] + d * f
        vel[:2] = d * df / ((b - a) * T)
        if s < self.RISE:
            f, df = min_jerk(s / self.RISE)
            pos[2] = self.start[2] + (self.apex_z - self.start[2]) * f
            vel[2] = (self.apex_z - self.start[2]) * df / (self.RISE * T)
        elif s > 1.0 - self.FALL:
            f, df = min_jerk((s - (1.0 - self.FALL)) / self.FALL)
            pos[2] = self.apex_z + (self.target[2] - self.apex_z) * f
            vel[2] = (self.target[2] - self.apex_z) * df / (self.FALL * T)
        else:
            pos[2] = self.apex_z
        if s >= 1.0:
            vel[:] = 0.0
        return pos, vel

    def descending(self, t_s: float) -> bool:
        return self.phase(t_s) > 1.0 - self.FALL


def apex_height(max_terrain_z: float, start_z: float, target_z: float, clearance_m: float,
                foot_radius_m: float) -> float:
    """Foot-centre apex: the clearance above the highest terrain on the way (and both ends)."""
    return max(max_terrain_z + foot_radius_m, start_z, target_z) + clearance_m
