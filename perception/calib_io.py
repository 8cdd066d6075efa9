"""Stereo calibration files in the layouts other tools write, read into StereoCalibration, and
ROS `camera_info` written from one.

- rockstep's own OpenCV FileStorage YAML (K1 D1 K2 D2 R T, image_width, image_height), as
  `rockstep calibrate` writes it;
- OpenCV's `stereo_calib` sample: `intrinsics.yml` (M1 D1 M2 D2) and `extrinsics.yml` (R T R1
  R2 P1 P2 Q), no image size;
- a ROS `camera_info` pair (`left.yaml`, `right.yaml`: camera_matrix, distortion_coefficients,
  rectification_matrix, projection_matrix, image size), as ROS's camera_calibration writes it.

A file without an image size takes the one the caller gives (the configured camera size);
without either it is a CalibrationError that says so. OpenCV reads all of these (plain YAML is
FileStorage too), so no YAML library is needed.
"""
from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from perception.stereo import CalibrationError, StereoCalibration, open_file_storage

ROS_MODELS = {5: "plumb_bob", 8: "rational_polynomial"}


def _keys(fs) -> set:
    return set(fs.root().keys())


def _mat(fs, path: Path, key: str) -> np.ndarray | None:
    node = fs.getNode(key)
    if node.empty():
        return None
    try:
        if node.isMap() and not node.getNode("data").empty():       # ROS: {rows, cols, data}
            rows, cols = int(node.getNode("rows").real()), int(node.getNode("cols").real())
            d = node.getNode("data")
            vals = np.array([d.at(i).real() for i in range(d.size())], float)
            if vals.size != rows * cols:
                raise CalibrationError(f"{path}: {key} holds {vals.size} values, not {rows}x{cols}")
            return vals.reshape(rows, cols)
        m = node.mat()
    except cv2.error:
        m = None
    if m is None:
        raise CalibrationError(f"{path}: {key} is not a matrix")
    return np.asarray(m, float)


def _size(fs, path: Path) -> tuple[int, int] | None:
    out = []
    for k in ("image_width", "image_height"):
        node = fs.getNode(k)
        if node.empty():
            return None
        v = node.real() if (node.isInt() or node.isReal()) else None
        if v is None or not math.isfinite(v) or v != int(v) or v <= 0:
            got = "a string" if node.isString() else repr(v) if v is not None else "no number"
            raise CalibrationError(f"{path}: {k} must be a positive whole number of pixels, "
                                   f"got {got}")
        out.append(int(v))
    return out[0], out[1]


def _need(values: dict, path: Path, keys) -> None:
    missing = [k for k in keys if values.get(k) is None]
    if missing:
        raise CalibrationError(f"{path}: missing keys {', '.join(missing)}")


def _build(path_text: str, values: dict, size, image_size, note: str = "") -> StereoCalibration:
    if size is None:
        if image_size is None:
            raise CalibrationError(f"{path_text}: no image size in the file (image_width, "
                                   "image_height); give it another way ([camera] width and height)")
        size = tuple(int(v) for v in image_size)
    try:
        return StereoCalibration(**values, image_size=size)
    except CalibrationError as e:
        raise CalibrationError(f"{path_text}: {e}{note}") from None


def _sibling(path: Path, a: str, b: str) -> Path | None:
    """path with `a` replaced by `b` in its name (left → right, intrinsics → extrinsics)."""
    name = path.name
    if a in name:
        return path.with_name(name.replace(a, b))
    if a.capitalize() in name:
        return path.with_name(name.replace(a.capitalize(), b.capitalize()))
    return None


def _first(d: Path, names) -> Path | None:
    return next((d / n for n in names if (d / n).is_file()), None)


