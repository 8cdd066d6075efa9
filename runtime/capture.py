"""Camera captures for the perception worker's frame slot: triggered in the tick, delivered later.

Every capture source speaks one small protocol (`attach`, `trigger`, `poll`, `wait`, `cancel`,
`busy`): the tick triggers a capture and later polls for the frame, whose arrays then lie in the
worker's shared-memory frame slot, so handing it to the worker copies nothing.

- `InlineCapture`: `camera.grab()` inside the trigger (the frame is ready at once). For lockstep,
  where the tick's wall time does not matter and everything stays in one process.
- `ThreadedCapture`: `camera.grab()` on a thread. For cameras whose grab waits in C code that
  releases the GIL (OpenCV capture and remap), so the thread does not stall the ticks.
- `sim_backend.camera_proc.SimCameraProcess`: the simulated camera in a render process of its own
  (pybullet holds the GIL while it renders, so a thread would not help there).
"""
from __future__ import annotations

import logging
import queue
import threading
import time
from multiprocessing import shared_memory

import numpy as np

from firmware_iface.camera import StereoCamera, StereoFrame
from firmware_iface.errors import CameraError, CameraTimeout

log = logging.getLogger(__name__)


def _into_slot(frame: StereoFrame, views: dict) -> StereoFrame:
    """Copy a grabbed frame into the slot; the returned frame's arrays are the slot's views."""
    depth = left = right = None
    if frame.depth_m is not None:
        views["depth"][...] = frame.depth_m
        depth = views["depth"]
    if frame.left is not None and frame.right is not None:
        views["left"][...] = frame.left
        views["right"][...] = frame.right
        left, right = views["left"], views["right"]
    return StereoFrame(t_s=frame.t_s, intrinsics=frame.intrinsics, T_body_cam=frame.T_body_cam,
                       baseline_m=frame.baseline_m, left=left, right=right, depth_m=depth,
                       seq=frame.seq)


def slot_views(buf, offsets: dict, shape: tuple) -> dict:
    """numpy views of a frame slot (the layout runtime.perception_proc.FrameSpec.offsets gives)."""
    return {"depth": np.ndarray(shape, np.float32, buffer=buf, offset=offsets["depth"]),
            "left": np.ndarray(shape, np.uint8, buffer=buf, offset=offsets["left"]),
            "right": np.ndarray(shape, np.uint8, buffer=buf, offset=offsets["right"])}


class InlineCapture:
    """Grab in the trigger; the frame is ready at the next poll."""

    def __init__(self, camera: StereoCamera):
        self.camera = camera
        self._shm = None
        self._views = None
        self._ready: StereoFrame | None = None

    def attach(self, shm_name: str, offsets: dict) -> None:
        K = self.camera.intrinsics
        self._shm = shared_memory.SharedMemory(name=shm_name)
        self._views = slot_views(self._shm.buf, offsets, (K.height, K.width))

    @property
    def busy(self) -> bool:
        return self._ready is not None

    def trigger(self, t_s: float) -> bool:
        if self._ready is not None:
            return False
        frame = self.camera.grab()
        frame.t_s = t_s
        self._ready = _into_slot(frame, self._views)
        return True

    def poll(self) -> StereoFrame | None:
        frame, self._ready = self._ready, None
        return frame

    def wait(self, timeout_s: float | None = None) -> StereoFrame | None:
        return self.poll()

    def cancel(self) -> None:
        self._ready = None

    def health(self) -> str:
        return "ok"

    def close(self) -> None:
        self._views = None
        if self._shm is not None:
            self._shm.close()
            self._shm = None


class ThreadedCapture(InlineCapture):
    """Grab on a daemon thread; the tick only sets a request and later picks up the result."""

    def __init__(self, camera: StereoCamera, timeout_s: float | None = None):
        super().__init__(camera)
        self.timeout_s = camera.timeout_s if timeout_s is None else timeout_s
        self._requests: queue.SimpleQueue = queue.SimpleQueue()
        self._results: queue.SimpleQueue = queue.SimpleQueue()
        self._token = 0
        self._in_flight: tuple | None = None      # (token, t_s, wall trigger time)
        self.timeouts = 0
        self._thread = threading.Thread(target=self._run, name="camera-grab", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            req = self._requests.get()
            if req is None:
                return
            token, t_s = req
            try:
                frame = _into_slot(self.camera.grab(), self._views)
                frame.t_s = t_s
                self._results.put((token, frame, None))
            except CameraError as e:
                self._results.put((token, None, e))

    @property
    def busy(self) -> bool:
        return self._in_flight is not None

    def trigger(self, t_s: float) -> bool:
        if self._in_flight is not None:
            return False
        self._token += 1
        self._in_flight = (self._token, t_s, time.monotonic())
        self._requests.put((self._token, t_s))
        return True

    def _take(self, item) -> StereoFrame | None:
        token, frame, err = item
        if self._in_flight is None or token != self._in_flight[0]:
            return None
        self._in_flight = None
        if err is not None:
            raise err
        return frame

    def poll(self) -> StereoFrame | None:
        while True:
            try:
                item = self._results.get_nowait()
            except queue.Empty:
                break
            frame = self._take(item)
            if frame is not None:
                return frame
        if self._in_flight is not None and time.monotonic() - self._in_flight[2] > self.timeout_s + 0.5:
            # the camera's own timeout should have fired: the grab is stuck in the driver
            self._in_flight = None
            self.timeouts += 1
            raise CameraTimeout(f"grab thread gave no frame within {self.timeout_s + 0.5:.2f} s")
        return None

    def wait(self, timeout_s: float | None = None) -> StereoFrame | None:
        deadline = time.monotonic() + (self.timeout_s + 0.5 if timeout_s is None else timeout_s)
        while self._in_flight is not None:
            try:
                item = self._results.get(timeout=max(deadline - time.monotonic(), 0.0))
            except queue.Empty:
                self._in_flight = None
                self.timeouts += 1
                raise CameraTimeout("grab thread gave no frame in time") from None
            frame = self._take(item)
            if frame is not None:
                return frame
        return None

    def cancel(self) -> None:
        self._in_flight = None

    def close(self) -> None:
        self._requests.put(None)
        self._thread.join(self.timeout_s + 1.0)
        super().close()
