"""The real stereo camera wired from [camera] kind = "opencv", with real OpenCV parts: a
side-by-side MJPG video of a textured ground plane (written by cv2.VideoWriter) is the capture
device, with a calibration YAML that matches it; frames travel the capture path the hardware
rig uses (a grab thread into a shared-memory frame slot) and become a height map."""
import subprocess
import sys
import time
from multiprocessing import shared_memory
from pathlib import Path

import cv2
import numpy as np
import pytest

from firmware_iface.camera import mount_transform
from firmware_iface.errors import CameraError
from perception.camera import OpenCVStereoCamera
from perception.stereo import StereoCalibration
from runtime import app, config
from runtime.capture import ThreadedCapture, slot_views
from runtime.perception_proc import FrameSpec, Job, MapSpec
from tests.perception.test_stereo import B, F, H, W, ideal_calibration, synthetic_pair

ROOT = Path(__file__).resolve().parents[2]
BODY_Z_M = 0.14          # the body's height over the ground plane at the capture


def plane_disparity(T_body_cam: np.ndarray):
    """Disparity per image row of the ground plane z = 0 seen by a camera at T_body_cam on a
    level body BODY_Z_M above it (no roll: the disparity depends on the row only)."""
    R, t = T_body_cam[:3, :3], T_body_cam[:3, 3]
    n_cam = R.T @ np.array([0.0, 0.0, 1.0])       # world up in camera axes
    h_m = BODY_Z_M + t[2]                           # camera centre over the ground
    cy = (H - 1) / 2
    # ground points X (camera frame) satisfy n·X = -h; X = z (u-cx, v-cy, f)/f
    return lambda v: (-F * B * (n_cam[1] * (v - cy) / F + n_cam[2]) / h_m).astype(np.float32)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    d = tmp_path_factory.mktemp("cam")
    calib_path = d / "stereo.yaml"
    ideal_calibration().save(calib_path)
    cfg0 = config.load(None)
    T_body_cam = mount_transform(cfg0.camera.mount_xyz_m, cfg0.camera.mount_pitch_deg)
    video = d / "sbs.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (2 * W, H))
    assert writer.isOpened()
    for k in range(12):
        left, right, _ = synthetic_pair(plane_disparity(T_body_cam), seed=k % 3)
        writer.write(cv2.cvtColor(np.hstack([left, right]), cv2.COLOR_GRAY2BGR))
    writer.release()
    cfg = config.override(cfg0, driver__kind="serial", driver__port="/dev/rockstep-test-no-hub",
                          camera__kind="opencv", camera__calibration=str(calib_path),
                          camera__device=str(video), camera__timeout_s=0.5, loop__clock="wall",
                          perception__mode="no-fill")
    return cfg, d


def test_hardware_rig_camera_from_config_grabs_frames_that_map_the_plane(scene):
    from perception.worker import OnboardPipeline
    from runtime.assembly import pipeline_kwargs

    cfg, _ = scene
    rig = app.build_hw_rig(cfg)       # the driver is built, not opened: no hub needed
    cam = rig.camera
    assert isinstance(cam, OpenCVStereoCamera) and cam.intrinsics.width == W
    cam.open()
    # the camera's own stamps: the receive time of each newer frame (the file plays at 30 fps;
    # a reader the shared machine stalls delivers late and then close together, seen: gaps of
    # 0.27 and 0.0015 s, so only order and recency are checked)
    stamps = [cam.grab().t_s for _ in range(3)]
    assert all(a < b for a, b in zip(stamps, stamps[1:])) and stamps[-1] - stamps[0] < 1.0, stamps
    assert abs(stamps[-1] - time.monotonic()) < 0.5
    # the real rig's capture path: a grab thread writing into the worker's frame slot, the
    # frame stamped with the tick time of its trigger (the pose estimate's time)
    capture = app.build_capture(cfg, cam)
    assert isinstance(capture, ThreadedCapture)
    spec = FrameSpec(cfg.camera.height, cfg.camera.width)
    shm = shared_memory.SharedMemory(create=True, size=spec.nbytes)
    try:
        capture.attach(shm.name, spec.offsets)
        seqs = []
        for k in range(3):
            assert capture.trigger(10.0 + k)
            f = capture.wait(2.0)
            assert f is not None and f.t_s == 10.0 + k
            seqs.append(f.seq)
        assert seqs == sorted(set(seqs))
        ts = [12.0]
        # the frame's images are the slot's (the worker maps the same shared memory)
        slot = slot_views(shm.buf, spec.offsets, (H, W))
        assert f.depth_m is None and np.array_equal(slot["left"], f.left) and f.left.std() > 10
        slot = None
        # the worker's pipeline, in this process (no Fill-Terrain: no library needed)
        mspec = MapSpec((200, 160), 0.005, (0.1, -0.4))
        kw = pipeline_kwargs(cfg, None)
        pipe = OnboardPipeline(mspec, **kw)
        pose = np.eye(4)
        pose[2, 3] = BODY_Z_M
        job = Job(1, ts[-1], pose, f.intrinsics.K, f.T_body_cam, f.baseline_m, False, True)
        out = pipe.process(job, left=f.left, right=f.right)
        h = pipe.map.heights[np.isfinite(pipe.map.heights)]
        f = None
    finally:
        capture.close()
        rig.close()
        shm.close()
        shm.unlink()
    assert out.accepted
    # stated: the plane seen through MJPG, rectification and SGBM lies at z = 0 with a median
    # height error under 1 mm and 95 % of the cells within 3 mm, over at least 4000 cells
    # (measured: 5590 cells, median 0.12 mm, 95th percentile 1.17 mm)
    assert h.size > 4000, h.size
    assert abs(np.median(h)) < 0.001 and np.percentile(np.abs(h), 95) < 0.003, \
        (np.median(h), np.percentile(np.abs(h), 95))


