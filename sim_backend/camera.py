"""SimStereoCamera: the body-mounted stereo camera in the pybullet world.

Two modes with one StereoFrame contract: `ideal` gives an ideal range image (the depth buffer),
`rendered` gives a rectified, textured left/right grey pair for the stereo front end (the terrain
gets a multi-scale albedo texture, otherwise block matching has nothing to match). Images are
rendered from the true body pose (the camera is physically on the body); only the images leave
this module, never the pose.
"""
from __future__ import annotations

import os
import tempfile

import numpy as np
import pybullet as pb

from firmware_iface.camera import CameraIntrinsics, StereoCamera, StereoFrame, mount_transform  # noqa: F401 (re-exported)
from sim_backend.world import SimWorld

MODES = ("ideal", "rendered")


def projection_matrix(K: CameraIntrinsics, near_m: float, far_m: float) -> list:
    """OpenGL projection (column-major, as pybullet takes it) whose pixel centres follow K.

    pybullet's own FOV matrix puts TinyRenderer's sample of pixel (u, v) on the ray through
    (u - 0.5, v + 0.5) of the (W - 1) / 2 convention: a half-pixel (0.1 deg here) bias that a
    metric stereo pipeline notices. The principal-point terms below cancel it (measured: median
    depth error on a plane below 1 um).
    """
    W, H = K.width, K.height
    sx = 1.0 - 2.0 * (K.cx + 0.5) / W + 1.0 / W
    sy = 2.0 * (K.cy + 0.5) / H - 1.0 + 1.0 / H
    P = np.array([[2 * K.fx / W, 0, sx, 0],
                  [0, 2 * K.fy / H, sy, 0],
                  [0, 0, -(far_m + near_m) / (far_m - near_m), -2 * far_m * near_m / (far_m - near_m)],
                  [0, 0, -1, 0]])
    return P.T.reshape(-1).tolist()


