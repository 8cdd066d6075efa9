"""StereoCamera: frames with timestamps, images or depth, intrinsics and the camera mount.

Camera frame is OpenCV's (x right, y down, z forward). `T_body_cam` maps camera-frame points into
the body frame.
"""
from __future__ import annotations

import abc
import math
from dataclasses import dataclass

import numpy as np

from firmware_iface.errors import CameraTimeout
from firmware_iface.lifecycle import Openable


def mount_transform(xyz_m, pitch_down_deg: float) -> np.ndarray:
    """T_body_cam for a camera at xyz looking forward and pitched down (OpenCV camera axes)."""
    a = math.radians(pitch_down_deg)
    # camera z (optical axis) forward and down; camera x to the body's right; y completes.
    z_cam = np.array([math.cos(a), 0.0, -math.sin(a)])
    x_cam = np.array([0.0, -1.0, 0.0])
    y_cam = np.cross(z_cam, x_cam)
    T = np.eye(4)
    T[:3, :3] = np.stack([x_cam, y_cam, z_cam], axis=1)
    T[:3, 3] = xyz_m
    return T


@dataclass(frozen=True)
class CameraIntrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_rad: float) -> "CameraIntrinsics":
        fx = 0.5 * width / np.tan(0.5 * hfov_rad)
        return cls(width, height, fx, fx, (width - 1) / 2.0, (height - 1) / 2.0)


@dataclass
class StereoFrame:
    """One capture. Either `depth_m` (an ideal range image, possibly with its `left` image) or a
    rectified `left`/`right` pair."""

    t_s: float
    intrinsics: CameraIntrinsics
    T_body_cam: np.ndarray
    baseline_m: float
    left: np.ndarray | None = None
    right: np.ndarray | None = None
    depth_m: np.ndarray | None = None   # (H, W) float32, metres along camera z, NaN where no return
    seq: int = 0


class StereoCamera(Openable, abc.ABC):
    """Base of every camera source; backends implement `_grab` only."""

    def __init__(self, timeout_s: float = 1.0):
        self.timeout_s = timeout_s
        self.frames = 0
        self.timeouts = 0
        self._is_open = False

    def grab(self, timeout_s: float | None = None) -> StereoFrame:
        self._require_open()
        timeout = self.timeout_s if timeout_s is None else timeout_s
        frame = self._grab(timeout)
        if frame is None:
            self.timeouts += 1
            raise CameraTimeout(f"no frame within {timeout:.2f} s", timeout)
        self.frames += 1
        frame.seq = self.frames
        return frame

    @abc.abstractmethod
    def _grab(self, timeout_s: float) -> StereoFrame | None: ...
