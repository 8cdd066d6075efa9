"""Stereo front end: calibration files, rectification, SGBM depth on synthetic textured pairs,
the OpenCV camera source (with a fake capture device) and the simulated rendered pair."""
import dataclasses
import math
import threading
import time

import cv2
import numpy as np
import pytest

from firmware_iface.errors import CameraError, CameraTimeout
from perception.camera import OpenCVStereoCamera
from perception.stereo import (CalibrationError, Rectifier, StereoCalibration, StereoMatcher,
                               StereoParams, depth_from_frame)

W, H, F, B = 320, 240, 266.0, 0.06


def ideal_calibration(w=W, h=H):
    K = np.array([[F, 0, (w - 1) / 2], [0, F, (h - 1) / 2], [0, 0, 1]])
    return StereoCalibration(K, np.zeros(5), K.copy(), np.zeros(5), np.eye(3),
                             np.array([-B, 0, 0]), (w, h))


def texture(h, w, seed=0):
    rng = np.random.default_rng(seed)
    t = rng.standard_normal((h, w)).astype(np.float32)
    t = cv2.GaussianBlur(t, (0, 0), 1.2) + 0.5 * cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), 4)
    return t / t.std()


def synthetic_pair(disp_of_row, seed=0):
    """Left = texture; right(u) = left(u + d(v)): a scene whose disparity depends on the row
    only (a plane tilted about the camera x axis, like the ground ahead)."""
    tex = texture(H, W + 200, seed)
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    left = cv2.remap(tex, u + 100, v, cv2.INTER_CUBIC)
    d = disp_of_row(v)
    right = cv2.remap(tex, u + 100 + d, v, cv2.INTER_CUBIC)
    to8 = lambda a: np.clip(128 + 40 * a, 0, 255).astype(np.uint8)
    return to8(left), to8(right), d


def test_depth_of_a_textured_ground_plane_within_stated_error():
    # ground-like: disparity from 20 px (top) to 70 px (bottom) -> depth 0.8 .. 0.23 m
    left, right, d = synthetic_pair(lambda v: 20 + 50 * v / (H - 1))
    m = StereoMatcher(StereoParams(min_disparity=16, num_disparities=64))
    z = m.depth(left, right, F, B)
    z_true = F * B / d
    inner = np.zeros_like(z, bool)
    inner[10:-10, 90:-10] = True                    # left border has no match within 80 px
    ok = inner & np.isfinite(z)
    assert ok.sum() > 0.85 * inner.sum()
    rel = np.abs(z[ok] - z_true[ok]) / z_true[ok]
    # stated: median relative depth error below 0.5 %, 95 % of pixels below 2 %
    assert np.median(rel) < 0.005 and np.percentile(rel, 95) < 0.02


def test_left_padding_matches_the_left_columns_without_wrong_depths():
    # a near field at 150 px (0.106 m, nearer than the 96-disparity search's 0.14 m) needs a wide
    # search; unpadded, that search leaves the left 176 columns without depth
    left, right, d = synthetic_pair(lambda v: 150 + 0 * v)
    wide = StereoParams(min_disparity=16, num_disparities=160, edge_max_jump_px=0)
    plain = StereoMatcher(wide).disparity(left, right)
    padded = StereoMatcher(dataclasses.replace(wide, pad_left=True)).disparity(left, right)
    rows = slice(10, -10)
    assert np.isnan(plain[rows, :176]).all()
    seen = padded[rows, 155:176]                      # visible in the right image: now matched
    assert np.isfinite(seen).mean() > 0.9 and np.nanmax(np.abs(seen - 150)) < 1.0
    # a column left of its disparity has no match in the right image: no depth, never a wrong one
    assert np.isnan(padded[rows, :150]).all()
    both = np.isfinite(plain[rows, 180:-10]) & np.isfinite(padded[rows, 180:-10])
    assert both.mean() > 0.9 and np.abs(plain[rows, 180:-10][both] - padded[rows, 180:-10][both]).max() < 0.07