def load_calibration(path: str | Path,
                     image_size: tuple[int, int] | None = None) -> StereoCalibration:
    """A stereo calibration from any layout above. `path` is a file of it (the partner file of a
    two-file layout is found beside it) or the directory holding it; `image_size` (width,
    height) stands in for a file that has none."""
    p = Path(path).expanduser()
    if p.is_dir():
        found = (_first(p, ("stereo_calibration.yaml", "stereo_calibration.yml"))
                 or _first(p, ("intrinsics.yml", "intrinsics.yaml"))
                 or _first(p, ("left.yaml", "left.yml")))
        if found is None:
            raise CalibrationError(f"{p}: no calibration in this directory (expected "
                                   "stereo_calibration.yaml, OpenCV stereo_calib's intrinsics.yml "
                                   "+ extrinsics.yml, or ROS camera_info left.yaml + right.yaml)")
        p = found
    fs = open_file_storage(p)
    try:
        keys = _keys(fs)
    finally:
        fs.release()
    if "K1" in keys:
        return _load_own(p, image_size)
    if "M1" in keys or {"R", "T"} <= keys:        # stereo_calib's intrinsics or extrinsics
        return load_stereo_calib(p, image_size)
    if "camera_matrix" in keys:
        return load_camera_info_pair(p, image_size=image_size)
    raise CalibrationError(f"{p}: not a stereo calibration this reader knows (keys "
                           f"{', '.join(sorted(keys)) or 'none'}; expected K1 D1 K2 D2 R T, OpenCV "
                           "stereo_calib's M1 D1 M2 D2 + R T, or ROS camera_info)")


def _load_own(p: Path, image_size) -> StereoCalibration:
    fs = open_file_storage(p)
    try:
        values = {k: _mat(fs, p, k) for k in ("K1", "D1", "K2", "D2", "R", "T")}
        size = _size(fs, p)
        rms = fs.getNode("rms_px")
        rms_px = float(rms.real()) if not rms.empty() else float("nan")
    finally:
        fs.release()
    _need(values, p, values)
    calib = _build(str(p), values, size, image_size)
    calib.rms_px = rms_px
    return calib


def load_stereo_calib(path: str | Path, image_size=None) -> StereoCalibration:
    """OpenCV's stereo_calib sample output: intrinsics.yml (M1 D1 M2 D2) and extrinsics.yml
    (R T); `path` is either, the other is found beside it."""
    p = Path(path)
    fs = open_file_storage(p)
    try:
        is_intr = "M1" in _keys(fs)
    finally:
        fs.release()
    names = ("intrinsics", "extrinsics") if is_intr else ("extrinsics", "intrinsics")
    other = _sibling(p, *names)
    if other is None or not other.is_file():
        want = "extrinsics" if is_intr else "intrinsics"
        fallback = _first(p.parent, (f"{want}.yml", f"{want}.yaml"))
        if fallback is None:
            raise CalibrationError(f"{p}: OpenCV stereo_calib layout, but its {want} file "
                                   f"({want}.yml) is not beside it")
        other = fallback
    intr, extr = (p, other) if is_intr else (other, p)
    values = {}
    for f, keys in ((intr, ("M1", "D1", "M2", "D2")), (extr, ("R", "T"))):
        fs = open_file_storage(f)
        try:
            got = {k: _mat(fs, f, k) for k in keys}
            size = _size(fs, f) if f is intr else None
        finally:
            fs.release()
        _need(got, f, keys)
        values.update(got)
    values = {"K1": values["M1"], "D1": values["D1"], "K2": values["M2"], "D2": values["D2"],
              "R": values["R"], "T": values["T"]}
    return _build(f"{intr} + {extr.name}", values, size, image_size,
                  note=" (stereo_calib writes T in the unit of its -s square size: give it in "
                       "metres)" if np.linalg.norm(values["T"]) > 1.0 else "")


def _read_camera_info(p: Path) -> dict:
    fs = open_file_storage(p)
    try:
        out = {k: _mat(fs, p, k) for k in ("camera_matrix", "distortion_coefficients",
                                            "rectification_matrix", "projection_matrix")}
        model = fs.getNode("distortion_model")
        out["model"] = model.string() if not model.empty() else ""
        out["size"] = _size(fs, p)
    finally:
        fs.release()
    _need(out, p, ("camera_matrix", "distortion_coefficients", "rectification_matrix",
                   "projection_matrix"))
    n = out["distortion_coefficients"].size
    if out["model"] and out["model"] not in ROS_MODELS.values():
        raise CalibrationError(f"{p}: distortion_model {out['model']!r} is not supported "
                               f"(rockstep rectifies with OpenCV's pinhole model: plumb_bob or "
                               f"rational_polynomial)")
    if out["projection_matrix"].shape != (3, 4):
        raise CalibrationError(f"{p}: projection_matrix must be 3x4, got "
                               f"{out['projection_matrix'].shape}")
    if n == 0:
        out["distortion_coefficients"] = np.zeros((1, 5))
    return out