def test_bad_calibration_and_missing_device_are_clear_errors(scene, tmp_path):
    cfg, d = scene
    with pytest.raises(config.ConfigError, match=r"\[camera\] calibration.*no such calibration"):
        app.build_hw_rig(config.override(cfg, camera__calibration=str(tmp_path / "none.yaml")))
    bad = tmp_path / "bad.yaml"
    bad.write_text("%YAML:1.0\n---\nK1: 3\n")
    with pytest.raises(config.ConfigError, match=r"\[camera\] calibration.*K1 is not a matrix"):
        app.check_camera(config.override(cfg, camera__calibration=str(bad)))
    with pytest.raises(config.ConfigError, match=r"\[camera\] calibration: kind = 'opencv'"):
        app.check_camera(config.override(cfg, camera__calibration=""))
    with pytest.raises(config.ConfigError, match=r"\[camera\] width, height: 640x480.*320x240"):
        app.check_camera(config.override(cfg, camera__width=640, camera__height=480))
    with pytest.raises(config.ConfigError, match=r"\[camera\] device: empty"):
        app.check_camera(config.override(cfg, camera__device=" "))
    with pytest.raises(config.ConfigError, match=r"\[camera\] device_right: empty"):
        app.check_camera(config.override(cfg, camera__layout="two_devices"))
    assert app.camera_devices(config.override(cfg, camera__device="2")) == (2, None)
    # a device that is not there: a typed error at open, at once
    t0 = time.monotonic()
    for dev in (str(tmp_path / "no-camera.avi"), "/dev/video97"):
        cam = app.build_opencv_camera(config.override(cfg, camera__device=dev))
        with pytest.raises(CameraError, match="could not open capture device"):
            cam.open()
    assert time.monotonic() - t0 < 5.0


def test_walking_on_the_real_robot_needs_the_opencv_camera(scene):
    from runtime.walk import check_config
    cfg, _ = scene
    check_config(cfg, simulated=False)
    with pytest.raises(config.ConfigError, match=r"\[camera\] kind.*real robot needs the 'opencv'"):
        check_config(config.override(cfg, camera__kind="sim"), simulated=False)
    with pytest.raises(config.ConfigError, match=r"\[camera\] kind.*simulated robot needs the 'sim'"):
        check_config(cfg, simulated=True)
    with pytest.raises(config.ConfigError, match=r"oracle"):
        check_config(config.override(cfg, perception__mode="oracle"), simulated=False)


def test_serve_check_validates_the_opencv_camera_without_opening_it(scene, tmp_path):
    cfg, d = scene
    cam = cfg.camera
    body = ("[service]\nbehaviour = 'walk'\n[perception]\nmode = 'no-fill'\n"
            "[driver]\nkind = 'serial'\nport = '/dev/rockstep-test-no-such-hub'\n"
            "[camera]\nkind = 'opencv'\ndevice = '/dev/rockstep-test-no-such-camera'\n")
    good, bad = tmp_path / "good.toml", tmp_path / "bad.toml"
    good.write_text(body + f"calibration = '{cam.calibration}'\n")
    bad.write_text(body + f"calibration = '{d / 'missing.yaml'}'\n")
    cmd = [sys.executable, "-m", "runtime.cli", "serve", "--check", "--config"]
    r = subprocess.run(cmd + [str(good)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "ok for rockstep serve" in r.stdout, r.stderr
    r = subprocess.run(cmd + [str(bad)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "[camera] calibration" in r.stderr and "missing.yaml" in r.stderr, \
        r.stderr


def test_run_on_serial_walks_only_with_the_real_camera(scene, tmp_path):
    cfg, d = scene

    def run(*args):
        return subprocess.run([sys.executable, "-m", "runtime.cli", "run", "--driver", "serial",
                               "--port", "/dev/rockstep-test-no-such-hub", *args], cwd=ROOT,
                              capture_output=True, text=True, timeout=60)

    r = run("--perception", "oracle")
    assert r.returncode == 2 and "simulation only" in r.stderr, r.stderr
    r = run("--perception", "no-fill")          # the default [camera] kind is the sim camera
    assert r.returncode == 2 and "real robot needs the 'opencv'" in r.stderr, r.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text(f"[camera]\nkind = 'opencv'\ndevice = '0'\ncalibration = '{d / 'nope.yaml'}'\n"
                   "[perception]\nmode = 'no-fill'\n")
    r = run("--config", str(bad))
    assert r.returncode == 2 and "[camera] calibration" in r.stderr, r.stderr