def test_masks_reject_untextured_and_out_of_range():
    left, right, _ = synthetic_pair(lambda v: 40 + 0 * v)
    left[:, 150:200] = 128
    right[:, 110:160] = 128                          # the same patch, shifted by 40 px
    m = StereoMatcher(StereoParams(max_range_m=0.5, texture_min_std=3.0))  # 40 px: 0.40 m, kept
    z = m.depth(left, right, F, B)
    assert np.isnan(z[20:-20, 160:190]).all()         # no texture, no depth
    assert np.isfinite(z[20:-20, 220:300]).mean() > 0.9
    far = StereoMatcher(StereoParams(max_range_m=0.3)).depth(left, right, F, B)
    assert np.isnan(far[20:-20, 220:300]).all()       # beyond the range limit


def test_calibration_round_trip_and_rectifier(tmp_path):
    c = ideal_calibration()
    c.rms_px = 0.21
    path = tmp_path / "cal.yaml"
    c.save(path)
    d = StereoCalibration.load(path)
    for k in ("K1", "D1", "K2", "D2", "R", "T"):
        np.testing.assert_allclose(getattr(d, k), getattr(c, k))
    assert d.image_size == (W, H) and d.rms_px == pytest.approx(0.21)
    r = Rectifier(d)
    assert r.baseline_m == pytest.approx(B)
    assert r.intrinsics.fx == pytest.approx(F, rel=1e-6)
    img = texture(H, W).astype(np.uint8)
    a, b = r.rectify(img, img)
    assert a.shape == (H, W)


def test_bad_calibration_files_are_clear_errors(tmp_path):
    path = tmp_path / "bad.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("K1", np.eye(3))
    fs.write("image_width", 320)
    fs.release()
    with pytest.raises(CalibrationError, match="missing keys D1, K2, D2, R, T, image_height"):
        StereoCalibration.load(path)
    c = ideal_calibration()
    for change, msg in ((dict(image_size=(100, 80)), "does not fit a 100x80 image"),
                        (dict(K2=np.eye(2)), "K2 must be 3x3"),
                        (dict(D1=np.zeros(3)), "D1 must hold"),
                        (dict(T=np.zeros(3)), "baseline"),
                        (dict(R=2 * np.eye(3)), "not a rotation")):
        kw = dict(K1=c.K1, D1=c.D1, K2=c.K2, D2=c.D2, R=c.R, T=c.T, image_size=c.image_size)
        kw.update(change)
        with pytest.raises(CalibrationError, match=msg):
            StereoCalibration(**kw)
    with pytest.raises(CalibrationError, match="no such"):
        StereoCalibration.load(tmp_path / "missing.yaml")
    (tmp_path / "junk.yaml").write_text("not: [a, calibration\n")
    with pytest.raises(CalibrationError):
        StereoCalibration.load(tmp_path / "junk.yaml")


class FakeCapture:
    """cv2.VideoCapture stand-in: side-by-side frames at ~100 Hz, then optionally disappears."""

    def __init__(self, frames_before_loss=None, hang=False):
        self.n = 0
        self.frames_before_loss = frames_before_loss
        self.hang = hang
        left, right, _ = synthetic_pair(lambda v: 30 + 0 * v)
        self.img = np.hstack([left, right])
        self.released = False

    def isOpened(self):
        return True

    def read(self):
        time.sleep(0.01)
        if self.hang:
            threading.Event().wait(10)               # a driver stuck in read()
        self.n += 1
        if self.frames_before_loss is not None and self.n > self.frames_before_loss:
            return False, None
        return True, self.img

    def release(self):
        self.released = True


