"""Stereo front end: calibration file, rectification, SGBM disparity, validity masks, depth.

A calibration is OpenCV's stereo model (K1, D1, K2, D2, R, T and the image size) in a FileStorage
YAML. Rectification gives a pinhole pair with the right camera at +baseline along x. SGBM
disparity is masked by the disparity search range (which is the range limit), left-right
consistency (OpenCV's disp12MaxDiff check), uniqueness, speckle filtering, the near side of
disparity jumps and, optionally, texture (local grey-level deviation of the left image), then becomes a depth image (NaN invalid) for perception.clouds.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numba as nb
import numpy as np

from firmware_iface.camera import CameraIntrinsics

MATRIX_KEYS = ("K1", "D1", "K2", "D2", "R", "T")
# A stereo head a small legged robot carries: T is in metres, so a millimetre calibration
# (|T| of tens) is caught, and so is the 0.1 mm of a degenerate one.
BASELINE_RANGE_M = (1e-3, 1.0)


class CalibrationError(ValueError):
    """A stereo calibration file is missing keys or holds inconsistent values."""


def open_file_storage(path: Path):
    """An OpenCV FileStorage opened for reading, or a CalibrationError naming the file and why."""
    if not path.is_file():
        raise CalibrationError(f"{path}: no such calibration file")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as e:
        # OpenCV's parser error surfaces as cv2.error or, from the constructor, SystemError
        raise CalibrationError(f"{path}: not a readable OpenCV FileStorage YAML ({e})") from None
    if not fs.isOpened():
        raise CalibrationError(f"{path}: not an OpenCV FileStorage file")
    return fs


@dataclass
class StereoCalibration:
    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray
    image_size: tuple[int, int]      # (width, height) px
    rms_px: float = float("nan")

    def __post_init__(self):
        self.validate()

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.T))

    def validate(self, source: str = "calibration") -> None:
        shapes = {"K1": (3, 3), "K2": (3, 3), "R": (3, 3)}
        for k, shp in shapes.items():
            a = np.asarray(getattr(self, k), dtype=np.float64)
            if a.shape != shp:
                raise CalibrationError(f"{source}: {k} must be {shp[0]}x{shp[1]}, got shape {a.shape}")
            setattr(self, k, a)
        for k in ("D1", "D2"):
            a = np.asarray(getattr(self, k), dtype=np.float64).reshape(-1)
            if a.size not in (4, 5, 8, 12, 14):
                raise CalibrationError(f"{source}: {k} must hold 4, 5, 8, 12 or 14 distortion "
                                       f"coefficients, got {a.size}")
            setattr(self, k, a.reshape(1, -1))
        t = np.asarray(self.T, dtype=np.float64).reshape(-1)
        if t.size != 3:
            raise CalibrationError(f"{source}: T must hold 3 values, got {t.size}")
        self.T = t.reshape(3, 1)
        for k in MATRIX_KEYS:
            if not np.isfinite(getattr(self, k)).all():
                raise CalibrationError(f"{source}: {k} holds non-finite values")
        w, h = (int(v) for v in self.image_size)
        if w <= 0 or h <= 0:
            raise CalibrationError(f"{source}: image size must be positive, got {w}x{h}")
        self.image_size = (w, h)
        for k in ("K1", "K2"):
            K = getattr(self, k)
            if not (K[0, 0] > 0 and K[1, 1] > 0 and 0 <= K[0, 2] <= w and 0 <= K[1, 2] <= h):
                raise CalibrationError(f"{source}: {k} (fx {K[0, 0]:.1f}, fy {K[1, 1]:.1f}, "
                                       f"cx {K[0, 2]:.1f}, cy {K[1, 2]:.1f}) does not fit a {w}x{h} image")
        # a rotation is orthonormal with det +1: diag(2, 0.5, 1) has det 1 and is none
        ortho = float(np.abs(self.R.T @ self.R - np.eye(3)).max())
        if ortho > 1e-3 or abs(np.linalg.det(self.R) - 1.0) > 1e-3:
            raise CalibrationError(f"{source}: R is not a rotation (|R^T R - I| max {ortho:.4f}, "
                                   f"det {np.linalg.det(self.R):.4f})")
        if not self.baseline_m > BASELINE_RANGE_M[0]:
            raise CalibrationError(f"{source}: baseline |T| = {self.baseline_m:g} m is too small "
                                   f"(at least {BASELINE_RANGE_M[0]} m)")
        if self.baseline_m > BASELINE_RANGE_M[1]:
            raise CalibrationError(f"{source}: baseline |T| = {self.baseline_m:g} m is over "
                                   f"{BASELINE_RANGE_M[1]} m: T must be in metres (in "
                                   f"millimetres? then it is {self.baseline_m / 1000:g} m)")

    # -- FileStorage YAML -------------------------------------------------------------------
    def save(self, path: str | Path) -> None:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
        try:
            fs.write("image_width", int(self.image_size[0]))
            fs.write("image_height", int(self.image_size[1]))
            for k in MATRIX_KEYS:
                fs.write(k, np.asarray(getattr(self, k), dtype=np.float64))
            fs.write("rms_px", float(self.rms_px))
        finally:
            fs.release()

    @classmethod
    def load(cls, path: str | Path) -> "StereoCalibration":
        p = Path(path)
        fs = open_file_storage(p)
        try:
            values = {}
            missing = []
            for k in MATRIX_KEYS:
                node = fs.getNode(k)
                try:
                    m = None if node.empty() else node.mat()
                except cv2.error:
                    raise CalibrationError(f"{p}: {k} is not a matrix") from None
                if m is None:
                    missing.append(k)
                values[k] = m
            size = []
            for k in ("image_width", "image_height"):
                node = fs.getNode(k)
                if node.empty():
                    missing.append(k)
                    size.append(0)
                    continue
                v = node.real() if (node.isInt() or node.isReal()) else None
                if v is None or not math.isfinite(v) or v != int(v) or v <= 0:
                    got = "a string" if node.isString() else repr(v) if v is not None else "no number"
                    raise CalibrationError(f"{p}: {k} must be a positive whole number of pixels, "
                                           f"got {got}")
                size.append(int(v))
            if missing:
                raise CalibrationError(f"{p}: missing keys {', '.join(missing)} "
                                       f"(expected {', '.join(MATRIX_KEYS)}, image_width, image_height)")
            rms = fs.getNode("rms_px")
            rms_px = float(rms.real()) if not rms.empty() else float("nan")
        finally:
            fs.release()
        try:
            return cls(**values, image_size=(size[0], size[1]), rms_px=rms_px)
        except CalibrationError as e:
            raise CalibrationError(f"{p}: {e}") from None


class Rectifier:
    """Undistort-and-rectify maps of a calibration: a pinhole pair, right camera at +B along x."""

    def __init__(self, calib: StereoCalibration, alpha: float = 0.0):
        self.calib = calib
        size = calib.image_size
        R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(calib.K1, calib.D1, calib.K2, calib.D2, size,
                                                     calib.R, calib.T, alpha=alpha,
                                                     flags=cv2.CALIB_ZERO_DISPARITY)
        self.R1, self.R2, self.P1, self.P2, self.Q = R1, R2, P1, P2, Q
        self._maps = (cv2.initUndistortRectifyMap(calib.K1, calib.D1, R1, P1, size, cv2.CV_16SC2),
                      cv2.initUndistortRectifyMap(calib.K2, calib.D2, R2, P2, size, cv2.CV_16SC2))
        self.intrinsics = CameraIntrinsics(size[0], size[1], float(P1[0, 0]), float(P1[1, 1]),
                                           float(P1[0, 2]), float(P1[1, 2]))
        self.baseline_m = float(-P2[0, 3] / P2[0, 0])
        if not self.baseline_m > 0:
            raise CalibrationError("rectified right camera is not to the right of the left one "
                                   f"(baseline {self.baseline_m:.4f} m): swap the cameras")
        # the rectified left camera is rotated by R1 from the physical left camera
        self.T_left_rect = np.eye(4)
        self.T_left_rect[:3, :3] = R1.T

    def rectify(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w, h = self.calib.image_size
        for name, img in (("left", left), ("right", right)):
            if img.shape[1] != w or img.shape[0] != h:
                raise ValueError(f"{name} image is {img.shape[1]}x{img.shape[0]}, calibration is {w}x{h}")
        (m1a, m1b), (m2a, m2b) = self._maps
        return (cv2.remap(left, m1a, m1b, cv2.INTER_LINEAR),
                cv2.remap(right, m2a, m2b, cv2.INTER_LINEAR))


@dataclass(frozen=True)
class StereoParams:
    num_disparities: int = 96        # search width (multiple of 16); nearer than f B / (min + num)
                                     # ground is mismatched, not dropped, so cover the near field
    min_disparity: int = 16          # nearest range = f B / (min + num), farthest = f B / min
    block_size: int = 5
    uniqueness_pct: int = 15
    lr_max_diff_px: int = 1          # left-right consistency tolerance
    speckle_window_px: int = 60
    speckle_range_px: int = 2
    texture_window_px: int = 7
    # grey levels (0: off). A flat patch's match is already refused by SGBM's own uniqueness
    # and left-right checks; on real images (Middlebury Motorcycle) a 3-level threshold removed
    # mostly correct pixels, and every higher one was worse
    texture_min_std: float = 0.0
    min_range_m: float = 0.08
    max_range_m: float = 1.2
    # sgbm (5 paths), 3way (faster), hh (8 paths, two passes), hh4 (4 paths, one pass, cheaper:
    # every match it keeps is checked against the half pass, whose own matches need all 8)
    mode: str = "hh4"
    edge_max_jump_px: float = 2.0    # drop pixels within edge_window_px of a larger disparity
    edge_window_px: int = 5          # jump, and the rim of every invalid region (0: keep them)
    # at a jump drop only the pixels on its near side (disparity above the window's mid-range):
    # SGBM's fattening gives background pixels the foreground's disparity, never the reverse,
    # so the far side's pixels beside a jump are kept
    edge_near_side_only: bool = True
    # a jump also needs a step between neighbouring pixels over this many px within the window
    # (0: the window's range over edge_max_jump_px alone). A near surface's disparity slopes by B / rho px a pixel (rho: its
    # plane's distance from the camera), so the window's range flags every surface whose plane
    # passes within ~0.12 m of the camera, rock tops beside the feet included; a step does not.
    edge_step_px: float = 2.0
    # SGBM leaves the left min + num columns invalid (their search would leave the right image).
    # Padding both images on the left by that much lets it match them; a match whose right
    # window reaches the padding is dropped. A wide search then costs no columns.
    pad_left: bool = False
    # The near field, nearer than f B / (min + num), is mismatched inside the search, not
    # dropped. A second pass on the pair at half resolution (padded on the left) searches
    # near_num_disparities from min / 2, i.e. twice as far in full-resolution pixels, for a
    # quarter of the cost per disparity: a full-resolution match is kept only where the half-
    # resolution one agrees within near_tol_px (full-resolution px), and a pixel the half pass
    # puts beyond the full search (within 8 px of its end or nearer) takes the half pass's value.
    near_pass: bool = True
    near_num_disparities: int = 96
    near_block_size: int = 3
    near_mode: str = "hh"            # the half pass's SGBM variant ("": mode)
    near_tol_px: float = 2.0
    # a full-resolution match the half pass has no value for is kept where the half pass's
    # values within near_window_px all lie inside the full search (no near surface around it)
    # and it lies within their range (near_tol_px); the window must reach across the band the
    # half pass's own edge mask leaves around a near rock (its 5 px at half resolution plus
    # the rim: 12 px), or that band's mismatches stay unchecked
    near_window_px: int = 15
    near_range_check: bool = True
    # and it is dropped where a near surface to its right hides its match from the right
    # camera (the full pass's left-right check cannot see a surface beyond its search)
    near_shadow: bool = True
    # the full pass leaves its left min + num columns unmatched (without pad_left); the half
    # pass, padded, matches them: take its values there too (half-resolution depth, checked by
    # its own left-right, uniqueness and edge tests only)
    near_strip: bool = False
    near_strip_min_px: float = 60.0  # ... only where its value is at least this (full-res px):
                                     # beyond ~0.27 m half-resolution depth is often 1 cm off


_MODES = {"sgbm": cv2.STEREO_SGBM_MODE_SGBM, "3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
          "hh": cv2.STEREO_SGBM_MODE_HH, "hh4": cv2.STEREO_SGBM_MODE_HH4}


class StereoMatcher:
    """SGBM on a rectified grey pair, disparity (px, NaN invalid) and depth (m, NaN invalid)."""

    def __init__(self, p: StereoParams = StereoParams()):
        if p.num_disparities % 16 or p.num_disparities <= 0:
            raise ValueError(f"num_disparities must be a positive multiple of 16, got {p.num_disparities}")
        if p.block_size % 2 == 0 or p.block_size < 1:
            raise ValueError(f"block_size must be odd, got {p.block_size}")
        if p.mode not in _MODES:
            raise ValueError(f"stereo mode {p.mode!r}: expected one of {tuple(_MODES)}")
        self.p = p
        area = p.block_size * p.block_size
        self.sgbm = cv2.StereoSGBM_create(
            minDisparity=p.min_disparity, numDisparities=p.num_disparities, blockSize=p.block_size,
            P1=8 * area, P2=32 * area, disp12MaxDiff=p.lr_max_diff_px,
            uniquenessRatio=p.uniqueness_pct, speckleWindowSize=p.speckle_window_px,
            speckleRange=p.speckle_range_px, mode=_MODES[p.mode])
        self.near = None
        if p.near_pass:
            if p.near_window_px < 1:
                raise ValueError(f"near_window_px must be >= 1, got {p.near_window_px}")
            if p.near_num_disparities % 16 or p.near_num_disparities <= 0:
                raise ValueError("near_num_disparities must be a positive multiple of 16, got "
                                 f"{p.near_num_disparities}")
            self.near = StereoMatcher(replace(
                p, min_disparity=p.min_disparity // 2, num_disparities=p.near_num_disparities,
                block_size=p.near_block_size, pad_left=True, near_pass=False,
                mode=p.near_mode or p.mode,
                speckle_window_px=max(p.speckle_window_px // 4, 1)))

    def texture_mask(self, left: np.ndarray) -> np.ndarray:
        img = left.astype(np.float32)
        k = (self.p.texture_window_px, self.p.texture_window_px)
        mean = cv2.boxFilter(img, -1, k)
        sq = cv2.boxFilter(img * img, -1, k)
        return (sq - mean * mean) >= self.p.texture_min_std ** 2

    def disparity(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """(H, W) float32 disparity in px, NaN invalid."""
        if left.shape != right.shape:
            raise ValueError(f"left {left.shape} and right {right.shape} images differ in size")
        l8 = as_grey(left)
        r8 = as_grey(right)
        disp = self._single(l8, r8)
        if self.near is None:
            return disp
        h, w = l8.shape
        half = (w // 2, h // 2)
        dh = self.near.disparity(cv2.resize(l8, half, interpolation=cv2.INTER_AREA),
                                 cv2.resize(r8, half, interpolation=cv2.INTER_AREA))
        dh = 2.0 * cv2.resize(dh, (w, h), interpolation=cv2.INTER_NEAREST)
        top = self.p.min_disparity + self.p.num_disparities - 8
        ok = np.isfinite(dh)
        k = np.ones((self.p.near_window_px, self.p.near_window_px), np.uint8)
        hi = cv2.dilate(np.where(ok, dh, np.float32(-1.0)).astype(np.float32, copy=False), k)
        lo = cv2.erode(np.where(ok, dh, np.float32(1e6)).astype(np.float32, copy=False), k)
        strip = (self.p.min_disparity + self.p.num_disparities
                 if self.p.near_strip and not self.p.pad_left else 0)
        _merge_near(disp, dh, hi, lo, np.float32(top), np.float32(self.p.near_tol_px),
                    self.p.near_range_check, self.p.near_shadow, strip,
                    np.float32(self.p.near_strip_min_px))
        return disp

    def _single(self, l8: np.ndarray, r8: np.ndarray) -> np.ndarray:
        pad = self.p.min_disparity + self.p.num_disparities if self.p.pad_left else 0
        if pad:
            raw = self.sgbm.compute(cv2.copyMakeBorder(l8, 0, 0, pad, 0, cv2.BORDER_REPLICATE),
                                    cv2.copyMakeBorder(r8, 0, 0, pad, 0, cv2.BORDER_REPLICATE))[:, pad:]
        else:
            raw = self.sgbm.compute(l8, r8)
        disp = raw.astype(np.float32) / 16.0
        bad = raw <= (self.p.min_disparity - 1) * 16
        if self.p.texture_min_std > 0:
            bad |= ~self.texture_mask(l8)
        if pad:
            # matched into the padding, or with the window reaching it (a replicated edge
            # matches anything): the right image's window must lie inside it
            inside = np.arange(disp.shape[1], dtype=np.float32) - (self.p.block_size // 2 + 1)
            bad |= disp > inside
        disp[bad] = np.nan
        if self.p.edge_max_jump_px > 0:
            disp[self.edge_mask(disp)] = np.nan
        return disp

    def edge_mask(self, disp: np.ndarray) -> np.ndarray:
        """Pixels near a depth discontinuity or an invalid region.

        SGBM's window straddles an occlusion edge and gives the background pixels beside a rock
        the rock's disparity (foreground fattening), always on the same side of the rock in the
        left image: a sideways shift of the rock's outline that ICP turns into lateral and yaw
        drift. Removing a window's width around every jump and hole removes it."""
        ok = np.isfinite(disp)
        k = np.ones((self.p.edge_window_px, self.p.edge_window_px), np.uint8)
        hi = cv2.dilate(np.where(ok, disp, np.float32(-1e6)).astype(np.float32, copy=False), k)
        lo = cv2.erode(np.where(ok, disp, np.float32(1e6)).astype(np.float32, copy=False), k)
        # next to an invalid pixel inside the image (erosion ignores the border, as dilation)
        rim = cv2.erode(ok.view(np.uint8), np.ones((3, 3), np.uint8)) == 0
        if self.p.edge_step_px > 0:
            step = np.zeros(disp.shape, np.uint8)
            _steps(np.ascontiguousarray(disp, dtype=np.float32), np.float32(self.p.edge_step_px),
                   step)
            jump = (cv2.dilate(step, k) > 0) & (hi - lo > self.p.edge_max_jump_px)
        else:
            jump = hi - lo > self.p.edge_max_jump_px
        if self.p.edge_near_side_only:
            with np.errstate(invalid="ignore"):
                jump &= disp > 0.5 * (hi + lo)
        return ok & (jump | rim)

    def depth(self, left: np.ndarray, right: np.ndarray, fx: float, baseline_m: float) -> np.ndarray:
        """(H, W) float32 depth along the optical axis, NaN where invalid or out of range."""
        d = self.disparity(left, right)
        with np.errstate(divide="ignore", invalid="ignore"):
            z = (fx * baseline_m) / d
        z[~((z >= self.p.min_range_m) & (z <= self.p.max_range_m))] = np.nan
        return z.astype(np.float32)


