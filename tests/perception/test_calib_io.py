"""Calibration interop: OpenCV's stereo_calib layout (intrinsics.yml + extrinsics.yml, written as
the sample writes them), ROS camera_info pairs (read, written, round-tripped), files without an
image size, and `config check` with each."""
import math

import cv2
import numpy as np
import pytest

from perception.calib_io import load_calibration, load_camera_info_pair, save_camera_info
from perception.stereo import CalibrationError, Rectifier, StereoCalibration
from runtime.cli import main

SIZE = (640, 480)


def rig() -> StereoCalibration:
    """A real-looking head: different cameras, distortion, a small rotation, 6 cm baseline."""
    K1 = np.array([[612.3, 0, 318.2], [0, 611.8, 241.7], [0, 0, 1]])
    K2 = np.array([[609.9, 0, 322.6], [0, 610.4, 238.1], [0, 0, 1]])
    D1 = np.array([[-0.112, 0.083, 0.0004, -0.0011, -0.021]])
    D2 = np.array([[-0.108, 0.079, -0.0007, 0.0009, -0.018]])
    R = cv2.Rodrigues(np.array([0.004, -0.011, 0.002]))[0]
    return StereoCalibration(K1, D1, K2, D2, R, np.array([-0.0601, 0.0004, -0.0007]), SIZE)


def write_stereo_calib(d, c: StereoCalibration, square=1.0):
    """intrinsics.yml and extrinsics.yml as OpenCV's samples/cpp/stereo_calib.cpp saves them
    (no image size; T in the unit of its square size)."""
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(c.K1, c.D1, c.K2, c.D2, SIZE, c.R, c.T)
    fs = cv2.FileStorage(str(d / "intrinsics.yml"), cv2.FILE_STORAGE_WRITE)
    for k, v in (("M1", c.K1), ("D1", c.D1), ("M2", c.K2), ("D2", c.D2)):
        fs.write(k, v)
    fs.release()
    fs = cv2.FileStorage(str(d / "extrinsics.yml"), cv2.FILE_STORAGE_WRITE)
    for k, v in (("R", c.R), ("T", c.T * square), ("R1", R1), ("R2", R2), ("P1", P1), ("P2", P2),
                 ("Q", Q)):
        fs.write(k, v)
    fs.release()


def same(a: StereoCalibration, b: StereoCalibration, tol=1e-9):
    for k in ("K1", "D1", "K2", "D2", "R", "T"):
        np.testing.assert_allclose(getattr(a, k), getattr(b, k), atol=tol, err_msg=k)
    assert tuple(a.image_size) == tuple(b.image_size)


def test_opencv_stereo_calib_layout_loads_from_either_file_or_the_directory(tmp_path):
    c = rig()
    write_stereo_calib(tmp_path, c)
    for p in (tmp_path, tmp_path / "intrinsics.yml", tmp_path / "extrinsics.yml"):
        same(load_calibration(p, image_size=SIZE), c)
    Rectifier(load_calibration(tmp_path, image_size=SIZE))


def test_a_file_without_image_size_needs_one_given(tmp_path):
    write_stereo_calib(tmp_path, rig())
    with pytest.raises(CalibrationError, match="no image size.*\\[camera\\] width and height"):
        load_calibration(tmp_path)
    # and our own layout without image_width / image_height
    own = tmp_path / "own.yaml"
    rig().save(own)
    text = "\n".join(line for line in own.read_text().splitlines()
                     if not line.startswith("image_"))
    own.write_text(text + "\n")
    with pytest.raises(CalibrationError, match="no image size"):
        load_calibration(own)
    same(load_calibration(own, image_size=SIZE), rig())


def test_stereo_calib_in_squares_is_a_clear_error(tmp_path):
    write_stereo_calib(tmp_path, rig(), square=1 / 0.025)      # the sample's default -s=1
    with pytest.raises(CalibrationError, match="T must be in metres.*-s square size"):
        load_calibration(tmp_path, image_size=SIZE)