def test_opencv_camera_frames_have_timestamps_and_loss_is_typed():
    cap = FakeCapture(frames_before_loss=5)
    cam = OpenCVStereoCamera(0, ideal_calibration(), np.eye(4), capture_factory=lambda d: cap)
    with cam:
        f1 = cam.grab(timeout_s=1.0)
        f2 = cam.grab(timeout_s=1.0)
        assert f1.left.shape == (H, W) and f1.right.shape == (H, W)
        assert f2.t_s > f1.t_s and f2.seq == f1.seq + 1
        assert f1.baseline_m == pytest.approx(B)
        z = depth_from_frame(f1, StereoMatcher())
        assert np.nanmedian(z) == pytest.approx(F * B / 30, rel=0.01)
        t0 = time.monotonic()
        with pytest.raises(CameraError, match="stopped delivering"):
            for _ in range(10):
                cam.grab(timeout_s=1.0)
        assert time.monotonic() - t0 < 1.0
    assert cap.released


def test_closing_the_camera_never_releases_a_device_under_a_read():
    class Watched(FakeCapture):
        reading = False
        released_while_reading = 0

        def read(self):
            self.reading = True
            try:
                return super().read()
            finally:
                self.reading = False

        def release(self):
            self.released_while_reading += self.reading
            super().release()

    caps = []
    for _ in range(20):
        cap = Watched()
        caps.append(cap)
        with OpenCVStereoCamera(0, ideal_calibration(), np.eye(4), capture_factory=lambda d: cap) as cam:
            cam.grab(timeout_s=1.0)
    assert all(c.released for c in caps)
    assert sum(c.released_while_reading for c in caps) == 0


def test_opencv_camera_times_out_instead_of_hanging():
    cam = OpenCVStereoCamera("0", ideal_calibration(), np.eye(4),
                             capture_factory=lambda d: FakeCapture(hang=True))
    with cam:
        t0 = time.monotonic()
        with pytest.raises(CameraTimeout):
            cam.grab(timeout_s=0.2)
        assert time.monotonic() - t0 < 0.5


def test_opencv_camera_open_failure_is_typed():
    class Closed(FakeCapture):
        def isOpened(self):
            return False
    with pytest.raises(CameraError, match="could not open"):
        OpenCVStereoCamera(3, ideal_calibration(), np.eye(4), capture_factory=lambda d: Closed()).open()
    with pytest.raises(ValueError, match="right device"):
        OpenCVStereoCamera(0, ideal_calibration(), np.eye(4), layout="two_devices")


def test_sim_camera_rendered_pair_gives_metric_depth():
    from firmware_iface.camera import CameraIntrinsics
    from sim_backend.camera import SimStereoCamera, mount_transform
    from sim_backend.terrain import flat_course
    from sim_backend.world import SimWorld
    world = SimWorld(flat_course(0.01))
    try:
        import pybullet as pb
        pb.resetBasePositionAndOrientation(world.robot, [0, 0, -5], [0, 0, 0, 1],
                                           physicsClientId=world.client)
        intr = CameraIntrinsics.from_fov(W, H, math.radians(62))
        T_bc = mount_transform((0.13, 0.0, 0.03), 40.0)
        ideal = SimStereoCamera(world, intr, T_bc, mode="ideal")
        rendered = SimStereoCamera(world, intr, T_bc, mode="rendered")
        T_wb = np.eye(4)
        T_wb[:3, 3] = (0.2, 0.0, 0.14)
        zi = ideal.frame_at(T_wb).depth_m
        fr = rendered.frame_at(T_wb)
        assert fr.left.dtype == np.uint8 and fr.left.std() > 10     # the terrain is textured
        zr = depth_from_frame(fr, StereoMatcher())
        ok = np.isfinite(zr) & np.isfinite(zi)
        assert ok.mean() > 0.5
        # flat ground from 0.2 to 0.8 m: rendered stereo within a few mm of the ideal depth
        assert np.median(np.abs(zr[ok] - zi[ok])) < 0.003
        # the ideal depth is exact: every pixel lies on the floor z = 0
        v, u = np.mgrid[0:H, 0:W]
        rays = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones((H, W))], -1)
        T_wc = T_wb @ T_bc
        z_world = T_wc[2, 3] + (rays * zi[..., None]) @ T_wc[2, :3]
        assert np.nanmedian(np.abs(z_world)) < 1e-5
    finally:
        world.close()