@nb.njit(cache=True)
def _merge_near(disp, dh, hi, lo, top, tol, range_check, shadow, strip, strip_min):
    """The near pass's verdict on the full pass's disparities, in place (all float32, dh the
    half pass upsampled, hi / lo its largest / smallest value within the window):

    - a match is kept where the half pass agrees within tol, or where the half pass has no
      value but its window's values lie inside the full search (below top) and, with
      range_check, bracket the match within tol;
    - with shadow, a match is dropped where a near surface (half-pass value at or above top)
      to its right covers its right-image column (u - d >= the leftmost column u' - d' any
      near pixel u' > u covers, less tol): hidden from the right camera;
    - a pixel left without a match takes a near half-pass value, and so does one in the
      columns left of strip (the full pass's unsearched strip; 0: none) where its value is at
      least strip_min.
    The tests hold the plain-numpy expressions it must reproduce bit for bit."""
    h, w = disp.shape
    for v in range(h):
        for u in range(w):
            d = disp[v, u]
            e = dh[v, u]
            if e == e:                                   # the half pass has a value
                keep = abs(d - e) <= tol
            else:
                keep = hi[v, u] >= 0 and hi[v, u] < top
                if keep and range_check:
                    keep = d >= lo[v, u] - tol and d <= hi[v, u] + tol
            if not keep:
                disp[v, u] = np.nan
        if shadow:
            cover = np.float32(np.inf)                   # over the columns right of u
            for u in range(w - 1, -1, -1):
                d = disp[v, u]
                if np.float32(u) - d >= cover - tol:
                    disp[v, u] = np.nan
                e = dh[v, u]
                if e == e and e >= top:
                    c = np.float32(u) - e
                    if c < cover:
                        cover = c
        for u in range(w):
            e = dh[v, u]
            if e == e and (e >= top or (u < strip and e >= strip_min)) and disp[v, u] != disp[v, u]:
                disp[v, u] = e


