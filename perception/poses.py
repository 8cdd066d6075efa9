"""Rigid poses as 4×4 matrices: from position and roll, pitch, yaw (Z-Y-X), and back."""
from __future__ import annotations

import math

import numpy as np


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def pose(xyz, rpy=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rpy_matrix(*rpy)
    T[:3, 3] = xyz
    return T


def yaw_of(T: np.ndarray) -> float:
    return math.atan2(T[1, 0], T[0, 0])


def tilt_of(T: np.ndarray) -> tuple[float, float]:
    """(roll, pitch) of a pose in the Z-Y-X convention of rpy_matrix."""
    return (math.atan2(T[2, 1], T[2, 2]), math.asin(max(-1.0, min(1.0, -T[2, 0]))))


def with_tilt(T: np.ndarray, roll_pitch) -> np.ndarray:
    """T with its roll and pitch replaced (heading and position kept)."""
    out = T.copy()
    out[:3, :3] = rpy_matrix(roll_pitch[0], roll_pitch[1], yaw_of(T))
    return out
