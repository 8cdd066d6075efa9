"""SimCameraProcess: the simulated stereo camera as a sensor of its own, off the control thread.

pybullet is not thread-safe and holds the GIL while it renders, so a camera rendered in the
control process stalls the loop for the whole render (about 50 ms at 320 x 240). Here a spawned
process keeps its own pybullet DIRECT client with the same terrain and robot model. A trigger
snapshots the true body pose and joint angles at that instant (the camera is physically on the
body) and sends only those; the process poses its robot copy, renders with the same
SimStereoCamera code, and writes the images straight into a shared-memory frame slot (the
perception worker's). The loop polls for the frame and never waits for it in real time.

The true pose goes from the world to the render process only; `poll` returns the frame (views
into the slot) with the trigger time, never the pose. Frames are exactly those the in-process
camera renders for the same state, so lockstep runs stay reproducible.
"""
from __future__ import annotations

import logging
import multiprocessing as mp
import time
from multiprocessing import shared_memory

import numpy as np

from firmware_iface.camera import CameraIntrinsics, StereoFrame
from firmware_iface.errors import CameraError, CameraTimeout
from firmware_iface.lifecycle import Openable

log = logging.getLogger(__name__)

FRAME_LAYERS = (("depth", np.float32), ("left", np.uint8), ("right", np.uint8))


def slot_views(buf, offsets: dict, shape: tuple) -> dict:
    """numpy views of a frame slot: depth float32, left/right uint8, at the given byte offsets."""
    return {name: np.ndarray(shape, dtype, buffer=buf, offset=offsets[name])
            for name, dtype in FRAME_LAYERS}


def _render_main(terrain_shm: str, terrain_meta: dict, limits, camera_kwargs: dict, conn_req,
                 conn_done, ready, nice: int = 0, cpus: set | None = None) -> None:
    """Entry point of the render process."""
    import os

    from firmware_iface.lifecycle import die_with_parent
    die_with_parent()            # a killed controller takes its camera process with it
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s camera: %(message)s")
    if nice > 0:
        os.nice(nice)        # a simulated sensor: it must not preempt the control loop's process
    if cpus:
        os.sched_setaffinity(0, cpus)     # off the control loop's core
    from sim_backend.camera import SimStereoCamera
    from sim_backend.terrain import Terrain
    from sim_backend.world import BasePose, SimWorld

    tshm = shared_memory.SharedMemory(name=terrain_shm)
    heights = np.array(np.ndarray(terrain_meta["shape"], np.float64, buffer=tshm.buf))
    tshm.close()
    world = SimWorld(Terrain(heights, terrain_meta["cell_m"], terrain_meta["origin_xy"],
                             terrain_meta["name"]), limits=limits)
    cam = SimStereoCamera(world, own_world=True, **camera_kwargs)     # this world only renders
    K = cam.intrinsics
    shape = (K.height, K.width)
    shm, views = None, None
    ready.set()
    try:
        while True:
            msg = conn_req.recv()
            if msg is None:
                break
            if msg[0] == "target":
                if shm is not None:
                    views = None
                    shm.close()
                shm = shared_memory.SharedMemory(name=msg[1])
                views = slot_views(shm.buf, msg[2], shape)
                continue
            _, token, t_s, pos, quat, q = msg
            t0, c0 = time.perf_counter(), time.process_time()
            world.reset_robot(np.asarray(q), pos, quat)
            # the same matrix the in-process camera builds from the same pose: identical images
            T = BasePose(np.asarray(pos), np.asarray(quat), np.zeros(3), np.zeros(3)).matrix
            frame = cam.frame_at(T, t_s)
            if frame.depth_m is not None:
                views["depth"][...] = frame.depth_m
            if frame.left is not None:
                views["left"][...] = frame.left
                views["right"][...] = frame.right
            conn_done.send((token, frame.depth_m is not None, frame.left is not None,
                            time.perf_counter() - t0, time.process_time() - c0))
    except (EOFError, KeyboardInterrupt):
        pass
    finally:
        views = None
        if shm is not None:
            shm.close()
        world.close()


