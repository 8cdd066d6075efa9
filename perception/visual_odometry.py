"""Frame-to-frame visual odometry: KLT corners of the last frame, their depth, PnP in the next.

On a flat floor (the goal pad, a lab's carpet) the geometry fixes only height, roll and pitch;
ICP then leaves x, y and heading to dead reckoning, which drifts by a step's slip every step. The
floor's texture still fixes them: corners of the last frame's left image, lifted to 3D by its
depth, are tracked into the new left image (pyramidal Lucas-Kanade, checked backwards), and the
camera's motion is the PnP pose of those 3D points against their new pixels (RANSAC, then
Levenberg-Marquardt on the inliers). The result replaces the odometry increment as ICP's guess;
where the terrain constrains the pose ICP still decides.

Pure computation on arrays (OpenCV). A motion that is poorly supported (few inliers, a large
reprojection error, far from the odometry's increment) is refused with a reason, and the caller
keeps the odometry increment.
"""
from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np

from perception.stereo import as_grey


@dataclass(frozen=True)
class VoParams:
    max_corners: int = 400
    corner_quality: float = 0.01     # relative to the strongest corner
    corner_spacing_px: float = 7.0
    # Lucas-Kanade window: the tracker models a patch as translating only, and the view's
    # perspective change over a step biases that (measured on a 2 cm step: 0.08 mm at 21 px,
    # 0.02 mm at 11 px)
    window_px: int = 11
    pyramid_levels: int = 3
    max_fb_error_px: float = 0.3     # forward-backward tracking disagreement
    max_depth_step_m: float = 0.01   # a corner on a depth edge has no one depth
    reprojection_px: float = 1.0     # RANSAC inlier threshold
    min_inliers: int = 40
    min_inlier_ratio: float = 0.5
    max_rms_px: float = 0.5          # of the refined inliers
    # the odometry's increment is a few mm off per step; a motion much further away is wrong
    max_dev_m: float = 0.01
    max_dev_deg: float = 2.0


@dataclass
class VoResult:
    T_prev_cur: np.ndarray | None    # camera motion: maps current camera coords into the last's
    tracked: int = 0
    inliers: int = 0
    rms_px: float = float("nan")
    reason: str = ""                 # why it was refused, a short fixed phrase; "" if accepted
    detail: str = ""                 # the numbers behind the reason

    @property
    def ok(self) -> bool:
        return self.T_prev_cur is not None


def _rt_to_T(rvec, tvec) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = np.asarray(tvec, float).ravel()
    return T


def _depth_at(depth: np.ndarray, pts: np.ndarray, max_step_m: float) -> np.ndarray:
    """Bilinear depth at sub-pixel points; NaN where a neighbour is missing or the four
    neighbours span more than max_step_m (an occlusion edge)."""
    h, w = depth.shape
    x, y = pts[:, 0], pts[:, 1]
    x0 = np.floor(x).astype(np.int64)
    y0 = np.floor(y).astype(np.int64)
    out = np.full(len(pts), np.nan)
    ok = (x0 >= 0) & (y0 >= 0) & (x0 + 1 < w) & (y0 + 1 < h)
    x0, y0, fx, fy = x0[ok], y0[ok], (x - np.floor(x))[ok], (y - np.floor(y))[ok]
    d00, d01 = depth[y0, x0], depth[y0, x0 + 1]
    d10, d11 = depth[y0 + 1, x0], depth[y0 + 1, x0 + 1]
    quad = np.stack([d00, d01, d10, d11]).astype(np.float64)
    z = ((1 - fy) * ((1 - fx) * quad[0] + fx * quad[1]) + fy * ((1 - fx) * quad[2] + fx * quad[3]))
    span = quad.max(axis=0) - quad.min(axis=0)       # NaN if any neighbour is NaN
    z[~(span <= max_step_m)] = np.nan
    out[ok] = z
    return out


