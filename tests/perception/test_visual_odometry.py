"""Frame-to-frame visual odometry on a synthetic textured floor (exact depth, rendered by remap)."""
import math
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from firmware_iface.camera import CameraIntrinsics, StereoFrame
from perception import visual_odometry as vo
from perception.clouds import CloudParams
from perception.heightmap import MapperParams
from perception.lab.mapping import DriftingOdometry, DriftParams, pose, run_crawl, yaw_of
from perception.worker import OnboardPipeline

INTR = CameraIntrinsics.from_fov(320, 240, math.radians(62))
# the robot's mount: 13 cm ahead, 3 cm up, pitched 40 deg down (x right, y down, z forward)
T_BODY_CAM = np.array([[0.0, -math.sin(math.radians(40)), math.cos(math.radians(40)), 0.13],
                       [-1.0, 0.0, 0.0, 0.0],
                       [0.0, -math.cos(math.radians(40)), -math.sin(math.radians(40)), 0.03],
                       [0.0, 0.0, 0.0, 1.0]])
TEXEL_M = 0.001


def floor_texture(seed=0, size=2048):
    """Multi-scale grey noise, like a carpet or a rock-dust floor."""
    rng = np.random.default_rng(seed)
    img = np.zeros((size, size), np.float32)
    for sigma, amp in ((1.0, 1.0), (3.0, 1.5), (9.0, 2.0)):
        img += amp * cv2.GaussianBlur(rng.standard_normal((size, size)).astype(np.float32),
                                      (0, 0), sigma) * sigma
    img = (img - img.mean()) / img.std()
    return np.clip(128 + 45 * img, 0, 255).astype(np.uint8)


TEXTURE = floor_texture()


def render(T_world_body, texture=TEXTURE, floor_z=0.0):
    """(grey, depth) the left camera sees of a flat textured floor at floor_z, texel (0, 0) at
    world (-0.5, -1.0)."""
    T = T_world_body @ T_BODY_CAM
    u, v = np.meshgrid(np.arange(INTR.width), np.arange(INTR.height))
    rays = np.stack([(u - INTR.cx) / INTR.fx, (v - INTR.cy) / INTR.fy, np.ones_like(u, float)], -1)
    d = rays @ T[:3, :3].T
    s = (floor_z - T[2, 3]) / d[..., 2]
    s[s <= 0] = np.nan
    X = T[0, 3] + s * d[..., 0]
    Y = T[1, 3] + s * d[..., 1]
    mx = ((X + 0.5) / TEXEL_M).astype(np.float32)
    my = ((Y + 1.0) / TEXEL_M).astype(np.float32)
    grey = cv2.remap(texture, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    depth = s.astype(np.float32)                   # rays have unit z: s is the depth
    depth[~((depth > 0.08) & (depth < 1.2))] = np.nan
    return grey, depth


def motion_error(T_est, T_true):
    E = np.linalg.inv(T_true) @ T_est
    return (float(np.linalg.norm(E[:3, 3])),
            math.degrees(math.acos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1))))


@pytest.mark.parametrize("step", [((0.02, 0.0, 0.0), (0.0, 0.0, 0.0)),
                                  ((0.015, 0.008, 0.002), (0.01, -0.02, math.radians(1.5))),
                                  ((0.0, 0.0, 0.0), (0.0, 0.0, math.radians(-2.0)))])
def test_recovers_the_body_motion_over_a_textured_floor(step):
    T0 = pose((0.1, 0.0, 0.14))
    D = pose(*step)
    g0, d0 = render(T0)
    g1, _ = render(T0 @ D)
    # the odometry's guess is off by its slip (3 mm, 0.5 deg)
    D_guess = D @ pose((0.003, -0.002, 0.0), (0.0, 0.0, math.radians(0.5)))
    r = vo.frame_motion(g0, d0, g1, INTR.K, vo.camera_motion(D_guess, T_BODY_CAM))
    assert r.ok, r.reason
    assert r.inliers >= 150 and r.rms_px < 0.3
    # a tenth of the odometry's slip (measured: 0.06-0.25 mm, 0.01-0.03 deg over such steps)
    e_m, e_deg = motion_error(vo.body_motion(r.T_prev_cur, T_BODY_CAM), D)
    assert e_m < 4e-4 and e_deg < 0.04, (e_m, e_deg)