class SimCameraProcess(Openable):
    """Parent-side handle. Protocol of an asynchronous camera: `attach(shm_name, offsets)` once,
    then `trigger(t_s)` (False while a capture is in flight), `poll()` never blocks, `wait(s)`
    blocks (lockstep). A frame's arrays are views into the attached slot, valid until the next
    trigger. A render that does not come back within `timeout_s` raises CameraTimeout from poll;
    a dead process raises CameraError and is restarted by `restart()`."""

    def __init__(self, world, intrinsics: CameraIntrinsics, T_body_cam: np.ndarray,
                 baseline_m: float = 0.06, min_range_m: float = 0.08, max_range_m: float = 1.2,
                 mode: str = "ideal", timeout_s: float = 1.0, start_timeout_s: float = 60.0,
                 nice: int = 0, cpus: set | None = None, sensor=None):
        self._world = world            # ground truth: read at the trigger, sent to the renderer only
        self.intrinsics = intrinsics
        self.T_body_cam = np.asarray(T_body_cam, float)
        self.baseline_m = float(baseline_m)
        self.mode = mode
        self.timeout_s, self.start_timeout_s = timeout_s, start_timeout_s
        self.nice, self.cpus = nice, cpus
        self._terrain_shm = None
        self._camera_kwargs = dict(intrinsics=intrinsics, T_body_cam=self.T_body_cam,
                                   baseline_m=baseline_m, min_range_m=min_range_m,
                                   max_range_m=max_range_m, mode=mode, sensor=sensor)
        if sensor is not None and sensor.calibration is not None and mode == "rendered":
            # the renderer's frames are rectified: they carry the rectified camera's geometry
            from sim_backend.camera import PhysicalPair
            geo = PhysicalPair(sensor, self.T_body_cam)
            self.intrinsics, self.T_body_cam, self.baseline_m = (geo.intrinsics, geo.T_body_cam,
                                                                 geo.baseline_m)
        self._ctx = mp.get_context("spawn")
        self._proc = None
        self._target = None
        self._views = None
        self._shm = None
        self._token = 0
        self._in_flight: tuple | None = None      # (token, t_s, wall trigger time)
        self.frames = 0
        self.timeouts = 0
        self.restarts = 0
        self.render_s: list[float] = []         # per frame, the render process's wall time
        self.render_cpu_s: list[float] = []     # ... and its CPU time (what the load does not add)

    # -- life cycle ---------------------------------------------------------------------------
    def _spawn(self) -> None:
        ctx = self._ctx
        self._req_r, self._req_w = ctx.Pipe(duplex=False)
        self._done_r, self._done_w = ctx.Pipe(duplex=False)
        self._ready = ctx.Event()
        self._spawned_at = time.monotonic()
        t = self._world.terrain
        if self._terrain_shm is None:
            # the terrain goes by shared memory: pickled, it would make a restart from the tick
            # write a megabyte into the new process's pipe while the loop waits
            H = np.ascontiguousarray(t.heights, np.float64)
            self._terrain_shm = shared_memory.SharedMemory(create=True, size=max(H.nbytes, 1))
            np.ndarray(H.shape, np.float64, buffer=self._terrain_shm.buf)[...] = H
        meta = {"shape": tuple(t.heights.shape), "cell_m": t.cell_m,
                "origin_xy": tuple(t.origin_xy), "name": t.name}
        self._proc = ctx.Process(target=_render_main, name="rockstep-camera", daemon=True,
                                 args=(self._terrain_shm.name, meta, self._world.limits,
                                       self._camera_kwargs, self._req_r, self._done_w,
                                       self._ready, self.nice, self.cpus))
        self._proc.start()
        self._in_flight = None
        if self._target is not None:
            self._req_w.send(("target", *self._target))

    def _open(self) -> None:
        self._spawn()
        if not self._ready.wait(self.start_timeout_s):
            self._kill()
            raise CameraError(f"camera render process did not start within {self.start_timeout_s} s")
        log.info("camera render process up (pid %d)", self._proc.pid)

    def _kill(self) -> None:
        if self._proc is not None and self._proc.is_alive():
            self._proc.kill()
            self._proc.join(5)

    def _close(self) -> None:
        if self._proc is not None:
            if self._proc.is_alive():
                try:
                    self._req_w.send(None)
                except (OSError, BrokenPipeError):
                    pass
                self._proc.join(3)
            self._kill()
            self._proc = None
        self._views = None
        if self._shm is not None:
            self._shm.close()
            self._shm = None
        if self._terrain_shm is not None:
            self._terrain_shm.close()
            self._terrain_shm.unlink()
            self._terrain_shm = None

    def restart(self, wait: bool = False) -> None:
        """Kill and start again; wait=False returns at once (triggers are refused until it is up)."""
        log.warning("restarting the camera render process")
        self._kill()
        self.restarts += 1
        self._spawn()
        if wait and not self._ready.wait(self.start_timeout_s):
            raise CameraError("camera render process did not come back")

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def health(self) -> str:
        if self._proc is None or not self._proc.is_alive():
            return "dead"
        return "ok" if self._ready.is_set() else "starting"

    # -- frames -------------------------------------------------------------------------------
    def attach(self, shm_name: str, offsets: dict) -> None:
        """Render into this shared-memory frame slot (byte offsets of depth, left, right)."""
        K = self.intrinsics
        self._target = (shm_name, dict(offsets))
        if self._shm is not None:
            self._views = None
            self._shm.close()
        self._shm = shared_memory.SharedMemory(name=shm_name)
        self._views = slot_views(self._shm.buf, offsets, (K.height, K.width))
        if self._proc is not None:
            self._req_w.send(("target", *self._target))

    @property
    def busy(self) -> bool:
        return self._in_flight is not None

    def trigger(self, t_s: float) -> bool:
        """Start a capture of the body as it is now; False when one is in flight or the process
        is not up."""
        self._require_open()
        if self._in_flight is not None or self._target is None or self.health() != "ok":
            return False
        w = self._world
        base = w.base_pose()
        q, _ = w.joint_state()
        self._token += 1
        # plain floats (exact), not arrays: pickling arrays costs several times more in the tick
        self._req_w.send(("frame", self._token, float(t_s), base.pos.tolist(),
                          base.quat_xyzw.tolist(), q.tolist()))
        self._in_flight = (self._token, float(t_s), time.monotonic())
        return True

    def cancel(self) -> None:
        """Forget the capture in flight (its frame will be ignored when it arrives)."""
        self._in_flight = None

    def _receive(self) -> StereoFrame | None:
        try:
            token, has_depth, has_stereo, render_s, render_cpu_s = self._done_r.recv()
        except (EOFError, OSError):
            self._in_flight = None
            raise CameraError("camera render process died") from None
        if self._in_flight is None or token != self._in_flight[0]:
            return None          # a cancelled capture's frame
        t_s = self._in_flight[1]
        self._in_flight = None
        self.frames += 1
        self.render_s.append(render_s)
        self.render_cpu_s.append(render_cpu_s)
        v = self._views
        return StereoFrame(t_s=t_s, intrinsics=self.intrinsics, T_body_cam=self.T_body_cam.copy(),
                           baseline_m=self.baseline_m, depth_m=v["depth"] if has_depth else None,
                           left=v["left"] if has_stereo else None,
                           right=v["right"] if has_stereo else None, seq=self.frames)

    def poll(self) -> StereoFrame | None:
        """The triggered frame once it is in the slot; never blocks."""
        while self._done_r.poll():
            frame = self._receive()
            if frame is not None:
                return frame
        if self._in_flight is not None:
            if not self._proc.is_alive():
                self._in_flight = None
                raise CameraError("camera render process died")
            if time.monotonic() - self._in_flight[2] > self.timeout_s:
                self._in_flight = None
                self.timeouts += 1
                raise CameraTimeout(f"no frame within {self.timeout_s:.2f} s", self.timeout_s)
        return None

    def wait(self, timeout_s: float | None = None) -> StereoFrame | None:
        """Block until the triggered frame is in the slot (lockstep)."""
        deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        while self._in_flight is not None:
            if self._done_r.poll(0.05):
                frame = self._receive()
                if frame is not None:
                    return frame
            elif not self._proc.is_alive():
                self._in_flight = None
                raise CameraError("camera render process died")
            elif time.monotonic() > deadline:
                self._in_flight = None
                self.timeouts += 1
                raise CameraTimeout(f"no frame within {self.timeout_s:.2f} s", self.timeout_s)
        return None
