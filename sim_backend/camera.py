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
from dataclasses import dataclass

import numpy as np
import pybullet as pb

from firmware_iface.camera import CameraIntrinsics, StereoCamera, StereoFrame, mount_transform  # noqa: F401 (re-exported)
from sim_backend.world import SimWorld

MODES = ("ideal", "rendered")


@dataclass(frozen=True)
class SensorModel:
    """The rendered pair as a real stereo head delivers it, before the host rectifies it:
    `calibration` (a perception.stereo.StereoCalibration) gives both physical cameras'
    intrinsics, lens distortion and the right camera's pose; each image gets Gaussian sensor
    noise of noise_grey, the right one a gain and offset difference. None: a pinhole pair."""

    calibration: object | None = None
    noise_grey: float = 0.0
    right_gain: float = 1.0
    right_offset_grey: float = 0.0
    seed: int = 0


class PhysicalPair:
    """Renders the physical (distorted) pair of a calibration from pinhole renders, then
    rectifies it with perception.stereo.Rectifier, the code the robot's OpenCVStereoCamera
    runs. Only the rectified geometry (intrinsics, the rectified left camera on the body,
    baseline) leaves it."""

    # pinhole renders cover this much more than the physical image on every side: barrel
    # distortion shows a physical camera more than its pinhole field of view
    MARGIN = 0.15

    def __init__(self, sensor: SensorModel, T_body_cam: np.ndarray):
        from perception.stereo import Rectifier   # the robot's own rectification
        import cv2
        c = sensor.calibration
        self.sensor = sensor
        self.rectifier = Rectifier(c)
        w, h = c.image_size
        mw, mh = int(round(self.MARGIN * w)), int(round(self.MARGIN * h))
        self.maps, self.render_K = [], []
        for K, D in ((c.K1, c.D1), (c.K2, c.D2)):
            Kr = CameraIntrinsics(w + 2 * mw, h + 2 * mh, float(K[0, 0]), float(K[1, 1]),
                                  float(K[0, 2]) + mw, float(K[1, 2]) + mh)
            v, u = np.mgrid[0:h, 0:w].astype(np.float64)
            n = cv2.undistortPoints(np.stack([u.ravel(), v.ravel()], -1).reshape(-1, 1, 2), K, D)
            n = n.reshape(h, w, 2)
            self.maps.append(((Kr.fx * n[..., 0] + Kr.cx).astype(np.float32),
                              (Kr.fy * n[..., 1] + Kr.cy).astype(np.float32)))
            self.render_K.append(Kr)
        # camera 2 in camera 1's frame: OpenCV's R, T map camera-1 points to camera 2
        self.T_left_right = np.eye(4)
        self.T_left_right[:3, :3] = c.R.T
        self.T_left_right[:3, 3] = -c.R.T @ c.T.reshape(3)
        self.T_body_cam = np.asarray(T_body_cam, float) @ self.rectifier.T_left_rect
        self.intrinsics = self.rectifier.intrinsics
        self.baseline_m = self.rectifier.baseline_m
        self._rng = np.random.default_rng(sensor.seed)

    def images(self, render, T_world_left: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """render(T_world_cam, K) -> grey pinhole image; returns the rectified (left, right)."""
        import cv2
        s = self.sensor
        out = []
        for k, T in enumerate((T_world_left, T_world_left @ self.T_left_right)):
            img = cv2.remap(render(T, self.render_K[k]), *self.maps[k], cv2.INTER_LINEAR)
            g = img.astype(np.float32)
            if k == 1:
                g = s.right_gain * g + s.right_offset_grey
            if s.noise_grey > 0:
                g += self._rng.normal(0.0, s.noise_grey, g.shape).astype(np.float32)
            out.append(np.clip(np.rint(g), 0, 255).astype(np.uint8))
        return self.rectifier.rectify(*out)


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


def load_terrain_texture(world: SimWorld, texture: np.ndarray | None = None) -> int:
    """Load the terrain's albedo texture into the world's client (written once as an uncompressed
    TGA, a format pybullet's loader reads without extra libraries); its texture id."""
    tex = rock_texture() if texture is None else texture
    rgb = np.repeat(tex[..., None], 3, axis=2) if tex.ndim == 2 else tex
    h, w = rgb.shape[:2]
    header = bytes([0, 0, 2, 0, 0, 0, 0, 0, 0, 0, 0, 0, w & 255, w >> 8, h & 255, h >> 8, 24, 0x20])
    fd, path = tempfile.mkstemp(prefix="rockstep-terrain-", suffix=".tga")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(header)
            f.write(np.ascontiguousarray(rgb[..., ::-1], dtype=np.uint8).tobytes())
        return pb.loadTexture(path, physicsClientId=world.client)
    finally:
        os.unlink(path)


def apply_terrain_texture(world: SimWorld, texture: np.ndarray | None = None) -> int:
    """Give the terrain body (its heightfield) the albedo texture."""
    tex_id = load_terrain_texture(world, texture)
    pb.changeVisualShape(world.terrain_id, -1, textureUniqueId=tex_id, rgbaColor=[1, 1, 1, 1],
                         physicsClientId=world.client)
    return tex_id


def heightfield_visual(terrain, i0: int, i1: int, j0: int, j1: int):
    """The triangles pybullet draws for cells [i0, i1) x [j0, j1) of the terrain's heightfield
    (sim_backend.world's), as (vertices (n, 3), flat normals (n, 3), texture uvs (n, 2)), three
    unshared vertices a triangle, in the heightfield body's frame: the same values in the same
    order and vertex order, so TinyRenderer rasterises and textures them exactly as it does the
    heightfield. (Bullet's btHeightfieldTerrainShape with its winding flipped, and pybullet's
    visual of it: heights as float32 about the middle of their range, one flat normal a triangle,
    uvs from the float vertex over the shape's bounds.)"""
    H = np.asarray(terrain.heights, np.float32).astype(np.float64)
    nx, ny = H.shape
    mid = 0.5 * (H.min() + H.max())
    c = terrain.cell_m
    hx, hy = 0.5 * (nx - 1) * c, 0.5 * (ny - 1) * c
    jj, ii = np.meshgrid(np.arange(j0, j1), np.arange(i0, i1), indexing="ij")   # x fastest
    ii, jj = ii.ravel(), jj.ravel()

    def v(i, j):
        return np.stack([(-0.5 * (nx - 1) + i) * c, (-0.5 * (ny - 1) + j) * c, H[i, j] - mid], -1)

    tris = np.stack([v(ii + 1, jj), v(ii, jj + 1), v(ii, jj),
                     v(ii + 1, jj + 1), v(ii, jj + 1), v(ii + 1, jj)], 1).reshape(-1, 3, 3)
    n = np.cross(tris[:, 0] - tris[:, 1], tris[:, 0] - tris[:, 2])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    V = tris.reshape(-1, 3)
    Vf = V.astype(np.float32).astype(np.float64)
    uv = np.stack([1.0 - (Vf[:, 0] + hx) / (2 * hx), 1.0 - (Vf[:, 1] + hy) / (2 * hy)], -1)
    return V, np.repeat(n, 3, axis=0), uv


class TerrainTiles:
    """The terrain as visual-only mesh tiles, shown only where they may enter the view.

    TinyRenderer transforms and clips every triangle of every visible shape: the whole-board
    heightfield (481 x 201 cells, 190 k triangles) costs ~50 ms a frame although the camera sees
    a fifth of it. The tiles carry the heightfield's own triangles, and each frame hides (alpha 0:
    not drawn) the tiles whose bounding box lies wholly outside one side of the view frustum,
    nearer than the near plane or beyond `far_m` (the ideal camera passes its valid range,
    whose pixels are invalid anyway; the textured pair the far plane, beyond which nothing is
    drawn): the image is exactly that of all tiles shown. The heightfield's own visual is hidden.
    The tiles change the physics of the world they are in (measured: pybullet's stepping differs
    with them), so they go only into a world that only renders.

    Untextured (the ideal depth camera): vertices in world coordinates (measured: depth within
    4 um of the heightfield's). textured (a texture id of the world's client, the rendered
    pair): heightfield_visual's exact triangles, normals and uvs in the heightfield body's frame
    at its pose, so each tile's pixels are the heightfield's own, bit for bit (tested). Each
    textured tile holds its own copy of the texture in TinyRenderer (2048 x 1024 RGB, 6 MB), so
    those tiles are larger."""

    def __init__(self, world: SimWorld, tile_cells: int | None = None, texture_id: int | None = None):
        t = world.terrain
        H = np.asarray(t.heights, float)
        nx, ny = H.shape
        self.client = world.client
        self.textured = texture_id is not None
        tile_cells = tile_cells or (64 if self.textured else 16)
        self.color = [1, 1, 1] if self.textured else [0.62, 0.55, 0.47]
        base = np.array(pb.getBasePositionAndOrientation(world.terrain_id, physicsClientId=self.client)[0])
        self.bodies, boxes = [], []
        starts = [(i0, j0) for i0 in range(0, nx - 1, tile_cells) for j0 in range(0, ny - 1, tile_cells)]
        if self.textured:
            # the heightfield's order (j-major, x fastest): of two triangles that share an edge,
            # the same one is drawn last (and takes a pixel on the edge)
            starts.sort(key=lambda ij: (ij[1], ij[0]))
        for i0, j0 in starts:
            i1, j1 = min(i0 + tile_cells, nx - 1), min(j0 + tile_cells, ny - 1)
            if self.textured:
                V, N, uv = heightfield_visual(t, i0, i1, j0, j1)
                vs = pb.createVisualShape(pb.GEOM_MESH, vertices=V.tolist(),
                                          indices=list(range(len(V))), normals=N.tolist(),
                                          uvs=uv.tolist(), rgbaColor=[1, 1, 1, 1],
                                          physicsClientId=self.client)
                body = pb.createMultiBody(0, -1, vs, basePosition=base.tolist(),
                                          physicsClientId=self.client)
                pb.changeVisualShape(body, -1, textureUniqueId=texture_id, rgbaColor=[1, 1, 1, 1],
                                     physicsClientId=self.client)
                V = V + base
            else:
                ii, jj = np.meshgrid(np.arange(i0, i1 + 1), np.arange(j0, j1 + 1), indexing="ij")
                V = np.stack([t.origin_xy[0] + ii * t.cell_m, t.origin_xy[1] + jj * t.cell_m,
                              H[ii, jj]], -1).reshape(-1, 3)
                m = j1 - j0 + 1
                a, b = np.meshgrid(np.arange(i1 - i0), np.arange(j1 - j0), indexing="ij")
                v00 = (a * m + b).ravel()
                v01, v10, v11 = v00 + 1, v00 + m, v00 + m + 1
                # the heightfield's diagonal (x, j + 1)-(x + 1, j), wound to face up
                idx = np.stack([v00, v10, v01, v10, v11, v01], 1).ravel()
                vs = pb.createVisualShape(pb.GEOM_MESH, vertices=V.tolist(), indices=idx.tolist(),
                                          rgbaColor=self.color + [1], physicsClientId=self.client)
                body = pb.createMultiBody(0, -1, vs, physicsClientId=self.client)
            self.bodies.append(body)
            lo, hi = V.min(axis=0), V.max(axis=0)
            boxes.append([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                          for z in (lo[2], hi[2])])
        self.corners = np.array(boxes)               # (tiles, 8, 3) world
        self.shown = np.ones(len(self.bodies), bool)
        pb.changeVisualShape(world.terrain_id, -1, rgbaColor=[1, 1, 1, 0], physicsClientId=self.client)

    def visible(self, T_world_cam: np.ndarray, K: CameraIntrinsics, near_m: float,
                far_m: float) -> np.ndarray:
        """Tiles not wholly outside one plane of the frustum (pixel edges, a pixel of slack)."""
        R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
        P = (self.corners - t) @ R                   # camera frame: x right, y down, z forward
        x, y, z = P[..., 0], P[..., 1], P[..., 2]
        out = ((z < near_m).all(1) | (z > far_m).all(1)
               | (K.fx * x + (K.cx + 1.0) * z < 0).all(1)
               | (K.fx * x + (K.cx - K.width - 1.0) * z > 0).all(1)
               | (K.fy * y + (K.cy + 1.0) * z < 0).all(1)
               | (K.fy * y + (K.cy - K.height - 1.0) * z > 0).all(1))
        return ~out

    def show(self, visible: np.ndarray) -> None:
        for k in np.flatnonzero(visible != self.shown):
            pb.changeVisualShape(self.bodies[k], -1, rgbaColor=self.color + [float(visible[k])],
                                 physicsClientId=self.client)
        self.shown = visible.copy()


class SimStereoCamera(StereoCamera):
    """own_world: `world` exists only to render this camera (the render process's), so the
    terrain tiles go into it (the rendered pair's are textured: the same images as the whole
    heightfield's, bit for bit, for ~0.65 of the CPU time, at ~0.5 GB and a few seconds at the
    start); otherwise an ideal-depth camera renders from a private copy of the world (terrain
    and robot, posed from `world` at each frame), leaving `world`'s physics untouched, and a
    rendered pair from `world`'s whole heightfield (in lockstep the render's time is not
    latency: a private copy would cost more at the start than it saves). tiles=False renders
    the whole heightfield. ideal_left: ideal frames carry the textured left image too (the
    depth stays ideal), for visual odometry."""

    def __init__(self, world: SimWorld, intrinsics: CameraIntrinsics, T_body_cam: np.ndarray,
                 baseline_m: float = 0.06, min_range_m: float = 0.08, max_range_m: float = 1.2,
                 mode: str = "ideal", tiles: bool = True, own_world: bool = False,
                 ideal_left: bool = False, sensor: SensorModel | None = None):
        super().__init__()
        if mode not in MODES:
            raise ValueError(f"SimStereoCamera mode {mode!r}: expected one of {MODES}")
        self.world = world
        self.intrinsics = intrinsics
        self.T_body_cam = np.asarray(T_body_cam, float)
        self.baseline_m = baseline_m
        self.mode = mode
        # a rendered pair through a calibration's distortion and the robot's rectification:
        # frames carry the rectified geometry, as a real camera's do
        self.physical = None
        if sensor is not None and mode == "rendered" and sensor.calibration is not None:
            self.physical = PhysicalPair(sensor, self.T_body_cam)
            self.intrinsics = self.physical.intrinsics
            self.T_body_cam = self.physical.T_body_cam
            self.baseline_m = self.physical.baseline_m
            self._T_body_physical = np.asarray(T_body_cam, float)
        self.near, self.far = min_range_m * 0.5, max_range_m * 1.5
        self.min_range_m, self.max_range_m = min_range_m, max_range_m
        self._proj = projection_matrix(intrinsics, self.near, self.far)
        self._render_world, self._tiles = world, None
        self._private = mode == "ideal" and tiles and not own_world
        # ideal depth with the textured left image beside it (for visual odometry)
        self.ideal_left = ideal_left and mode == "ideal"
        if mode == "rendered" and tiles and own_world:
            self._tiles = TerrainTiles(world, texture_id=load_terrain_texture(world))
        elif mode == "rendered" or self.ideal_left:
            apply_terrain_texture(world)
        elif tiles:
            self._prepare()

    def _prepare(self) -> None:
        if self._private:
            self._render_world = SimWorld(self.world.terrain, limits=self.world.limits)
        self._tiles = TerrainTiles(self._render_world)

    def _close(self) -> None:
        if self._private and self._render_world is not self.world:
            self._render_world.close()
            self._render_world, self._tiles = self.world, None

    def _grab(self, timeout_s: float) -> StereoFrame | None:
        w = self.world
        return self.frame_at(w.base_pose().matrix, w.t)

    def frame_at(self, T_world_body: np.ndarray, t_s: float = 0.0) -> StereoFrame:
        """The frame the camera would take with the body at T_world_body."""
        T_wc = np.asarray(T_world_body, float) @ self.T_body_cam
        if self._private and self._tiles is None:
            self._prepare()                  # closed and used again
        rw = self._render_world
        if rw is not self.world:
            # the private copy's robot where the physics robot is (its legs may be in view)
            pos, quat = pb.getBasePositionAndOrientation(self.world.robot, physicsClientId=self.world.client)
            rw.reset_robot(self.world.joint_state()[0], pos, quat)
        frame = StereoFrame(t_s=t_s, intrinsics=self.intrinsics, T_body_cam=self.T_body_cam.copy(),
                            baseline_m=self.baseline_m)
        if self.mode == "ideal":
            frame.depth_m = self.render_depth(T_wc)
            if self.ideal_left:
                frame.left = self.render_grey(T_wc)
        elif self.physical is not None:
            T_wl = np.asarray(T_world_body, float) @ self._T_body_physical
            frame.left, frame.right = self.physical.images(self.render_grey, T_wl)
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
        if self._tiles is not None:
            self._tiles.show(self._tiles.visible(T_world_cam, K, self.near, self.max_range_m))
        _, _, _, zbuf, _ = pb.getCameraImage(K.width, K.height, self._view(T_world_cam), self._proj,
                                             renderer=pb.ER_TINY_RENDERER,
                                             flags=pb.ER_NO_SEGMENTATION_MASK,
                                             physicsClientId=self._render_world.client)
        zbuf = np.asarray(zbuf, dtype=np.float64).reshape(K.height, K.width)
        depth = self.far * self.near / (self.far - (self.far - self.near) * zbuf)
        depth[(depth < self.min_range_m) | (depth > self.max_range_m)] = np.nan
        return depth.astype(np.float32)

    def render_grey(self, T_world_cam: np.ndarray, K: CameraIntrinsics | None = None) -> np.ndarray:
        """(H, W) uint8 luminance of the textured scene; diffuse light only, so that both
        cameras of the pair see the same brightness (no view-dependent specular). K: a pinhole
        camera other than the frames' (PhysicalPair's renders)."""
        proj = self._proj
        if K is None:
            K = self.intrinsics
        else:
            proj = projection_matrix(K, self.near, self.far)
        client = self.world.client
        if self._tiles is not None and self._tiles.textured:
            self._tiles.show(self._tiles.visible(T_world_cam, K, self.near, self.far))
            client = self._render_world.client
        _, _, rgba, _, _ = pb.getCameraImage(K.width, K.height, self._view(T_world_cam), proj,
                                             renderer=pb.ER_TINY_RENDERER,
                                             flags=pb.ER_NO_SEGMENTATION_MASK,
                                             lightDirection=[0.4, 0.3, 1.0], shadow=0,
                                             lightAmbientCoeff=0.6, lightDiffuseCoeff=0.5,
                                             lightSpecularCoeff=0.0,
                                             physicsClientId=client)
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(K.height, K.width, 4)[..., :3]
        return np.ascontiguousarray(
            (0.299 * rgb[..., 0] + 0.587 * rgb[..., 1] + 0.114 * rgb[..., 2]).astype(np.uint8))
