"""Stereo calibration on synthetic checkerboard views recovers the baseline within 1 %."""
import math

import cv2
import numpy as np
import pytest

from perception.calibration import board_points, calibrate_stereo, parse_board
from perception.stereo import CalibrationError

W, H, F = 640, 480, 520.0
K = np.array([[F, 0, 319.5], [0, F, 239.5], [0, 0, 1]])
BOARD, SQUARE = (9, 6), 0.025
BASELINE = 0.06
PX_PER_M = 4000.0                       # resolution of the board texture


def board_texture():
    cols, rows = BOARD[0] + 1, BOARD[1] + 1
    margin = SQUARE                     # white border of one square
    w = int((cols * SQUARE + 2 * margin) * PX_PER_M)
    h = int((rows * SQUARE + 2 * margin) * PX_PER_M)
    img = np.full((h, w), 255, np.uint8)
    s = int(SQUARE * PX_PER_M)
    m = int(margin * PX_PER_M)
    for i in range(cols):
        for j in range(rows):
            if (i + j) % 2 == 0:
                img[m + j * s:m + (j + 1) * s, m + i * s:m + (i + 1) * s] = 0
    # texture pixel -> board metres, with the first inner corner at the origin
    A = np.array([[1 / PX_PER_M, 0, -(margin + SQUARE)], [0, 1 / PX_PER_M, -(margin + SQUARE)], [0, 0, 1]])
    return img, A


def view(tex, A, R, t):
    """Image of the board plane (z = 0 in board frame) seen by a camera with X_cam = R X + t."""
    Hm = K @ np.column_stack([R[:, 0], R[:, 1], t]) @ A
    return cv2.warpPerspective(tex, Hm, (W, H), flags=cv2.INTER_AREA, borderValue=128)


def synthetic_pairs(n=12, seed=0):
    rng = np.random.default_rng(seed)
    tex, A = board_texture()
    centre = np.array([(BOARD[0] - 1) * SQUARE / 2, (BOARD[1] - 1) * SQUARE / 2, 0])
    pairs = []
    for _ in range(n):
        rvec = np.radians(rng.uniform(-25, 25, 3)) * [1, 1, 0.5]
        R = cv2.Rodrigues(rvec)[0]
        pos = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.04, 0.04), rng.uniform(0.45, 0.6)])
        t = pos - R @ centre
        left = view(tex, A, R, t)
        right = view(tex, A, R, t - np.array([BASELINE, 0, 0]))   # right camera at +B along x
        pairs.append((left, right))
    return pairs


def test_synthetic_views_recover_the_baseline_within_one_percent():
    pairs = synthetic_pairs()
    rep = calibrate_stereo(pairs, BOARD, SQUARE)
    c = rep.calibration
    assert rep.views_used >= 10
    assert abs(c.baseline_m - BASELINE) / BASELINE < 0.01
    assert c.T[0, 0] < 0                               # OpenCV: right camera at +x, T = -B x
    assert rep.rms_px < 0.5
    np.testing.assert_allclose(c.K1[0, 0], F, rtol=0.01)
    assert math.degrees(np.linalg.norm(cv2.Rodrigues(c.R)[0])) < 0.5


def test_too_few_views_and_bad_boards_are_errors():
    blank = np.full((H, W), 128, np.uint8)
    with pytest.raises(CalibrationError, match="found in only 0"):
        calibrate_stereo([(blank, blank)] * 3, BOARD, SQUARE)
    with pytest.raises(CalibrationError, match="no image pairs"):
        calibrate_stereo([], BOARD, SQUARE)
    with pytest.raises(CalibrationError, match="320x240"):
        calibrate_stereo([(blank, blank), (blank[:240, :320], blank[:240, :320])], BOARD, SQUARE)
    with pytest.raises(ValueError):
        parse_board("9by6")
    assert parse_board("9x6") == (9, 6)
    assert board_points((3, 2), 0.5).shape == (6, 3)


def test_calibrate_command_writes_a_loadable_file(tmp_path):
    from perception.stereo import StereoCalibration
    from runtime.cli import main
    for k, (l, r) in enumerate(synthetic_pairs(8, seed=1)):
        cv2.imwrite(str(tmp_path / f"left_{k:02d}.png"), l)
        cv2.imwrite(str(tmp_path / f"right_{k:02d}.png"), r)
    out = tmp_path / "cal.yaml"
    assert main(["calibrate", "--images", str(tmp_path), "--board", "9x6", "--square-m", "0.025",
                 "--out", str(out)]) == 0
    c = StereoCalibration.load(out)
    assert abs(c.baseline_m - BASELINE) / BASELINE < 0.01 and c.rms_px < 0.5
    assert main(["calibrate", "--images", str(tmp_path / "nope")]) == 2