def rock_texture(width_px: int = 2048, height_px: int = 1024, seed: int = 7) -> np.ndarray:
    """(H, W) uint8 multi-scale noise, like lichen-spotted rock: detail from 1 to 30 texels."""
    rng = np.random.default_rng(seed)
    img = np.zeros((height_px, width_px))
    for scale, amp in ((1, 0.35), (3, 0.5), (8, 0.8), (24, 0.6)):
        h, w = -(-height_px // scale), -(-width_px // scale)
        layer = rng.standard_normal((h, w))
        layer = np.repeat(np.repeat(layer, scale, 0), scale, 1)[:height_px, :width_px]
        if scale > 1:   # soften the blocks with a separable box blur
            k = np.ones(scale) / scale
            layer = np.apply_along_axis(lambda r: np.convolve(r, k, "same"), 1, layer)
            layer = np.apply_along_axis(lambda c: np.convolve(c, k, "same"), 0, layer)
        img += amp * layer / (layer.std() + 1e-12)
    img = (img - img.mean()) / img.std()
    return np.clip(128 + 40 * img, 0, 255).astype(np.uint8)


def apply_terrain_texture(world: SimWorld, texture: np.ndarray | None = None) -> int:
    """Give the terrain body an albedo texture (written once as an uncompressed TGA, a format
    pybullet's loader reads without extra libraries)."""
    tex = rock_texture() if texture is None else texture
    rgb = np.repeat(tex[..., None], 3, axis=2) if tex.ndim == 2 else tex
    h, w = rgb.shape[:2]
    header = bytes([0, 0, 2, 0, 0, 0, 0, 0, 0, 0, 0, 0, w & 255, w >> 8, h & 255, h >> 8, 24, 0x20])
    fd, path = tempfile.mkstemp(prefix="rockstep-terrain-", suffix=".tga")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(header)
            f.write(np.ascontiguousarray(rgb[..., ::-1], dtype=np.uint8).tobytes())
        tex_id = pb.loadTexture(path, physicsClientId=world.client)
    finally:
        os.unlink(path)
    pb.changeVisualShape(world.terrain_id, -1, textureUniqueId=tex_id, rgbaColor=[1, 1, 1, 1],
                         physicsClientId=world.client)
    return tex_id


class SimStereoCamera(StereoCamera):
    def __init__(self, world: SimWorld, intrinsics: CameraIntrinsics, T_body_cam: np.ndarray,
                 baseline_m: float = 0.06, min_range_m: float = 0.08, max_range_m: float = 1.2,
                 mode: str = "ideal"):
        super().__init__()
        if mode not in MODES:
            raise ValueError(f"SimStereoCamera mode {mode!r}: expected one of {MODES}")
        self.world = world
        self.intrinsics = intrinsics
        self.T_body_cam = np.asarray(T_body_cam, float)
        self.baseline_m = baseline_m
        self.mode = mode
        self.near, self.far = min_range_m * 0.5, max_range_m * 1.5
        self.min_range_m, self.max_range_m = min_range_m, max_range_m
        self._proj = projection_matrix(intrinsics, self.near, self.far)
        if mode == "rendered":
            apply_terrain_texture(world)

    def _grab(self, timeout_s: float) -> StereoFrame | None:
        w = self.world
        return self.frame_at(w.base_pose().matrix, w.t)

    def frame_at(self, T_world_body: np.ndarray, t_s: float = 0.0) -> StereoFrame:
        """The frame the camera would take with the body at T_world_body."""
        T_wc = np.asarray(T_world_body, float) @ self.T_body_cam
        frame = StereoFrame(t_s=t_s, intrinsics=self.intrinsics, T_body_cam=self.T_body_cam.copy(),
                            baseline_m=self.baseline_m)
        if self.mode == "ideal":
            frame.depth_m = self.render_depth(T_wc)
        else:
            T_wr = T_wc.copy()
            T_wr[:3, 3] += self.baseline_m * T_wc[:3, 0]     # right camera: +x of the left one
            frame.left = self.render_grey(T_wc)
            frame.right = self.render_grey(T_wr)
        return frame

    def _view(self, T_world_cam: np.ndarray) -> list:
        eye = T_world_cam[:3, 3]
        fwd = T_world_cam[:3, 2]
        up = -T_world_cam[:3, 1]
        return pb.computeViewMatrix(eye.tolist(), (eye + fwd).tolist(), up.tolist())

    def render_depth(self, T_world_cam: np.ndarray) -> np.ndarray:
        """Metric depth along the optical axis (H, W) float32, NaN outside the valid range."""
        K = self.intrinsics
        _, _, _, zbuf, _ = pb.getCameraImage(K.width, K.height, self._view(T_world_cam), self._proj,
                                             renderer=pb.ER_TINY_RENDERER,
                                             flags=pb.ER_NO_SEGMENTATION_MASK,
                                             physicsClientId=self.world.client)
        zbuf = np.asarray(zbuf, dtype=np.float64).reshape(K.height, K.width)
        depth = self.far * self.near / (self.far - (self.far - self.near) * zbuf)
        depth[(depth < self.min_range_m) | (depth > self.max_range_m)] = np.nan
        return depth.astype(np.float32)

    def render_grey(self, T_world_cam: np.ndarray) -> np.ndarray:
        """(H, W) uint8 luminance of the textured scene; diffuse light only, so that both
        cameras of the pair see the same brightness (no view-dependent specular)."""
        K = self.intrinsics
        _, _, rgba, _, _ = pb.getCameraImage(K.width, K.height, self._view(T_world_cam), self._proj,
                                             renderer=pb.ER_TINY_RENDERER,
                                             flags=pb.ER_NO_SEGMENTATION_MASK,
                                             lightDirection=[0.4, 0.3, 1.0], shadow=0,
                                             lightAmbientCoeff=0.6, lightDiffuseCoeff=0.5,
                                             lightSpecularCoeff=0.0,
                                             physicsClientId=self.world.client)
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(K.height, K.width, 4)[..., :3]
        return np.ascontiguousarray(
            (0.299 * rgb[..., 0] + 0.587 * rgb[..., 1] + 0.114 * rgb[..., 2]).astype(np.uint8))
