"""`rockstep calibrate capture` grabs the pairs where both cameras see the board (from image
sequences standing in for the cameras: OpenCV opens them as it opens a device), and
`rockstep calibrate --images DIR --camera-info DIR` calibrates them and writes ROS camera_info."""
import cv2
import numpy as np

from perception.calib_io import load_calibration
from runtime.cli import main
from tests.perception.test_calibration import BASELINE, synthetic_pairs


def test_capture_keeps_board_pairs_and_calibrate_writes_camera_info(tmp_path, capsys):
    left, right = tmp_path / "camL", tmp_path / "camR"
    left.mkdir()
    right.mkdir()
    blank = np.full((480, 640), 128, np.uint8)
    frames = []
    for i, (a, b) in enumerate(synthetic_pairs(n=10)):
        frames.append((a, b))
        if i % 3 == 0:
            frames.append((a, blank))                 # the board out of the right camera's view
    for i, (a, b) in enumerate(frames):
        cv2.imwrite(str(left / f"f_{i:03d}.png"), a)
        cv2.imwrite(str(right / f"f_{i:03d}.png"), b)
    out = tmp_path / "pairs"
    assert main(["calibrate", "capture", "--device", str(left / "f_%03d.png"), "--device-right",
                 str(right / "f_%03d.png"), "--out", str(out), "--interval-s", "0",
                 "--count", "30"]) == 0
    text = capsys.readouterr().out
    assert f"captured 10 pair(s) from {len(frames)} frame(s)" in text
    assert "right 4 frames" in text
    assert len(list(out.glob("left_*.png"))) == len(list(out.glob("right_*.png"))) == 10
    ci = tmp_path / "ros"
    assert main(["calibrate", "--images", str(out), "--camera-info", str(ci)]) == 0
    own = load_calibration(out / "stereo_calibration.yaml")
    ros = load_calibration(ci)
    assert abs(ros.baseline_m - BASELINE) / BASELINE < 0.01
    np.testing.assert_allclose(ros.T, own.T, atol=1e-9)
    np.testing.assert_allclose(ros.K1, own.K1, atol=1e-6)


def test_capture_errors_are_clear(tmp_path, capsys):
    assert main(["calibrate", "capture", "--device", str(tmp_path / "none_%03d.png"),
                 "--device-right", "x", "--out", str(tmp_path / "o")]) == 2
    assert "cannot open this camera" in capsys.readouterr().err
    assert main(["calibrate", "capture", "--device", "0", "--out", str(tmp_path / "o")]) == 2
    assert "--device-right" in capsys.readouterr().err
    assert main(["calibrate"]) == 2
    assert "--images DIR is needed" in capsys.readouterr().err