def test_edge_mask_drops_a_window_around_disparity_jumps_and_holes():
    d = np.full((40, 60), 30.0, np.float32)
    d[:, 30:] = 45.0                                  # a rock's edge: a 15 px jump at u = 30
    d[10, 10] = np.nan                                # a hole
    m = StereoMatcher(StereoParams(edge_max_jump_px=2.0, edge_window_px=5, edge_near_side_only=False))
    bad = m.edge_mask(d)
    assert bad[20, 28:32].all()                       # within the 5 px window of the jump
    assert not bad[20, 20:27].any() and not bad[20, 34:].any()
    assert bad[9:12, 9:12].sum() == 8 and not bad[10, 10]   # the rim of the hole (it is NaN anyway)
    # ground seen by the crawl camera changes by at most 0.3 px per pixel (20 .. 94 px over
    # 240 rows): kept (steeper slopes count as an edge only by the range, edge_step_px = 0)
    ground = np.tile(np.linspace(20, 38, 60, dtype=np.float32), (40, 1))
    assert not m.edge_mask(ground).any()


def test_edge_mask_keeps_a_near_surfaces_smooth_slope_and_still_drops_a_jump_on_it():
    # a rock top 0.06 m from the camera slopes by B / rho = 1 px a pixel: a 5 px window spans
    # 4 px of disparity, which the window's range alone takes for a jump wherever matching
    # noise lifts a pixel above the window's middle (about half of them)
    rng = np.random.default_rng(0)
    slope = (np.tile(np.linspace(60, 119, 60), (40, 1))
             + rng.uniform(-0.2, 0.2, (40, 60))).astype(np.float32)
    by_range = StereoMatcher(StereoParams(edge_step_px=0.0))
    by_step = StereoMatcher(StereoParams(edge_step_px=2.0))
    assert by_range.edge_mask(slope)[:, 3:-3].mean() > 0.4
    assert not by_step.edge_mask(slope).any()
    # a 10 px jump on that slope is still a jump: its near side within the window dropped
    d = slope.copy()
    d[:, 30:] += 10.0
    bad = by_step.edge_mask(d)
    assert bad[:, 30:32].all() and not bad[:, 34:].any()
    assert not bad[:, 28:30].any()                    # the jump's far side
    assert bad[:, :26].mean() < 0.02                  # the slope (noise beside the step's window)


def test_step_kernel_matches_numpy():
    from perception.stereo import _steps
    rng = np.random.default_rng(3)
    for _ in range(20):
        d = rng.uniform(0, 10, (17, 23)).astype(np.float32)
        d[rng.random(d.shape) < 0.2] = np.nan
        with np.errstate(invalid="ignore"):
            sx = np.abs(np.diff(d, axis=1)) > 2.5
            sy = np.abs(np.diff(d, axis=0)) > 2.5
        ref = np.zeros(d.shape, bool)
        ref[:, :-1] |= sx
        ref[:, 1:] |= sx
        ref[:-1] |= sy
        ref[1:] |= sy
        out = np.zeros(d.shape, np.uint8)
        _steps(d, np.float32(2.5), out)
        assert np.array_equal(out.astype(bool), ref)


def test_edge_mask_near_side_only_keeps_the_far_side_of_a_jump():
    # SGBM fattens the foreground: pixels beside a rock take its (larger) disparity, never the
    # reverse, so only the near side of a jump is doubtful
    d = np.full((40, 60), 30.0, np.float32)
    d[:, 30:] = 45.0
    bad = StereoMatcher(StereoParams(edge_max_jump_px=2.0, edge_window_px=5)).edge_mask(d)
    assert bad[20, 30:32].all() and not bad[20, 34:].any()
    assert not bad[20, :30].any()