def frame_motion(prev_grey: np.ndarray, prev_depth_m: np.ndarray, cur_grey: np.ndarray,
                 K: np.ndarray, T_guess: np.ndarray | None = None,
                 p: VoParams = VoParams()) -> VoResult:
    """The camera's motion from the last frame to this one.

    prev_depth_m is the last frame's depth (metres along its optical axis, NaN where unknown);
    T_guess (camera motion, the odometry's) seeds the tracker and gates the answer.
    """
    prev_grey, cur_grey = as_grey(prev_grey), as_grey(cur_grey)
    if prev_grey.shape != cur_grey.shape or prev_grey.shape != prev_depth_m.shape:
        raise ValueError(f"visual odometry: image sizes differ (last {prev_grey.shape}, "
                         f"depth {prev_depth_m.shape}, this {cur_grey.shape})")
    K = np.asarray(K, float)
    valid = np.isfinite(prev_depth_m)
    if valid.sum() < p.min_inliers:
        return VoResult(None, reason="no depth")
    mask = valid.astype(np.uint8) * 255
    corners = cv2.goodFeaturesToTrack(prev_grey, p.max_corners, p.corner_quality,
                                      p.corner_spacing_px, mask=mask, blockSize=7)
    if corners is None or len(corners) < p.min_inliers:
        return VoResult(None, reason="no texture")
    p0 = corners.reshape(-1, 2).astype(np.float32)
    z = _depth_at(prev_depth_m, p0.astype(np.float64), p.max_depth_step_m)
    keep = np.isfinite(z)
    p0, z = p0[keep], z[keep]
    if len(p0) < p.min_inliers:
        return VoResult(None, reason="corners without depth")
    X = np.column_stack([(p0[:, 0] - K[0, 2]) / K[0, 0] * z, (p0[:, 1] - K[1, 2]) / K[1, 1] * z, z])
    T_cur_prev0 = np.linalg.inv(T_guess) if T_guess is not None else np.eye(4)
    # seed the tracker with where the odometry says the corners went
    rvec0 = cv2.Rodrigues(T_cur_prev0[:3, :3])[0]
    tvec0 = T_cur_prev0[:3, 3].reshape(3, 1).copy()
    pred, _ = cv2.projectPoints(X, rvec0, tvec0, K, None)
    p1 = pred.reshape(-1, 2).astype(np.float32)
    h, w = cur_grey.shape
    inside = (p1[:, 0] >= 0) & (p1[:, 0] < w) & (p1[:, 1] >= 0) & (p1[:, 1] < h)
    p0, p1, X = p0[inside], p1[inside], X[inside]
    if len(p0) < p.min_inliers:
        return VoResult(None, reason="corners leave the view")
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    lk = dict(winSize=(p.window_px, p.window_px), maxLevel=p.pyramid_levels, criteria=crit)
    p1, st, _ = cv2.calcOpticalFlowPyrLK(prev_grey, cur_grey, p0, p1.copy(),
                                         flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
    back, st_b, _ = cv2.calcOpticalFlowPyrLK(cur_grey, prev_grey, p1, p0.copy(),
                                             flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
    fb = np.linalg.norm(back - p0, axis=1)
    good = (st.ravel() == 1) & (st_b.ravel() == 1) & (fb < p.max_fb_error_px)
    X, uv = X[good], p1[good].astype(np.float64)
    tracked = int(good.sum())
    if tracked < p.min_inliers:
        return VoResult(None, tracked, reason="too few tracked corners", detail=str(tracked))
    ok, rvec, tvec, inl = cv2.solvePnPRansac(X, uv, K, None, rvec0.copy(), tvec0.copy(),
                                             useExtrinsicGuess=True, iterationsCount=100,
                                             reprojectionError=p.reprojection_px,
                                             confidence=0.999, flags=cv2.SOLVEPNP_ITERATIVE)
    n_in = 0 if inl is None else len(inl)
    if not ok or n_in < p.min_inliers or n_in < p.min_inlier_ratio * tracked:
        return VoResult(None, tracked, n_in, reason="too few inliers",
                        detail=f"{n_in} of {tracked}")
    inl = inl.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(X[inl], uv[inl], K, None, rvec, tvec)
    proj, _ = cv2.projectPoints(X[inl], rvec, tvec, K, None)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - uv[inl]) ** 2, axis=1))))
    if rms > p.max_rms_px:
        return VoResult(None, tracked, n_in, rms, reason="reprojection error",
                        detail=f"RMS {rms:.2f} px")
    T = np.linalg.inv(_rt_to_T(rvec, tvec))
    if T_guess is not None:
        D = np.linalg.inv(T_guess) @ T
        dev_deg = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(D[:3, :3]) - 1) / 2))))
        if np.linalg.norm(D[:3, 3]) > p.max_dev_m or dev_deg > p.max_dev_deg:
            return VoResult(None, tracked, n_in, rms, reason="far from the odometry",
                            detail=f"{np.linalg.norm(D[:3, 3]) * 1e3:.1f} mm / {dev_deg:.2f} deg")
    return VoResult(T, tracked, n_in, rms)


def body_motion(T_prev_cur_cam: np.ndarray, T_body_cam: np.ndarray) -> np.ndarray:
    """A camera motion as the body's increment (last body frame -> this one)."""
    return T_body_cam @ T_prev_cur_cam @ np.linalg.inv(T_body_cam)


def camera_motion(D_body: np.ndarray, T_body_cam: np.ndarray) -> np.ndarray:
    """A body increment as the camera's motion (the inverse of body_motion)."""
    return np.linalg.inv(T_body_cam) @ D_body @ T_body_cam


class VisualOdometry:
    """Tracks one frame to the next: `increment` gives the body's increment from the last frame
    it was given, or None (with the reason in `last`) when the images do not support one."""

    def __init__(self, params: VoParams = VoParams()):
        self.params = params
        self._prev: tuple[np.ndarray, np.ndarray] | None = None
        self.last: VoResult | None = None
        self.used = 0
        self.refused: dict[str, int] = {}
        self.times_s: deque[float] = deque(maxlen=10_000)     # the latest tracking times

    def reset(self) -> None:
        self._prev = None

    def increment(self, left_grey: np.ndarray | None, depth_m: np.ndarray | None,
                  K: np.ndarray | None, T_body_cam: np.ndarray,
                  D_guess: np.ndarray) -> np.ndarray | None:
        """The body increment since the last frame (4x4), given the odometry's D_guess."""
        if left_grey is None or depth_m is None or K is None:
            self._prev = None
            return None
        prev, self._prev = self._prev, (left_grey, depth_m)
        if prev is None:
            return None
        t0 = time.perf_counter()
        r = frame_motion(prev[0], prev[1], left_grey, K, camera_motion(D_guess, T_body_cam),
                         self.params)
        self.times_s.append(time.perf_counter() - t0)
        self.last = r
        if not r.ok:
            self.refused[r.reason] = self.refused.get(r.reason, 0) + 1
            return None
        self.used += 1
        return body_motion(r.T_prev_cur, T_body_cam)
