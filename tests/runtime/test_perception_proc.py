"""The perception worker process: shared-memory round trip, crash and hang detection, restart."""
import os
import signal
import time

import numpy as np
import pytest

from firmware_iface.camera import CameraIntrinsics, StereoFrame
from runtime.perception_proc import FrameSpec, MapSpec, PerceptionWorker

FACTORY = "perception.worker:DeadReckoningPipeline"


def flat_frame(h=60, w=80, z_m=0.5, t=0.0):
    """A camera looking straight down from z_m over flat ground at z = 0."""
    K = CameraIntrinsics.from_fov(w, h, np.radians(60))
    T_body_cam = np.eye(4)
    T_body_cam[:3, :3] = np.diag([1.0, -1.0, -1.0])       # optical axis down
    return StereoFrame(t_s=t, intrinsics=K, T_body_cam=T_body_cam, baseline_m=0.06,
                       depth_m=np.full((h, w), z_m, np.float32))


@pytest.fixture
def worker():
    spec = MapSpec((100, 100), 0.01, (-0.5, -0.5))
    w = PerceptionWorker(FrameSpec(60, 80), spec, FACTORY, hang_timeout_s=0.5, nice=2).start()
    yield w
    w.stop()


def pose_at(z):
    T = np.eye(4)
    T[2, 3] = z
    return T


def test_round_trip_through_shared_memory(worker):
    seq = worker.submit(flat_frame(z_m=0.5), pose_at(0.5), 0.0)
    assert seq == 1 and not worker.free
    assert worker.submit(flat_frame(), pose_at(0.5), 0.1) is None        # one frame in flight
    r = worker.wait(10.0)
    assert r is not None and r.seq == 1 and worker.free
    h = r.maps["heights"]
    seen = np.isfinite(h)
    assert seen.sum() > 1000
    assert np.abs(h[seen]).max() < 1e-6          # flat ground at z = 0 from 0.5 m up
    assert np.isinf(r.maps["bound"]).all()
    assert r.stats["points"] > 1000 and r.stats["worker_total_s"] > 0


def test_the_first_hand_over_finds_the_inbox_thread_running_and_times_are_split(worker):
    """The inbox's feeder thread (a queue starts it at its first put, 5-20 ms) runs from the
    start, not from the tick that hands the first frame over; a result says when the worker
    started its job, between the submit and the result's arrival, and its CPU time."""
    import threading
    feeders = [t for t in threading.enumerate() if t.name == "QueueFeederThread"]
    assert worker._inbox._thread is not None and worker._inbox._thread in feeders
    t_submit = time.monotonic()
    worker.submit(flat_frame(), pose_at(0.5), 0.0)
    r = worker.wait(10.0)
    assert r is not None and r.seq == 1
    assert t_submit < r.stats["started_wall"] < r.t_done_wall_s < time.monotonic()
    assert 0 < r.stats["worker_cpu_s"] < 10 * r.stats["worker_total_s"] + 0.05


def test_worker_runs_below_the_loop_priority(worker):
    assert os.getpriority(os.PRIO_PROCESS, worker.pid) == min(os.getpriority(os.PRIO_PROCESS, 0) + 2, 19)


def test_worker_on_the_helper_cores_and_the_loop_on_its_own():
    from runtime.commands.run import on_cores
    cores = sorted(os.sched_getaffinity(0))
    spec = MapSpec((10, 10), 0.01, (0.0, 0.0))
    w = PerceptionWorker(FrameSpec(60, 80), spec, FACTORY, cpus={cores[0]}).start()
    try:
        assert os.sched_getaffinity(w.pid) == {cores[0]}
        with on_cores({cores[-1]}, fifo_priority=10):
            assert os.sched_getaffinity(0) == {cores[-1]}
            policy = os.sched_getscheduler(0)
            # SCHED_FIFO where permitted (a warning otherwise)
            assert policy in (os.SCHED_FIFO, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.SCHED_OTHER)
        assert sorted(os.sched_getaffinity(0)) == cores          # restored after the loop
        assert os.sched_getscheduler(0) == os.SCHED_OTHER
    finally:
        w.stop()


def test_poll_never_blocks(worker):
    worker.submit(flat_frame(), pose_at(0.5), 0.0)
    t0 = time.perf_counter()
    worker.poll()
    assert time.perf_counter() - t0 < 0.05


