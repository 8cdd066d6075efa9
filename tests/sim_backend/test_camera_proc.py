"""The camera render process gives exactly the in-process camera's frames, off the control thread."""
import math
import os
import signal
import time
from multiprocessing import shared_memory

import numpy as np
import pytest

from firmware_iface.camera import CameraIntrinsics
from firmware_iface.errors import CameraError

W, H = 160, 120


@pytest.fixture(scope="module")
def world():
    from control.standup import REST_Q
    from sim_backend.terrain import build_course
    from sim_backend.world import SimWorld
    w = SimWorld(build_course("rocks", 1, 0.04, 0.01))
    q = np.array(REST_Q, float)
    q[1] -= 0.9          # FL hip pitched forward: its leg is in the camera's view
    w.reset_robot(q, (0.0, 0.0, w.rest_height(REST_Q) + 0.02))
    w.step(20)
    yield w
    w.close()


def slot(nbytes):
    shm = shared_memory.SharedMemory(create=True, size=nbytes)
    return shm, {"depth": 0, "left": W * H * 4, "right": W * H * 5}


@pytest.mark.parametrize("mode", ["ideal", "rendered"])
def test_process_frames_equal_the_in_process_camera_and_the_tick_does_not_wait(world, mode):
    from sim_backend.camera import SimStereoCamera, mount_transform
    from sim_backend.camera_proc import SimCameraProcess
    intr = CameraIntrinsics.from_fov(W, H, math.radians(62))
    T_bc = mount_transform((0.13, 0.0, 0.03), 40.0)
    shm, offsets = slot(W * H * 6)
    proc = SimCameraProcess(world, intr, T_bc, mode=mode, timeout_s=5.0, nice=3)
    try:
        with proc:
            proc.attach(shm.name, offsets)
            # below the control loop's priority
            assert os.getpriority(os.PRIO_PROCESS, proc.pid) == min(os.getpriority(os.PRIO_PROCESS, 0) + 3, 19)
            inline = SimStereoCamera(world, intr, T_bc, mode=mode).open()
            ref = inline.grab()
            assert proc.trigger(1.25)
            assert proc.poll() is None              # the trigger returns before the render is done
            assert not proc.trigger(1.3)            # one capture in flight
            frame = proc.wait()
            assert frame.t_s == 1.25 and proc.frames == 1 and not proc.busy
            if mode == "ideal":
                assert frame.left is None
                # the robot's own leg is in the picture, in both
                assert np.isnan(ref.depth_m).mean() < 0.5 and np.nanmin(ref.depth_m) < 0.12
                np.testing.assert_array_equal(frame.depth_m, ref.depth_m)
                # rendered straight into the slot
                np.testing.assert_array_equal(np.ndarray((H, W), np.float32, buffer=shm.buf), ref.depth_m)
            else:
                assert frame.depth_m is None
                np.testing.assert_array_equal(frame.left, ref.left)
                np.testing.assert_array_equal(frame.right, ref.right)
            frame = None
            if mode == "ideal":
                # a dead renderer is reported, and comes back after a restart
                os.kill(proc.pid, signal.SIGKILL)
                proc._proc.join(5)
                assert proc.health() == "dead"
                assert not proc.trigger(2.0)
                proc.restart(wait=True)
                assert proc.trigger(2.0)
                again = proc.wait()
                np.testing.assert_array_equal(again.depth_m, ref.depth_m)
                assert proc.restarts == 1
                again = None
    finally:
        shm.close()
        shm.unlink()


def test_render_process_death_mid_capture_raises_camera_error(world):
    from sim_backend.camera import mount_transform
    from sim_backend.camera_proc import SimCameraProcess
    intr = CameraIntrinsics.from_fov(W, H, math.radians(62))
    shm, offsets = slot(W * H * 6)
    proc = SimCameraProcess(world, intr, mount_transform((0.13, 0.0, 0.03), 40.0), timeout_s=5.0)
    try:
        with proc:
            proc.attach(shm.name, offsets)
            proc._req_w.send(("stall",))           # not a frame: the renderer dies on it
            assert proc.trigger(0.0)
            with pytest.raises(CameraError):
                deadline = time.monotonic() + 10
                while time.monotonic() < deadline:
                    proc.poll()
                    time.sleep(0.01)
            assert not proc.busy
    finally:
        shm.close()
        shm.unlink()


