"""OpenCVStereoCamera: a real stereo camera through cv2.VideoCapture, rectified on the host.

One side-by-side UVC device (left half, right half) or two devices. A reader thread per device
keeps only the newest frame with its monotonic receive time, so `grab` never blocks longer than
its timeout even if the driver's read hangs; a device that stops delivering (read fails) makes
every later grab raise CameraError instead of waiting.

A device that is a video file (a recorded side-by-side stream, for the bench) plays at its
recorded frame rate and starts over at its end, as a live camera would keep delivering.
"""
from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from firmware_iface.camera import CameraIntrinsics, StereoCamera, StereoFrame
from firmware_iface.errors import CameraError
from perception.stereo import Rectifier, StereoCalibration

log = logging.getLogger(__name__)

READ_JOIN_S = 1.0        # longest wait on close for a reader to leave cap.read()


class _Reader:
    """Newest frame of one capture device, read on a daemon thread."""

    def __init__(self, cap, name: str, clock: Callable[[], float], period_s: float = 0.0,
                 rewind: bool = False):
        self.cap, self.name, self.clock = cap, name, clock
        self.period_s = period_s       # > 0: pace reads (a file would be read as fast as it decodes)
        self.rewind = rewind
        self.cond = threading.Condition()
        self.image = None
        self.t_s = 0.0
        self.count = 0
        self.error: str | None = None
        self._stop = False
        self.thread = threading.Thread(target=self._run, name=f"camera-{name}", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        next_s = self.clock()
        rewound = False
        while not self._stop:
            if self.period_s > 0:
                time.sleep(max(next_s - self.clock(), 0.0))
                next_s = max(next_s + self.period_s, self.clock() - self.period_s)
            try:
                ok, img = self.cap.read()
            except cv2.error as e:
                ok, img = False, None
                log.warning("%s: %s", self.name, e)
            if (not ok or img is None) and self.rewind and not rewound:
                # the end of a video file: from the start again (once per frame, so an
                # unreadable file still ends in an error)
                self.cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                rewound = True
                continue
            rewound = False
            t = self.clock()
            with self.cond:
                if not ok or img is None:
                    self.error = f"{self.name} stopped delivering frames (device gone?)"
                    self.cond.notify_all()
                    return
                self.image, self.t_s = img, t
                self.count += 1
                self.cond.notify_all()

    def wait_newer(self, count: int, deadline: float):
        with self.cond:
            while self.count <= count and self.error is None:
                left = deadline - self.clock()
                if left <= 0:
                    return None
                self.cond.wait(left)
            if self.error is not None:
                raise CameraError(self.error)
            return self.image, self.t_s, self.count

    def stop(self) -> None:
        self._stop = True


class OpenCVStereoCamera(StereoCamera):
    def __init__(self, device: str | int, calibration: StereoCalibration, T_body_cam: np.ndarray,
                 layout: str = "side_by_side", device_right: str | int | None = None,
                 timeout_s: float = 1.0, max_skew_s: float = 0.02,
                 capture_factory: Callable = cv2.VideoCapture,
                 clock: Callable[[], float] = time.monotonic):
        super().__init__(timeout_s)
        if layout not in ("side_by_side", "two_devices"):
            raise ValueError(f"camera layout {layout!r}: expected side_by_side or two_devices")
        if layout == "two_devices" and device_right in (None, ""):
            raise ValueError("camera layout two_devices needs a right device")
        self.devices = [_device(device)] + ([_device(device_right)] if layout == "two_devices" else [])
        self.layout = layout
        self.calibration = calibration
        self.rectifier = Rectifier(calibration)
        # frames are delivered in the rectified left camera's frame
        self.T_body_cam = np.asarray(T_body_cam, float) @ self.rectifier.T_left_rect
        self.max_skew_s = max_skew_s
        self._factory = capture_factory
        self._clock = clock
        self._readers: list[_Reader] = []
        self._caps = []
        self._seen = []

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self.rectifier.intrinsics

    def _open(self) -> None:
        for dev in self.devices:
            cap = self._factory(dev)
            if cap is None or not cap.isOpened():
                self._release()
                raise CameraError(f"could not open capture device {dev!r}")
            self._caps.append(cap)
        self._readers = []
        for cap, dev in zip(self._caps, self.devices):
            period_s, rewind = 0.0, False
            if isinstance(dev, str) and Path(dev).is_file():
                fps = cap.get(cv2.CAP_PROP_FPS)
                period_s, rewind = 1.0 / (fps if 1.0 <= fps <= 1000.0 else 30.0), True
            self._readers.append(_Reader(cap, f"device {dev!r}", self._clock, period_s, rewind))
        self._seen = [0] * len(self._readers)

    def _close(self) -> None:
        self._release()

    def _release(self) -> None:
        for r in self._readers:
            r.stop()
        readers = dict(zip(map(id, self._caps), self._readers))
        for c in self._caps:
            # never free a device under a read: a reader still inside cap.read() would touch
            # released memory (a segfault of the whole process); a read that will not return
            # leaves its device open instead
            r = readers.get(id(c))
            if r is not None:
                r.thread.join(timeout=READ_JOIN_S)
                if r.thread.is_alive():
                    log.warning("%s: still inside read() %.1f s after close; left open",
                                r.name, READ_JOIN_S)
                    continue
            try:
                c.release()
            except cv2.error:
                pass
        self._readers, self._caps = [], []

    def _grab(self, timeout_s: float) -> StereoFrame | None:
        deadline = self._clock() + timeout_s
        got = []
        for k, r in enumerate(self._readers):
            res = r.wait_newer(self._seen[k], deadline)
            if res is None:
                return None
            got.append(res)
        if len(got) == 2 and abs(got[0][1] - got[1][1]) > self.max_skew_s:
            # take the next pair rather than two moments far apart
            late = int(np.argmin([got[0][1], got[1][1]]))
            res = self._readers[late].wait_newer(got[late][2], deadline)
            if res is None:
                return None
            got[late] = res
        for k, g in enumerate(got):
            self._seen[k] = g[2]
        if self.layout == "side_by_side":
            img = got[0][0]
            if img.shape[1] % 2:
                raise CameraError(f"side-by-side frame width {img.shape[1]} is odd")
            half = img.shape[1] // 2
            left, right = img[:, :half], img[:, half:]
            t_s = got[0][1]
        else:
            left, right = got[0][0], got[1][0]
            t_s = 0.5 * (got[0][1] + got[1][1])
        left, right = _grey(left), _grey(right)
        w, h = self.calibration.image_size
        if left.shape != (h, w) or right.shape != (h, w):
            raise CameraError(f"camera delivers {left.shape[1]}x{left.shape[0]} images, the "
                              f"calibration is for {w}x{h}")
        left, right = self.rectifier.rectify(left, right)
        return StereoFrame(t_s=t_s, intrinsics=self.intrinsics, T_body_cam=self.T_body_cam.copy(),
                           baseline_m=self.rectifier.baseline_m, left=left, right=right)


def _device(d):
    if isinstance(d, str) and d.strip().isdigit():
        return int(d)
    return d


def _grey(img: np.ndarray) -> np.ndarray:
    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
