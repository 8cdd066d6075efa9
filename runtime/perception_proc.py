"""The perception worker process and its shared-memory transport.

The control loop hands a frame to a separate (spawned) process and gets maps and a pose
correction back, without pickling images: frames go through one shared-memory frame slot (a
camera may render straight into it), maps come back through three result slots, and only small
metadata travels on queues. The loop never blocks on the worker in wall-clock mode (`poll`); in
lockstep it waits for a frame's result at capture time + latency budget (`wait`). A receiver
thread takes each result off the process queue (reading and unpickling the records: a
millisecond of CPU and up to several of wall time while the worker is still writing), so the
loop only picks up results already received. A worker that
dies or stops beating its heartbeat is detected (`health`) and can be restarted; the shared
memory survives it.

Slot reuse is safe by protocol: only one frame is in flight. A result's maps are handed out as
fresh read-only views of its slot, and the loop names the slot each job writes into: one whose
earlier views are all gone (weak references), so the planner can keep reading a map it took
while newer results arrive, and taking a result copies nothing.
"""
from __future__ import annotations

import importlib
import logging
import multiprocessing as mp
import os
import queue
import threading
import time
import weakref
from dataclasses import dataclass, field
from multiprocessing import shared_memory
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

MAP_LAYERS = ("heights", "bound", "cost", "measured")   # measured: fused heights before filling
MAX_BACKOFF = 16    # the hang timeout grows to at most this multiple over repeated restarts
RESULT_SLOTS = 3    # the current map, one the planner may still be reading, one being written
NOOP = "noop"       # a queue item the other side skips: each queue's first put, made at the start


@dataclass(frozen=True)
class FrameSpec:
    height: int
    width: int

    @property
    def nbytes(self) -> int:
        px = self.height * self.width
        return px * 4 + 2 * px     # depth float32 + left/right uint8

    @property
    def offsets(self) -> dict:
        """Byte offsets of the layers in the slot (for a camera writing into it)."""
        px = self.height * self.width
        return {"depth": 0, "left": px * 4, "right": px * 5}


@dataclass(frozen=True)
class MapSpec:
    shape: tuple
    cell_m: float
    origin_xy: tuple

    @property
    def nbytes(self) -> int:
        return len(MAP_LAYERS) * int(np.prod(self.shape)) * 8


def frame_views(buf, spec: FrameSpec) -> dict[str, np.ndarray]:
    h, w, off = spec.height, spec.width, spec.offsets
    depth = np.ndarray((h, w), np.float32, buffer=buf, offset=off["depth"])
    left = np.ndarray((h, w), np.uint8, buffer=buf, offset=off["left"])
    right = np.ndarray((h, w), np.uint8, buffer=buf, offset=off["right"])
    return {"depth": depth, "left": left, "right": right}


def map_views(buf, spec: MapSpec) -> dict[str, np.ndarray]:
    n = int(np.prod(spec.shape)) * 8
    return {name: np.ndarray(spec.shape, np.float64, buffer=buf, offset=i * n)
            for i, name in enumerate(MAP_LAYERS)}


@dataclass
class Job:
    seq: int
    t_capture_s: float
    pose_guess: np.ndarray          # 4×4 world ← body at capture, the controller's estimate
    K: np.ndarray                   # 3×3 intrinsics
    T_body_cam: np.ndarray
    baseline_m: float
    has_depth: bool
    has_stereo: bool
    prior: dict | None = None       # ground known without the camera (the start footprint plane)
    out_slot: int = 0               # result slot to write the maps into (chosen by the loop)


@dataclass
class Result:
    seq: int
    t_capture_s: float
    pose: np.ndarray                # 4×4 corrected world ← body at capture time
    accepted: bool                  # False: ICP rejected (jump gate, degenerate): ignore the pose
    maps: dict = field(default_factory=dict)    # read-only views into shared memory: heights, bound, cost
    stats: dict = field(default_factory=dict)   # stage timings (s) and counters
    t_done_wall_s: float = 0.0
    records: list = field(default_factory=list)  # telemetry records the worker made of the frame


def _load_factory(path: str):
    module, _, name = path.partition(":")
    return getattr(importlib.import_module(module), name)


