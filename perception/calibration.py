"""Checkerboard stereo calibration (OpenCV): corners, per-camera intrinsics, then the pair.

Pure computation on images in memory; `rockstep calibrate` does the file I/O.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from perception.stereo import CalibrationError, StereoCalibration

log = logging.getLogger(__name__)

_SUBPIX = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)


def parse_board(text: str) -> tuple[int, int]:
    """'9x6' -> (9, 6) inner corners."""
    try:
        cols, rows = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"board {text!r}: expected inner corners as COLSxROWS, e.g. 9x6") from None
    if cols < 2 or rows < 2:
        raise ValueError(f"board {text!r}: needs at least 2x2 inner corners")
    return cols, rows


def board_points(board: tuple[int, int], square_m: float) -> np.ndarray:
    cols, rows = board
    g = np.zeros((rows * cols, 3), np.float32)
    g[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square_m
    return g


def find_corners(image: np.ndarray, board: tuple[int, int]) -> np.ndarray | None:
    """(N, 1, 2) float32 sub-pixel corners, or None if the whole board is not found."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    ok, corners = cv2.findChessboardCorners(
        grey, board, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not ok:
        return None
    return cv2.cornerSubPix(grey, corners, (5, 5), (-1, -1), _SUBPIX)


@dataclass
class CalibrationReport:
    calibration: StereoCalibration
    rms_px: float                   # stereo reprojection RMS
    rms_left_px: float
    rms_right_px: float
    views_used: int
    views_rejected: list[int]


def calibrate_stereo(pairs: list[tuple[np.ndarray, np.ndarray]], board: tuple[int, int],
                     square_m: float, min_views: int = 5) -> CalibrationReport:
    """Calibrate a stereo pair from checkerboard views (left, right images of the same moment)."""
    if not square_m > 0:
        raise ValueError(f"square size must be > 0 m, got {square_m}")
    if not pairs:
        raise CalibrationError("no image pairs given")
    size = (pairs[0][0].shape[1], pairs[0][0].shape[0])
    obj = board_points(board, square_m)
    obj_pts, left_pts, right_pts, rejected = [], [], [], []
    for k, (left, right) in enumerate(pairs):
        for name, img in (("left", left), ("right", right)):
            if (img.shape[1], img.shape[0]) != size:
                raise CalibrationError(f"view {k}: {name} image is {img.shape[1]}x{img.shape[0]}, "
                                       f"the first is {size[0]}x{size[1]}")
        cl, cr = find_corners(left, board), find_corners(right, board)
        if cl is None or cr is None:
            rejected.append(k)
            log.info("view %d: board not found in %s", k, "left" if cl is None else "right")
            continue
        obj_pts.append(obj)
        left_pts.append(cl)
        right_pts.append(cr)
    if len(obj_pts) < min_views:
        raise CalibrationError(f"the {board[0]}x{board[1]} board was found in only {len(obj_pts)} "
                               f"of {len(pairs)} views; need at least {min_views}")
    rms_l, K1, D1, _, _ = cv2.calibrateCamera(obj_pts, left_pts, size, None, None)
    rms_r, K2, D2, _, _ = cv2.calibrateCamera(obj_pts, right_pts, size, None, None)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-6)
    rms, K1, D1, K2, D2, R, T, _, _ = cv2.stereoCalibrate(
        obj_pts, left_pts, right_pts, K1, D1, K2, D2, size, criteria=crit,
        flags=cv2.CALIB_USE_INTRINSIC_GUESS)
    calib = StereoCalibration(K1, D1, K2, D2, R, T, size, float(rms))
    return CalibrationReport(calib, float(rms), float(rms_l), float(rms_r), len(obj_pts), rejected)