@nb.njit(cache=True)
def _steps(disp, step_px, out):
    """out (uint8, zeros) = 1 at both pixels of every pair of horizontal or vertical
    neighbours whose disparities (float32, NaN invalid) differ by more than step_px. The tests
    hold the plain-numpy expression it must reproduce."""
    h, w = disp.shape
    for v in range(h):
        for u in range(w):
            d = disp[v, u]
            if d != d:
                continue
            if u + 1 < w:
                e = disp[v, u + 1]
                if abs(d - e) > step_px:                 # False for a NaN neighbour
                    out[v, u] = 1
                    out[v, u + 1] = 1
            if v + 1 < h:
                e = disp[v + 1, u]
                if abs(d - e) > step_px:
                    out[v, u] = 1
                    out[v + 1, u] = 1


def warmup() -> None:
    """Compile (or load from the numba cache) the near-pass and edge-step kernels."""
    z = np.zeros((2, 3), np.float32)
    _merge_near(z.copy(), z, z, z, np.float32(1.0), np.float32(1.0), True, True, 0,
                np.float32(0.0))
    _steps(z, np.float32(1.0), np.zeros((2, 3), np.uint8))


def as_grey(img: np.ndarray) -> np.ndarray:
    """A contiguous 8-bit grey image (BGR converted, other depths clipped to 0..255)."""
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(img)


def depth_from_frame(frame, matcher: StereoMatcher | None = None,
                     rectifier: Rectifier | None = None) -> np.ndarray:
    """A StereoFrame's depth image: its ideal depth, or SGBM on its (rectified) pair."""
    if frame.depth_m is not None:
        return frame.depth_m
    if frame.left is None or frame.right is None:
        raise ValueError("frame has neither a depth image nor a left/right pair")
    if matcher is None:
        raise ValueError("an image frame needs a StereoMatcher")
    left, right = frame.left, frame.right
    if rectifier is not None:
        left, right = rectifier.rectify(left, right)
    return matcher.depth(left, right, frame.intrinsics.fx, frame.baseline_m)