def near_rock_pair(d_rock=160.0, d_ground=40.0, cols=(190, 300), rows=(110, 240)):
    """Ground at d_ground px with a rock face at d_rock px (0.10 m at 160 px: nearer than the
    96-disparity search's 0.14 m) over the left image's cols x rows; separately textured."""
    tex_g, tex_r = texture(H, W + 300, 1), texture(H, W + 300, 2)
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    a, b = cols
    in_rows = (v >= rows[0]) & (v < rows[1])
    rock_l = in_rows & (u >= a) & (u < b)
    rock_r = in_rows & (u >= a - d_rock) & (u < b - d_rock)
    warp = lambda t, du: cv2.remap(t, u + du, v, cv2.INTER_CUBIC)
    left = np.where(rock_l, warp(tex_r, 0), warp(tex_g, 0))
    right = np.where(rock_r, warp(tex_r, d_rock), warp(tex_g, d_ground))
    to8 = lambda x: np.clip(128 + 40 * x, 0, 255).astype(np.uint8)
    return to8(left), to8(right), rock_l


def test_the_left_strip_takes_the_half_pass_depth_where_near_enough():
    # ground at 62 px (0.26 m) to 72 px down the image; the full pass leaves u < 112 unmatched
    left, right, d = synthetic_pair(lambda v: 62.0 + 10.0 * v / H)
    strip = np.s_[20:-20, 82:108]                            # matchable: u - d >= 10
    off = StereoMatcher(StereoParams()).disparity(left, right)
    assert np.isfinite(off[strip]).mean() < 0.01
    on = StereoMatcher(StereoParams(near_strip=True)).disparity(left, right)
    got = np.isfinite(on[strip])
    assert got.mean() > 0.8
    assert np.percentile(np.abs(on[strip][got] - d[strip][got]), 95) < 1.5   # half-res px
    # farther than near_strip_min_px, none
    far = StereoMatcher(StereoParams(near_strip=True, near_strip_min_px=80.0))
    assert np.isfinite(far.disparity(left, right)[strip]).mean() < 0.01