def _worker_main(factory_path: str, factory_kwargs: dict, frame_spec: FrameSpec, map_spec: MapSpec,
                 frame_shm: str, result_shms: list[str], inbox, outbox, heartbeat, ready,
                 nice: int = 0, initial_slot: int | None = None, cpus: set | None = None) -> None:
    """Entry point of the spawned process."""
    from firmware_iface.lifecycle import die_with_parent
    die_with_parent()            # a killed controller takes its worker with it
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s perception: %(message)s")
    if nice > 0:
        # below the control loop: woken by a frame, the worker must not preempt the loop's
        # process on a shared core (on the robot the loop runs SCHED_FIFO anyway)
        os.nice(nice)
    if cpus:
        os.sched_setaffinity(0, cpus)     # off the control loop's core
    fshm = shared_memory.SharedMemory(name=frame_shm)
    rshm = [shared_memory.SharedMemory(name=n) for n in result_shms]
    frames = frame_views(fshm.buf, frame_spec)
    results = [map_views(s.buf, map_spec) for s in rshm]
    if initial_slot is not None:
        # a restarted worker resumes from the maps its predecessor sent last (the loop keeps
        # that slot leased while it shows them, so it is intact)
        factory_kwargs = dict(factory_kwargs, initial_map={
            name: np.array(a) for name, a in results[initial_slot].items()})
    pipeline = _load_factory(factory_path)(map_spec=map_spec, **factory_kwargs)
    if hasattr(pipeline, "warmup"):
        pipeline.warmup()
    from runtime.warmup import JitWatch
    jit = JitWatch("perception worker")      # a kernel compiled mid-frame is a warm-up gap
    heartbeat.value = time.monotonic()
    outbox.put(NOOP)         # its feeder thread starts now, not after the first frame's work
    ready.set()
    while True:
        heartbeat.value = time.monotonic()
        try:
            job = inbox.get(timeout=0.05)
        except queue.Empty:
            continue
        if job is None:
            break
        if isinstance(job, str) and job == NOOP:
            continue
        t0, c0, started = time.perf_counter(), time.process_time(), time.monotonic()
        frame = {k: v.copy() for k, v in frames.items()}   # free the slot's contents at once
        out = pipeline.process(job, depth=frame["depth"] if job.has_depth else None,
                               left=frame["left"] if job.has_stereo else None,
                               right=frame["right"] if job.has_stereo else None)
        dst = results[job.out_slot]
        for name in MAP_LAYERS:
            dst[name][...] = out.maps[name]
        stats = dict(out.stats)
        stats["worker_total_s"] = time.perf_counter() - t0
        stats["worker_cpu_s"] = time.process_time() - c0     # what the machine's load does not add
        stats["started_wall"] = started                     # (monotonic) the job's start here
        compiled = jit.check()
        if compiled:
            stats["jit_compiled"] = " ".join(compiled)
        outbox.put((job.seq, job.t_capture_s, out.pose, out.accepted, job.out_slot, stats,
                    time.monotonic(), getattr(out, "records", [])))
        heartbeat.value = time.monotonic()
    for s in [fshm, *rshm]:
        s.close()