def test_killed_worker_is_detected_and_restarted(worker):
    worker.submit(flat_frame(), pose_at(0.5), 0.0)
    assert worker.wait(10.0) is not None
    os.kill(worker.pid, signal.SIGKILL)
    deadline = time.monotonic() + 5
    while worker.health() == "ok" and time.monotonic() < deadline:
        time.sleep(0.01)
    assert worker.health() == "dead"
    worker.restart()
    assert worker.health() == "ok" and worker.restarts == 1
    assert worker.submit(flat_frame(), pose_at(0.5), 1.0) is not None
    assert worker.wait(10.0) is not None


def test_hung_worker_is_detected(worker):
    os.kill(worker.pid, signal.SIGSTOP)
    try:
        worker.submit(flat_frame(), pose_at(0.5), 0.0)
        time.sleep(0.7)
        assert worker.health() == "hung"
        assert worker.wait(0.2) is None
    finally:
        os.kill(worker.pid, signal.SIGCONT)
    worker.restart()
    assert worker.health() == "ok"
    # each restart doubles the patience for the next frame, so a frame that is only slow (a
    # kernel compiling on a cold cache) gets to finish; a result brings it back
    assert worker.hang_limit_s == pytest.approx(1.0)
    limits = []
    for _ in range(4):
        worker.restart(wait=False)
        limits.append(worker.hang_limit_s)
    assert limits == pytest.approx([2.0, 4.0, 8.0, 8.0])     # at most 16 × the timeout
    worker.restart()
    assert worker.submit(flat_frame(), pose_at(0.5), 1.0) is not None
    assert worker.wait(10.0) is not None and worker.hang_limit_s == pytest.approx(0.5)


def test_restart_without_waiting_reports_starting_then_ok(worker):
    t0 = time.monotonic()
    worker.restart(wait=False)
    assert time.monotonic() - t0 < 1.0                   # the loop is not stalled by the spawn
    assert worker.health() == "starting" and not worker.free
    assert worker.submit(flat_frame(), pose_at(0.5), 0.0) is None
    deadline = time.monotonic() + 60
    while worker.health() == "starting" and time.monotonic() < deadline:
        time.sleep(0.02)
    assert worker.health() == "ok" and worker.free
    assert worker.submit(flat_frame(), pose_at(0.5), 1.0) is not None
    assert worker.wait(10.0) is not None


def test_a_map_still_held_is_never_overwritten_and_results_cost_no_copy(worker):
    """The worker writes each result into a slot no live view points at, so a planner may keep
    reading an older map while newer results arrive; taking a result hands out views."""
    held = []
    for k, z in enumerate((0.5, 0.45, 0.40, 0.35, 0.30)):
        assert worker.submit(flat_frame(z_m=z), pose_at(z + 0.1 * (k == 0)), float(k)) is not None
        r = worker.wait(10.0)
        h = r.maps["heights"]
        assert not h.flags.writeable and not h.flags.owndata      # a view of shared memory
        if k == 0:
            held.append((h, np.array(h)))        # a reader keeping the first map all along
    first, at_the_time = held[0]
    np.testing.assert_array_equal(first, at_the_time)      # 4 newer results later: unchanged
    assert np.nanmax(first) > 0.05                          # the first frame's (offset) ground
    # with the first map and the newest map held, one slot is left, and the worker is free
    newest = r.maps
    assert worker.free
    assert worker.submit(flat_frame(), pose_at(0.5), 9.0) is not None
    r2 = worker.wait(10.0)
    assert r2 is not None
    # now three slots are viewed (first, newest, r2): no slot to write into, so not free
    worker.latest = None
    assert not worker.free and worker.submit(flat_frame(), pose_at(0.5), 10.0) is None
    del newest, r, h          # the newest map is let go
    assert worker.free
    held.clear()
    del first, r2


def test_frame_already_in_the_slot_is_not_copied(worker):
    from runtime.capture import slot_views
    from multiprocessing import shared_memory
    name, offsets = worker.frame_slot
    shm = shared_memory.SharedMemory(name=name)
    try:
        v = slot_views(shm.buf, offsets, (60, 80))
        v["depth"][...] = 0.5
        f = flat_frame(z_m=9.0)            # arrays that are NOT what the slot holds
        seq = worker.submit(f, pose_at(0.5), 0.0, in_slot=True)
        r = worker.wait(10.0)
        assert r.seq == seq
        h = r.maps["heights"]
        assert np.abs(h[np.isfinite(h)]).max() < 1e-6       # the slot's 0.5 m, not 9 m
        v = None
        r = h = None
    finally:
        shm.close()