def test_a_near_rock_gets_its_depth_or_none():
    left, right, rock = near_rock_pair()
    z_rock, z_ground = F * B / 160.0, F * B / 40.0            # 0.10 m and 0.40 m
    inner = cv2.erode(rock.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    ground = ~cv2.dilate(rock.astype(np.uint8), np.ones((15, 15), np.uint8)).astype(bool)
    ground[:, :140] = False                                   # the unmatched left strip
    one = StereoMatcher(StereoParams(near_pass=False)).depth(left, right, F, B)
    wrong = np.isfinite(one[inner]) & (np.abs(one[inner] - z_rock) > 0.005)
    assert wrong.sum() > 200                                  # one pass: wrong depths that pass
    z = StereoMatcher(StereoParams()).depth(left, right, F, B)
    got = np.isfinite(z[inner])
    assert got.mean() > 0.5 and np.abs(z[inner][got] - z_rock).max() < 0.002
    g = np.isfinite(z[ground])
    assert g.mean() > 0.7 and np.percentile(np.abs(z[ground][g] - z_ground), 99) < 0.005


@pytest.mark.parametrize("d_rock, d_ground, cols, rows", [
    (160.0, 40.0, (190, 300), (110, 240)),        # to the bottom of the image
    (180.0, 40.0, (200, 290), (110, 240)),        # 0.09 m
    (150.0, 40.0, (160, 260), (60, 200)),         # a rock with ground below it too
])
def test_the_whole_image_beside_a_near_rock_is_right_or_none(d_rock, d_ground, cols, rows):
    """Every pixel, not only the rock's inside: the band the half pass's edge mask leaves
    around the rock, and the ground left of it that the rock hides from the right camera
    (whose left-right check the full pass cannot make), get their own disparity or none.
    Only a 2 px band along the rock's outline may take either side's."""
    left, right, rock = near_rock_pair(d_rock, d_ground, cols, rows)
    k = np.ones((5, 5), np.uint8)
    outline = (cv2.dilate(rock.astype(np.uint8), k) > 0) & ~(cv2.erode(rock.astype(np.uint8), k) > 0)
    d = StereoMatcher(StereoParams()).disparity(left, right)
    err = np.abs(d - np.where(rock, d_rock, d_ground))
    got = np.isfinite(d)
    # 2 px: 1.3 mm on the rock, 2 cm on the ground 0.4 m away (its own matching noise)
    assert np.count_nonzero(got & ~outline & (err > 2.0)) == 0
    either = np.minimum(np.abs(d - d_rock), np.abs(d - d_ground))
    assert np.count_nonzero(got & outline & (either > 2.0)) == 0
    assert got[rock].mean() > 0.8 and got[:, cols[1] + 8:].mean() > 0.7
    # without the shadow and range checks, the hidden ground keeps wrong matches
    loose = StereoMatcher(StereoParams(near_shadow=False, near_range_check=False)).disparity(left, right)
    bad_loose = np.isfinite(loose) & ~outline & (np.abs(loose - np.where(rock, d_rock, d_ground)) > 2.0)
    assert np.count_nonzero(bad_loose) > 10


def test_sim_camera_through_a_calibration_is_rectified_like_a_real_one(tmp_path):
    """The rendered pair through a calibration file's lens distortion and a right camera turned
    by half a degree, with sensor noise and a gain difference, rectified by Rectifier (the code
    OpenCVStereoCamera runs): depth as good as the pinhole pair's; matched unrectified, not."""
    from firmware_iface.camera import CameraIntrinsics
    from sim_backend.camera import SensorModel, SimStereoCamera, mount_transform
    from sim_backend.terrain import flat_course
    from sim_backend.world import SimWorld
    K = np.array([[F, 0, (W - 1) / 2 + 3], [0, F * 1.01, (H - 1) / 2 - 2], [0, 0, 1]])
    a, b = math.radians(0.5), math.radians(0.3)
    R = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]]) @ \
        np.array([[1, 0, 0], [0, math.cos(b), -math.sin(b)], [0, math.sin(b), math.cos(b)]])
    calib = StereoCalibration(K, np.array([-0.25, 0.08, 0.001, -0.001, 0.0]), K.copy(),
                              np.array([-0.22, 0.06, 0.0, 0.001, 0.0]), R,
                              np.array([-B, 0.001, 0.0]), (W, H))
    calib.save(tmp_path / "stereo.yaml")
    calib = StereoCalibration.load(tmp_path / "stereo.yaml")
    world = SimWorld(flat_course(0.01))
    try:
        import pybullet as pb
        pb.resetBasePositionAndOrientation(world.robot, [0, 0, -5], [0, 0, 0, 1],
                                           physicsClientId=world.client)
        intr = CameraIntrinsics.from_fov(W, H, math.radians(62))
        T_bc = mount_transform((0.13, 0.0, 0.03), 40.0)
        sensor = SensorModel(calib, noise_grey=1.5, right_gain=1.04, right_offset_grey=-3.0)
        cam = SimStereoCamera(world, intr, T_bc, mode="rendered", sensor=sensor)
        rect = Rectifier(calib)
        assert cam.intrinsics == rect.intrinsics and cam.baseline_m == pytest.approx(rect.baseline_m)
        np.testing.assert_allclose(cam.T_body_cam, T_bc @ rect.T_left_rect)
        T_wb = np.eye(4)
        T_wb[:3, 3] = (0.2, 0.0, 0.14)
        fr = cam.frame_at(T_wb)
        # the truth in the rectified left camera, where the frame says it is
        zi = SimStereoCamera(world, cam.intrinsics, cam.T_body_cam, mode="ideal").frame_at(T_wb).depth_m
        zr = depth_from_frame(fr, StereoMatcher())
        ok = np.isfinite(zr) & np.isfinite(zi)
        assert ok.mean() > 0.4
        assert np.median(np.abs(zr[ok] - zi[ok])) < 0.003
        # the physical images themselves, matched as if rectified: rows no longer correspond
        phys = cam.physical
        T_wl = T_wb @ T_bc
        import cv2
        imgs = [cv2.remap(cam.render_grey(T, phys.render_K[k]), *phys.maps[k], cv2.INTER_LINEAR)
                for k, T in enumerate((T_wl, T_wl @ phys.T_left_right))]
        zu = StereoMatcher().depth(*imgs, cam.intrinsics.fx, cam.baseline_m)
        oku = np.isfinite(zu) & np.isfinite(zi)
        assert np.median(np.abs(zu[oku] - zi[oku])) > 0.005       # 11 mm against 0.7 mm
    finally:
        world.close()