class PerceptionWorker:
    """Parent-side handle of the perception process."""

    def __init__(self, frame_spec: FrameSpec, map_spec: MapSpec, factory: str,
                 factory_kwargs: dict | None = None, hang_timeout_s: float = 2.0,
                 start_timeout_s: float = 60.0, nice: int = 0, cpus: set | None = None):
        self.frame_spec, self.map_spec = frame_spec, map_spec
        self.factory, self.factory_kwargs = factory, dict(factory_kwargs or {})
        self.hang_timeout_s, self.start_timeout_s = hang_timeout_s, start_timeout_s
        self.nice, self.cpus = nice, cpus
        self._initial_slot: int | None = None
        self._ctx = mp.get_context("spawn")
        self._frame_shm = shared_memory.SharedMemory(create=True, size=frame_spec.nbytes)
        self._result_shm = [shared_memory.SharedMemory(create=True, size=map_spec.nbytes)
                            for _ in range(RESULT_SLOTS)]
        self._frames = frame_views(self._frame_shm.buf, frame_spec)
        self._leases: list[list] = [[] for _ in range(RESULT_SLOTS)]   # weakrefs to handed-out views
        self._last_slot = -1
        self._proc = None
        self._seq = 0
        self.in_flight: int | None = None
        self.restarts = 0
        self._backoff = 1               # hang timeout multiplier: doubled per restart, 1 after a result
        self.results = 0
        self.latest: Result | None = None

    # -- life cycle ---------------------------------------------------------------------------
    def _spawn(self) -> None:
        ctx = self._ctx
        self._inbox, self._outbox = ctx.Queue(maxsize=2), ctx.Queue()
        self._heartbeat = ctx.Value("d", time.monotonic(), lock=False)
        self._ready = ctx.Event()
        self._spawned_at = time.monotonic()
        self._proc = ctx.Process(
            target=_worker_main, name="rockstep-perception", daemon=True,
            args=(self.factory, self.factory_kwargs, self.frame_spec, self.map_spec,
                  self._frame_shm.name, [s.name for s in self._result_shm], self._inbox,
                  self._outbox, self._heartbeat, self._ready, self.nice, self._initial_slot, self.cpus))
        self._proc.start()
        # a queue's first put starts its feeder thread (5-20 ms): here, not in the tick that
        # hands the first frame over
        self._inbox.put_nowait(NOOP)
        self.in_flight = None
        self._start_receiver()

    def _start_receiver(self) -> None:
        # one receiver per process: a restart gets a new queue pair, thread and inbox, so nothing
        # the old process sent reaches the new generation
        stop, outbox, received = threading.Event(), self._outbox, queue.SimpleQueue()

        def receive() -> None:
            while not stop.is_set():
                try:
                    item = outbox.get(timeout=0.1)
                except queue.Empty:
                    continue
                except (EOFError, OSError, ValueError):      # the queue closed under us
                    return
                if not (isinstance(item, str) and item == NOOP):
                    received.put(item)

        self._received, self._rx_stop = received, stop
        self._rx_thread = threading.Thread(target=receive, name="rockstep-perception-rx",
                                           daemon=True)
        self._rx_thread.start()

    def _stop_receiver(self, join: bool) -> None:
        # a restart only tells the old receiver to end (it does within its 0.1 s poll; what it
        # still takes goes to its own generation's inbox, which nobody reads): the loop that
        # restarts a hung worker must not wait for it. stop() joins it.
        if getattr(self, "_rx_thread", None) is not None:
            self._rx_stop.set()
            if join:
                self._rx_thread.join(1.0)
            self._rx_thread = None

    def start(self) -> "PerceptionWorker":
        """Start the process and wait until its pipeline is warm."""
        self._spawn()
        if not self._ready.wait(self.start_timeout_s):
            self._kill()
            raise RuntimeError(f"perception worker did not start within {self.start_timeout_s} s")
        log.info("perception worker up (pid %d)", self._proc.pid)
        return self

    def _kill(self) -> None:
        if self._proc is not None and self._proc.is_alive():
            self._proc.kill()
            self._proc.join(5)
        self._stop_receiver(join=False)

    def restart(self, wait: bool = True, resume: bool = False) -> None:
        """Kill and start again. wait=False returns at once (a real-time loop must not stall for
        the spawn and warm-up): health() says 'starting' and nothing is accepted until it is up.
        resume: the new pipeline starts from the newest result's maps, read from its slot (the
        caller must still hold that result's views), so nothing large is pickled at the spawn."""
        self._kill()
        self.restarts += 1
        # each restart doubles the patience for the next frame (up to MAX_BACKOFF): a frame that
        # is only slow (a loaded machine, a kernel compiling on a cold cache) finishes, where a
        # fixed timeout would kill every restart at the same point
        self._backoff = min(2 * self._backoff, MAX_BACKOFF)
        log.warning("restarting the perception worker (hang timeout now %.1f s)", self.hang_limit_s)
        self._initial_slot = self._last_slot if resume and self._last_slot >= 0 else None
        if wait:
            self.start()
        else:
            self._spawn()

    def stop(self) -> None:
        if self._proc is not None:
            if self._proc.is_alive():
                try:
                    self._inbox.put(None, timeout=0.5)
                except queue.Full:
                    pass
                self._proc.join(3)
            self._stop_receiver(join=True)
            self._kill()
            self._proc = None
        self._frames = None
        self.latest = None
        for s in [self._frame_shm, *self._result_shm]:
            try:
                s.close()
            except BufferError:      # a caller still holds views of a map: the OS frees it at exit
                log.debug("shared memory %s still viewed at stop", s.name)
            try:
                s.unlink()
            except FileNotFoundError:
                pass

    @property
    def hang_limit_s(self) -> float:
        """The current hang timeout: `hang_timeout_s`, times the restart backoff."""
        return self.hang_timeout_s * self._backoff

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def health(self) -> str:
        """'ok', 'starting', 'dead' (process gone, or not up within the start timeout) or 'hung'
        (busy and no heartbeat within the timeout)."""
        if self._proc is None or not self._proc.is_alive():
            return "dead"
        if not self._ready.is_set():
            starting = time.monotonic() - self._spawned_at < self.start_timeout_s
            return "starting" if starting else "dead"
        if self.in_flight is not None and time.monotonic() - self._heartbeat.value > self.hang_limit_s:
            return "hung"
        return "ok"

    # -- frames and results -------------------------------------------------------------------
    @property
    def frame_slot(self) -> tuple[str, dict]:
        """(shared-memory name, byte offsets) of the frame slot, for a camera to render into."""
        return self._frame_shm.name, self.frame_spec.offsets

    def _free_result_slot(self) -> int | None:
        """A result slot none of whose handed-out views is alive any more (oldest first)."""
        for k in range(1, RESULT_SLOTS + 1):
            slot = (self._last_slot + k) % RESULT_SLOTS
            if all(r() is None for r in self._leases[slot]):
                return slot
        return None

    @property
    def free(self) -> bool:
        return (self.in_flight is None and self._proc is not None and self._ready.is_set()
                and self._free_result_slot() is not None)

    def submit(self, frame: Any, pose_guess: np.ndarray, t_capture_s: float,
               prior: dict | None = None, in_slot: bool = False) -> int | None:
        """Queue a StereoFrame, copied into shared memory unless in_slot (a capture wrote it
        into `frame_slot` already). None when busy."""
        if not self.free:
            return None
        v = self._frames
        has_depth = frame.depth_m is not None
        has_stereo = frame.left is not None and frame.right is not None
        if has_depth and not in_slot:
            v["depth"][...] = frame.depth_m
        if has_stereo and not in_slot:
            v["left"][...] = frame.left
            v["right"][...] = frame.right
        self._seq += 1
        job = Job(self._seq, t_capture_s, np.asarray(pose_guess, float), frame.intrinsics.K,
                  np.asarray(frame.T_body_cam, float), float(frame.baseline_m), has_depth, has_stereo,
                  prior, out_slot=self._free_result_slot())
        try:
            self._inbox.put_nowait(job)
        except queue.Full:
            return None
        self.in_flight = self._seq
        return self._seq

    def _take(self, item) -> Result:
        seq, t_cap, pose, accepted, slot, stats, t_done, records = item
        self.in_flight = None
        self._backoff = 1
        self.results += 1
        maps = map_views(self._result_shm[slot].buf, self.map_spec)
        for a in maps.values():
            a.flags.writeable = False
        self._leases[slot] = [weakref.ref(a) for a in maps.values()]
        self._last_slot = slot
        self.latest = Result(seq, t_cap, pose, accepted, maps, stats, t_done, records)
        return self.latest

    def poll(self) -> Result | None:
        """Newest finished result, never blocking."""
        try:
            return self._take(self._received.get_nowait())
        except queue.Empty:
            return None

    def wait(self, timeout_s: float) -> Result | None:
        """Block (wall time) up to timeout_s for the in-flight result (lockstep mode)."""
        if self.in_flight is None:
            return None
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                return self._take(self._received.get(timeout=0.05))
            except queue.Empty:
                if time.monotonic() > deadline or self.health() != "ok":
                    return None

    def __enter__(self) -> "PerceptionWorker":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