def test_a_missing_partner_file_is_named(tmp_path):
    write_stereo_calib(tmp_path, rig())
    (tmp_path / "extrinsics.yml").unlink()
    with pytest.raises(CalibrationError, match="extrinsics.yml\\) is not beside it"):
        load_calibration(tmp_path / "intrinsics.yml", image_size=SIZE)


def test_ros_camera_info_round_trip(tmp_path):
    c = rig()
    save_camera_info(c, tmp_path / "left.yaml", tmp_path / "right.yaml")
    text = (tmp_path / "right.yaml").read_text()
    assert "distortion_model: plumb_bob" in text and "camera_name: rockstep/right" in text
    back = load_camera_info_pair(tmp_path / "left.yaml")
    same(back, c, tol=1e-9)
    # the directory, or the right file, finds the pair too
    same(load_calibration(tmp_path), c)
    same(load_calibration(tmp_path / "right.yaml"), c)


def test_a_hand_written_ros_pair_gives_the_baseline_from_the_projection(tmp_path):
    """camera_info as ROS's camera_calibration writes it: an identity rectification on the left,
    P_right[0,3] = -fx · B."""
    fx, B = 400.0, 0.07
    yaw = math.radians(1.0)
    R2 = cv2.Rodrigues(np.array([0.0, yaw, 0.0]))[0]

    def info(name, R, tx):
        m = lambda a: ", ".join(f"{v:.12g}" for v in np.ravel(a))  # noqa: E731
        return (f"image_width: 640\nimage_height: 480\ncamera_name: {name}\n"
                f"camera_matrix:\n  rows: 3\n  cols: 3\n  data: [420.5, 0, 321.2, 0, 421.1, 239.4, 0, 0, 1]\n"
                f"distortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n"
                f"  data: [-0.3, 0.1, 0, 0, 0]\nrectification_matrix:\n  rows: 3\n  cols: 3\n"
                f"  data: [{m(R)}]\nprojection_matrix:\n  rows: 3\n  cols: 4\n"
                f"  data: [{fx}, 0, 320, {tx}, 0, {fx}, 240, 0, 0, 0, 1, 0]\n")
    (tmp_path / "left_cam.yaml").write_text(info("stereo/left", np.eye(3), 0.0))
    (tmp_path / "right_cam.yaml").write_text(info("stereo/right", R2, -fx * B))
    c = load_calibration(tmp_path / "left_cam.yaml")
    assert c.baseline_m == pytest.approx(B)
    np.testing.assert_allclose(c.T.ravel(), R2.T @ np.array([-B, 0, 0]), atol=1e-12)
    np.testing.assert_allclose(c.R, R2.T, atol=1e-12)
    assert c.image_size == (640, 480) and c.K1[0, 0] == 420.5


def test_a_fisheye_camera_info_is_refused_by_name(tmp_path):
    save_camera_info(rig(), tmp_path / "left.yaml", tmp_path / "right.yaml")
    p = tmp_path / "left.yaml"
    p.write_text(p.read_text().replace("plumb_bob", "equidistant"))
    with pytest.raises(CalibrationError, match="'equidistant' is not supported"):
        load_calibration(p)


@pytest.mark.parametrize("layout", ["stereo_calib", "camera_info"])
def test_config_check_takes_each_layout(tmp_path, capsys, layout):
    c = rig()
    if layout == "stereo_calib":
        write_stereo_calib(tmp_path, c)
    else:
        save_camera_info(c, tmp_path / "left.yaml", tmp_path / "right.yaml")
    cfg = tmp_path / "c.toml"
    cfg.write_text(f"[driver]\nkind = 'serial'\n[camera]\nkind = 'opencv'\ncalibration = "
                   f"'{tmp_path}'\ndevice = '0'\nwidth = 640\nheight = 480\n")
    assert main(["config", "check", str(cfg)]) == 0, capsys.readouterr().err
    cfg.write_text(cfg.read_text().replace("width = 640", "width = 320"))
    assert main(["config", "check", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert ("320x480" in err) if layout == "camera_info" else ("fit a 320x480 image" in err), err