def test_terrain_tiles_render_the_heightfields_depth_and_culling_changes_no_pixel(world):
    """The ideal camera renders visual-only tiles of the heightfield's own triangles in a
    private copy of the world, showing only tiles that may enter the view: depth within 10 um
    of the whole heightfield's, the same valid pixels, and exactly the image with every tile
    shown. The physics world gets no bodies."""
    import pybullet as pb

    from sim_backend.camera import SimStereoCamera, mount_transform
    intr = CameraIntrinsics.from_fov(W, H, math.radians(62))
    T_bc = mount_transform((0.12, 0.0, 0.02), 35.0)
    bodies = pb.getNumBodies(physicsClientId=world.client)
    tiled = SimStereoCamera(world, intr, T_bc, tiles=True).open()
    whole = SimStereoCamera(world, intr, T_bc, tiles=False)
    assert pb.getNumBodies(physicsClientId=world.client) == bodies
    try:
        T = world.base_pose().matrix
        for dx, yaw in ((0.0, 0.0), (0.25, 0.3), (0.5, -0.5)):
            Tb = T.copy()
            c, s = math.cos(yaw), math.sin(yaw)
            Tb[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ T[:3, :3]
            Tb[0, 3] += dx
            d = tiled.frame_at(Tb).depth_m
            ref = whole.frame_at(Tb).depth_m
            shown = tiled._tiles.shown
            assert 0 < shown.sum() < 0.6 * shown.size, shown.sum()
            ok = np.isfinite(ref)
            assert ok.sum() > 0.5 * ok.size
            assert np.array_equal(np.isfinite(d), ok)
            assert np.abs(d[ok] - ref[ok]).max() < 1e-5
            tiled._tiles.show(np.ones(shown.size, bool))
            T_wc = Tb @ tiled.T_body_cam
            _, _, _, zbuf, _ = pb.getCameraImage(W, H, tiled._view(T_wc), tiled._proj,
                                                 renderer=pb.ER_TINY_RENDERER,
                                                 flags=pb.ER_NO_SEGMENTATION_MASK,
                                                 physicsClientId=tiled._render_world.client)
            full = tiled.far * tiled.near / (tiled.far - (tiled.far - tiled.near) *
                                             np.asarray(zbuf, float).reshape(H, W))
            full[(full < tiled.min_range_m) | (full > tiled.max_range_m)] = np.nan
            assert np.array_equal(full.astype(np.float32), d, equal_nan=True)
    finally:
        tiled.close()


def test_textured_tiles_give_the_whole_heightfields_pair_bit_for_bit(world):
    """The render process's pair, from textured tiles (the heightfield's own triangles, normals
    and uvs) with most of them hidden, is pixel for pixel the pair the in-process camera renders
    from the whole textured heightfield, the robot's leg in view included."""
    import pybullet as pb

    from sim_backend.camera import SimStereoCamera, mount_transform
    from sim_backend.world import SimWorld
    intr = CameraIntrinsics.from_fov(W, H, math.radians(62))
    T_bc = mount_transform((0.13, 0.0, 0.03), 40.0)
    own = SimWorld(world.terrain, limits=world.limits)      # a world that only renders
    pos, quat = pb.getBasePositionAndOrientation(world.robot, physicsClientId=world.client)
    own.reset_robot(world.joint_state()[0], pos, quat)
    tiled = SimStereoCamera(own, intr, T_bc, mode="rendered", own_world=True).open()
    whole = SimStereoCamera(world, intr, T_bc, mode="rendered").open()
    try:
        assert tiled._tiles is not None and tiled._tiles.textured and whole._tiles is None
        T = world.base_pose().matrix
        for dx, dy, yaw, pitch in ((0.0, 0.0, 0.0, 0.0), (0.3, 0.1, 0.3, 0.1), (0.6, -0.1, -0.5, -0.15)):
            Tb = T.copy()
            c, s = math.cos(yaw), math.sin(yaw)
            cp, sp = math.cos(pitch), math.sin(pitch)
            Tb[:3, :3] = (np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
                          @ np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]]) @ T[:3, :3])
            Tb[:2, 3] += (dx, dy)
            a, b = tiled.frame_at(Tb), whole.frame_at(Tb)
            shown = tiled._tiles.shown
            assert 0 < shown.sum() < shown.size, shown.sum()
            assert 40 < a.left.std() and np.mean(a.left == 255) < 0.5     # a textured view
            np.testing.assert_array_equal(a.left, b.left)
            np.testing.assert_array_equal(a.right, b.right)
    finally:
        tiled.close()
        whole.close()
        own.close()


def test_a_calibrated_pair_from_the_process_equals_the_in_process_one(world):
    """A sensor model (distortion, noise, gain) gives the same rectified frames, and the same
    rectified geometry on the parent's side, from the render process as inline."""
    from perception.stereo import StereoCalibration
    from sim_backend.camera import SensorModel, SimStereoCamera, mount_transform
    from sim_backend.camera_proc import SimCameraProcess
    intr = CameraIntrinsics.from_fov(W, H, math.radians(62))
    T_bc = mount_transform((0.13, 0.0, 0.03), 40.0)
    calib = StereoCalibration(intr.K, np.array([-0.2, 0.05, 0, 0, 0]), intr.K.copy(),
                              np.array([-0.2, 0.05, 0, 0, 0]), np.eye(3), np.array([-0.06, 0, 0]),
                              (W, H))
    sensor = SensorModel(calib, noise_grey=2.0, right_gain=1.05, seed=4)
    shm, offsets = slot(W * H * 6)
    proc = SimCameraProcess(world, intr, T_bc, mode="rendered", timeout_s=5.0, sensor=sensor)
    try:
        with proc:
            proc.attach(shm.name, offsets)
            ref = SimStereoCamera(world, intr, T_bc, mode="rendered", sensor=sensor).open().grab()
            assert proc.trigger(0.5)
            frame = proc.wait()
            np.testing.assert_array_equal(frame.left, ref.left)
            np.testing.assert_array_equal(frame.right, ref.right)
            assert frame.intrinsics == ref.intrinsics and frame.baseline_m == ref.baseline_m
            np.testing.assert_array_equal(frame.T_body_cam, ref.T_body_cam)
            assert not np.allclose(frame.T_body_cam, T_bc) or frame.intrinsics != intr
            frame = None
    finally:
        shm.close()
        shm.unlink()
