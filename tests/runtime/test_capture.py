"""Captures into the worker's frame slot: inline, and on a grab thread (OpenCV cameras)."""
import threading
import time
from multiprocessing import shared_memory

import numpy as np
import pytest

from firmware_iface.camera import CameraIntrinsics, StereoCamera, StereoFrame
from firmware_iface.errors import CameraTimeout
from runtime.capture import InlineCapture, ThreadedCapture, slot_views

W, H = 64, 48


class SlowCamera(StereoCamera):
    """A camera whose grab waits `delay_s` outside the GIL, like cv2 read + remap."""

    def __init__(self, delay_s=0.05, fail=False):
        super().__init__(timeout_s=0.3)
        self.intrinsics = CameraIntrinsics.from_fov(W, H, 1.0)
        self.delay_s, self.fail = delay_s, fail
        self.n = 0

    def _grab(self, timeout_s):
        time.sleep(self.delay_s)
        if self.fail:
            return None
        self.n += 1
        img = np.full((H, W), self.n, np.uint8)
        return StereoFrame(t_s=time.monotonic(), intrinsics=self.intrinsics, T_body_cam=np.eye(4),
                           baseline_m=0.06, left=img, right=img + 1)


@pytest.fixture
def shm():
    s = shared_memory.SharedMemory(create=True, size=W * H * 6)
    yield s, {"depth": 0, "left": W * H * 4, "right": W * H * 5}
    s.close()
    s.unlink()


def test_inline_capture_writes_the_slot_in_the_trigger(shm):
    s, off = shm
    cap = InlineCapture(SlowCamera(delay_s=0.0).open())
    cap.attach(s.name, off)
    assert cap.trigger(2.5) and cap.busy and not cap.trigger(2.6)
    f = cap.poll()
    assert f.t_s == 2.5 and f.depth_m is None and not cap.busy
    np.testing.assert_array_equal(slot_views(s.buf, off, (H, W))["right"], 2)
    f = None
    cap.close()


def test_threaded_capture_never_blocks_the_tick_and_delivers_into_the_slot(shm):
    s, off = shm
    cam = SlowCamera(delay_s=0.05).open()
    cap = ThreadedCapture(cam)
    cap.attach(s.name, off)
    ticks, frame = 0, None
    t0 = time.perf_counter()
    assert cap.trigger(1.0)
    trigger_s = time.perf_counter() - t0
    while frame is None:
        frame = cap.poll()
        ticks += 1
        time.sleep(0.002)               # a 500 Hz loop keeps ticking meanwhile
    assert ticks >= 10 and trigger_s < 0.05
    assert frame.t_s == 1.0                       # the trigger time, not the arrival time
    np.testing.assert_array_equal(frame.left, 1)
    np.testing.assert_array_equal(slot_views(s.buf, off, (H, W))["left"], 1)
    # a camera that times out surfaces as CameraTimeout from poll, and the capture is free again
    cam.fail = True
    assert cap.trigger(2.0)
    with pytest.raises(CameraTimeout):
        for _ in range(1000):
            cap.poll()
            time.sleep(0.002)
    assert not cap.busy
    frame = None
    cap.close()
    assert not any(t.name == "camera-grab" and t.is_alive() for t in threading.enumerate())