def test_refuses_what_the_images_do_not_support():
    T0 = pose((0.1, 0.0, 0.14))
    D = pose((0.02, 0.0, 0.0))
    g0, d0 = render(T0)
    g1, _ = render(T0 @ D)
    K = INTR.K
    blank = np.full_like(g0, 128)
    assert vo.frame_motion(blank, d0, blank, K).reason == "no texture"
    assert vo.frame_motion(g0, np.full_like(d0, np.nan), g1, K).reason == "no depth"
    # a guess 4 cm off: the answer is either not found or refused, never a wrong motion taken
    far = vo.frame_motion(g0, d0, g1, K, vo.camera_motion(D @ pose((0.04, 0.0, 0.0)), T_BODY_CAM))
    assert not far.ok and far.reason
    # another floor under the same pose: nothing tracks
    other, _ = render(T0 @ D, texture=floor_texture(seed=5))
    assert not vo.frame_motion(g0, d0, other, K, vo.camera_motion(D, T_BODY_CAM)).ok
    with pytest.raises(ValueError, match="image sizes differ"):
        vo.frame_motion(g0, d0, g1[:100], K)


def test_tracker_needs_two_frames_and_counts_refusals():
    t = vo.VisualOdometry()
    T0 = pose((0.1, 0.0, 0.14))
    g0, d0 = render(T0)
    g1, d1 = render(T0 @ pose((0.02, 0.0, 0.0)))
    assert t.increment(g0, d0, INTR.K, T_BODY_CAM, np.eye(4)) is None      # the first frame
    D = t.increment(g1, d1, INTR.K, T_BODY_CAM, pose((0.02, 0.0, 0.0)))
    assert D is not None and abs(D[0, 3] - 0.02) < 2e-4 and t.used == 1
    blank = np.full_like(g0, 128)
    assert t.increment(blank, d1, INTR.K, T_BODY_CAM, np.eye(4)) is None
    assert t.refused == {"too few tracked corners": 1}     # corners of the last frame, lost
    # a frame without an image breaks the chain: the next one starts a new pair
    assert t.increment(None, None, None, T_BODY_CAM, np.eye(4)) is None
    assert t.increment(g1, d1, INTR.K, T_BODY_CAM, np.eye(4)) is None and t.used == 1


def test_a_crawl_over_a_flat_floor_keeps_its_position_with_the_images():
    # on a flat floor ICP fixes only height, roll and pitch: x, y and heading are dead
    # reckoning's unless the texture fixes them
    n = 26
    true = np.array([pose((0.02 * k, 0.01 * math.sin(0.3 * k), 0.14),
                          (0.0, 0.0, math.radians(2.0) * math.sin(0.2 * k))) for k in range(n)])
    t_s = 0.5 * np.arange(n)
    params = CloudParams(coarse_stride_px=8, fine_stride_px=4, max_range_m=0.8)

    def source(k, T_true):
        grey, depth = render(T_true)
        return StereoFrame(float(t_s[k]), INTR, T_BODY_CAM, 0.06, left=grey, depth_m=depth, seq=k)

    finals = {}
    for use_vo in (False, True):
        # the robot's frame-to-map pipeline, as the offline crawl runs it
        spec = SimpleNamespace(shape=(240, 120), cell_m=0.005, origin_xy=(-0.2, -0.3))
        pipe = OnboardPipeline(spec, fill=False, mapper_params=MapperParams(), cloud_params=params,
                               visual_odometry=use_vo)
        odo = DriftingOdometry(4, DriftParams())
        run = run_crawl(true, t_s, source, pipe, odo)
        t = pipe.vo
        e = np.linalg.norm(run.estimate[-1, :3, 3] - true[-1, :3, 3])
        yaw = abs(math.degrees(yaw_of(np.linalg.inv(true[-1]) @ run.estimate[-1])))
        finals[use_vo] = (e, yaw, t.used if t else 0)
    e_dr, yaw_dr, _ = finals[False]
    e_vo, yaw_vo, used = finals[True]
    assert used == n - 1
    # measured: 10.7 mm of dead reckoning against 0.59 mm with the images over 0.5 m (2.0 mm
    # while the ICP prior held the cloud's centroid: a corrected tilt slid the body)
    assert e_dr > 0.008 and e_vo < 0.0012, finals
    assert yaw_vo < 0.1 < yaw_dr, finals


def test_colour_images_give_the_grey_answer():
    T0 = pose((0.1, 0.0, 0.14))
    D = pose((0.02, 0.0, 0.0))
    g0, d0 = render(T0)
    g1, _ = render(T0 @ D)
    guess = vo.camera_motion(D, T_BODY_CAM)
    grey = vo.frame_motion(g0, d0, g1, INTR.K, guess)
    colour = vo.frame_motion(cv2.cvtColor(g0, cv2.COLOR_GRAY2BGR), d0,
                             cv2.cvtColor(g1, cv2.COLOR_GRAY2BGR), INTR.K, guess)
    assert grey.ok and colour.ok
    np.testing.assert_allclose(colour.T_prev_cur, grey.T_prev_cur, atol=1e-12)