def load_camera_info_pair(left: str | Path, right: str | Path | None = None,
                          image_size=None) -> StereoCalibration:
    """A ROS camera_info pair: each camera's intrinsics, and the extrinsics from the two
    rectifications and the right projection (R = R2ᵀ R1, T = R2ᵀ (P2[0,3] / P2[0,0], 0, 0))."""
    a = Path(left)
    b = Path(right) if right is not None else None
    if b is None:
        b = _sibling(a, "left", "right")
        if b is None and "right" in a.name.lower():
            a, b = _sibling(a, "right", "left"), a
        if b is None or a is None:
            raise CalibrationError(f"{left}: a ROS camera_info file whose name holds neither "
                                   "'left' nor 'right': name the pair left*.yaml / right*.yaml")
    if not b.is_file():
        raise CalibrationError(f"{a}: ROS camera_info, but its partner {b.name} is not beside it")
    L, R = _read_camera_info(a), _read_camera_info(b)
    if L["size"] is not None and R["size"] is not None and L["size"] != R["size"]:
        raise CalibrationError(f"{a} + {b.name}: image sizes differ ({L['size']} and {R['size']})")
    P2 = R["projection_matrix"]
    if not P2[0, 0] > 0:
        raise CalibrationError(f"{b}: projection_matrix has no focal length (P[0,0] = {P2[0, 0]})")
    R1, R2 = L["rectification_matrix"], R["rectification_matrix"]
    t_rect = np.array([P2[0, 3] / P2[0, 0], P2[1, 3] / P2[1, 1] if P2[1, 1] else 0.0, 0.0])
    values = {"K1": L["camera_matrix"], "D1": L["distortion_coefficients"],
              "K2": R["camera_matrix"], "D2": R["distortion_coefficients"],
              "R": R2.T @ R1, "T": (R2.T @ t_rect).reshape(3, 1)}
    return _build(f"{a} + {b.name}", values, L["size"] or R["size"], image_size)


def _ros_matrix(name: str, a: np.ndarray) -> str:
    rows, cols = a.shape
    data = ", ".join(f"{v:.12g}" for v in a.reshape(-1))
    return f"{name}:\n  rows: {rows}\n  cols: {cols}\n  data: [{data}]\n"


def save_camera_info(calib: StereoCalibration, left: str | Path, right: str | Path,
                     camera_name: str = "rockstep") -> None:
    """The calibration as a ROS camera_info pair (rectification and projection from OpenCV's
    stereoRectify with alpha 0, as ROS's stereo calibrator writes them)."""
    n = calib.D1.size
    if n not in ROS_MODELS and n != 4:
        raise CalibrationError(f"ROS camera_info has no distortion model for {n} coefficients "
                               "(plumb_bob: 5, rational_polynomial: 8)")
    R1, R2, P1, P2, _Q, _a, _b = cv2.stereoRectify(calib.K1, calib.D1, calib.K2, calib.D2,
                                                   tuple(calib.image_size), calib.R, calib.T,
                                                   flags=cv2.CALIB_ZERO_DISPARITY, alpha=0.0)
    w, h = calib.image_size
    for path, side, K, D, Rr, P in ((left, "left", calib.K1, calib.D1, R1, P1),
                                    (right, "right", calib.K2, calib.D2, R2, P2)):
        d = np.asarray(D, float).reshape(1, -1)
        if d.size == 4:
            d = np.c_[d, np.zeros((1, 1))]
        text = (f"image_width: {w}\nimage_height: {h}\ncamera_name: {camera_name}/{side}\n"
                + _ros_matrix("camera_matrix", np.asarray(K, float))
                + f"distortion_model: {ROS_MODELS[d.size]}\n"
                + _ros_matrix("distortion_coefficients", d)
                + _ros_matrix("rectification_matrix", np.asarray(Rr, float))
                + _ros_matrix("projection_matrix", np.asarray(P, float)))
        Path(path).write_text(text)
