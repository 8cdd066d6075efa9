"""SimStereoCamera: the body-mounted camera in the pybullet world, as an ideal range sensor.

The depth image is rendered from the true body pose (the camera is physically on the body);
only the image leaves this module, never the pose.
"""
from __future__ import annotations

import math

import numpy as np
import pybullet as pb

from firmware_iface.camera import CameraIntrinsics, StereoCamera, StereoFrame
from sim_backend.world import SimWorld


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


class SimStereoCamera(StereoCamera):
    def __init__(self, world: SimWorld, intrinsics: CameraIntrinsics, T_body_cam: np.ndarray,
                 baseline_m: float = 0.06, min_range_m: float = 0.08, max_range_m: float = 1.2):
        super().__init__()
        self.world = world
        self.intrinsics = intrinsics
        self.T_body_cam = np.asarray(T_body_cam, float)
        self.baseline_m = baseline_m
        self.near, self.far = min_range_m * 0.5, max_range_m * 1.5
        self.min_range_m, self.max_range_m = min_range_m, max_range_m
        K = intrinsics
        vfov = math.degrees(2 * math.atan(0.5 * K.height / K.fy))
        self._proj = pb.computeProjectionMatrixFOV(vfov, K.width / K.height, self.near, self.far)

    def _grab(self, timeout_s: float) -> StereoFrame | None:
        w = self.world
        T_wc = w.base_pose().matrix @ self.T_body_cam
        depth = self.render_depth(T_wc)
        return StereoFrame(t_s=w.t, intrinsics=self.intrinsics, T_body_cam=self.T_body_cam.copy(),
                           baseline_m=self.baseline_m, depth_m=depth)

    def render_depth(self, T_world_cam: np.ndarray) -> np.ndarray:
        """Metric depth along the optical axis (H, W) float32, NaN outside the valid range."""
        K = self.intrinsics
        eye = T_world_cam[:3, 3]
        fwd = T_world_cam[:3, 2]
        up = -T_world_cam[:3, 1]
        view = pb.computeViewMatrix(eye.tolist(), (eye + fwd).tolist(), up.tolist())
        _, _, _, zbuf, _ = pb.getCameraImage(K.width, K.height, view, self._proj,
                                             renderer=pb.ER_TINY_RENDERER,
                                             flags=pb.ER_NO_SEGMENTATION_MASK,
                                             physicsClientId=self.world.client)
        zbuf = np.asarray(zbuf, dtype=np.float64).reshape(K.height, K.width)
        depth = self.far * self.near / (self.far - (self.far - self.near) * zbuf)
        depth[(depth < self.min_range_m) | (depth > self.max_range_m)] = np.nan
        return depth.astype(np.float32)