def _merge_near_numpy(disp, dh, hi, lo, top, tol, range_check=True, shadow=True, strip=0,
                      strip_min=0.0):
    """The near pass's verdict in plain numpy: the reference the kernel reproduces bit for bit."""
    disp = disp.copy()
    ok = np.isfinite(dh)
    with np.errstate(invalid="ignore"):
        unchecked = ~ok & (hi >= 0) & (hi < top)
        if range_check:
            unchecked &= (disp >= lo - tol) & (disp <= hi + tol)
        disp[~((np.abs(disp - dh) <= tol) | unchecked)] = np.nan
        near = ok & (dh >= top)
        if shadow:
            u = np.arange(disp.shape[1], dtype=np.float32)
            r_near = np.where(near, u - dh, np.inf).astype(np.float32)
            cover = np.minimum.accumulate(r_near[:, ::-1], axis=1)[:, ::-1]
            cover = np.concatenate([cover[:, 1:], np.full((disp.shape[0], 1), np.inf, np.float32)], 1)
            disp[(u - disp) >= cover - tol] = np.nan
        near |= ok & (np.arange(disp.shape[1]) < strip) & (dh >= strip_min)
        near &= np.isnan(disp)
    disp[near] = dh[near]
    return disp


@pytest.mark.parametrize("range_check, shadow, strip", [(True, True, 0), (False, True, 0),
                                                        (True, False, 0), (True, True, 30)])
def test_the_near_pass_kernel_is_the_numpy_rules_bit_for_bit(range_check, shadow, strip):
    from perception.stereo import _merge_near
    rng = np.random.default_rng(3)
    h, w = 60, 90
    disp = rng.uniform(10, 120, (h, w)).astype(np.float32)
    disp[rng.random((h, w)) < 0.2] = np.nan
    dh = (disp + rng.normal(0, 2, (h, w))).astype(np.float32)
    dh[:, 40:55] = rng.uniform(100, 200, (h, 15))            # a near rock, beyond the search
    dh[rng.random((h, w)) < 0.3] = np.nan
    k = np.ones((7, 7), np.uint8)
    ok = np.isfinite(dh)
    hi = cv2.dilate(np.where(ok, dh, -1.0).astype(np.float32), k)
    lo = -cv2.dilate(np.where(ok, -dh, -1e6).astype(np.float32), k)
    disp[:, :strip] = np.nan                                # the full pass's unsearched strip
    ref = _merge_near_numpy(disp, dh, hi, lo, 104, 2.0, range_check, shadow, strip, 48.0)
    got = disp.copy()
    _merge_near(got, dh, hi, lo, np.float32(104), np.float32(2.0), range_check, shadow, strip,
                np.float32(48.0))
    assert np.array_equal(got, ref, equal_nan=True)
    # every rule had cells to act on
    assert 0 < np.isnan(got[np.isfinite(disp)]).sum() and (got[~np.isfinite(disp)] > 100).sum() > 20
