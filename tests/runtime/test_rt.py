import gc
import logging
import os
import resource
import subprocess
import sys
import threading

import pytest

from runtime import config, rt
from runtime.config import ConfigError, ServiceConfig


def svc(**kw) -> ServiceConfig:
    return config.override(config.load(None), **{f"service__{k}": v for k, v in kw.items()}).service


def in_thread(fn):
    out = {}

    def body():
        out["result"] = fn()
        out["policy"] = os.sched_getscheduler(0)
        out["affinity"] = os.sched_getaffinity(0)
        out["slack"] = rt.timer_slack_ns()

    t = threading.Thread(target=body)
    t.start()
    t.join()
    return out


def warnings(caplog):
    return [r for r in caplog.records if r.levelno == logging.WARNING and r.name == "runtime.rt"]


def test_worker_and_loop_cores_must_differ():
    with pytest.raises(ConfigError, match="worker_cpu"):
        rt.check_config(svc(loop_cpu=1, worker_cpu=1))
    rt.check_config(svc(loop_cpu=-1, worker_cpu=-1))


def test_everything_off_touches_nothing(caplog):
    r = rt.RealTime(svc(rt_priority=0, loop_cpu=-1, worker_cpu=-1, mlock=False, gc_freeze=False,
                        timer_slack_ns=0))
    before = os.sched_getaffinity(0)
    out = in_thread(r.setup_control_thread)
    r.setup_process()
    assert r.lock_memory() == "off" and r.freeze_gc() == "off"
    assert set(r.outcome.values()) == {"off"}
    assert out["policy"] == os.SCHED_OTHER and out["affinity"] == before
    assert not warnings(caplog)


def test_timer_slack_applies_to_the_control_thread_only():
    r = rt.RealTime(svc(rt_priority=0, loop_cpu=-1, worker_cpu=-1, timer_slack_ns=1000))
    main_slack = rt.timer_slack_ns()
    out = in_thread(r.setup_control_thread)
    assert out["slack"] == 1000 and r.outcome["timer slack"] == "ok"
    assert rt.timer_slack_ns() == main_slack


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two usable cores")
def test_loop_and_other_threads_on_separate_cores():
    cores = sorted(os.sched_getaffinity(0))
    r = rt.RealTime(svc(rt_priority=0, loop_cpu=cores[1], worker_cpu=cores[0]))
    assert r.cpus() == ({cores[1]}, {cores[0]})
    assert r.worker_cpus() == {cores[0]}
    # -1 for the worker: every core but the loop's
    assert rt.RealTime(svc(loop_cpu=cores[0], worker_cpu=-1)).worker_cpus() == set(cores) - {cores[0]}
    out = in_thread(r.setup_control_thread)
    assert out["affinity"] == {cores[1]} and r.outcome["loop affinity"] == "ok"


def test_cores_that_do_not_exist_degrade_with_one_warning_each(caplog):
    r = rt.RealTime(svc(rt_priority=0, loop_cpu=1023, worker_cpu=1022))
    before = os.sched_getaffinity(0)
    with caplog.at_level(logging.WARNING):
        in_thread(r.setup_control_thread)
    assert r.outcome["loop affinity"] == "skipped"
    assert len(warnings(caplog)) == 1 and "1023" in warnings(caplog)[0].message
    assert os.sched_getaffinity(0) == before


def test_fifo_not_permitted_degrades_with_one_warning(monkeypatch, caplog):
    def refuse(*a):
        raise PermissionError(1, "Operation not permitted")
    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    r = rt.RealTime(svc(rt_priority=80, loop_cpu=-1, worker_cpu=-1))
    with caplog.at_level(logging.WARNING):
        assert r.set_fifo() == "skipped"
    (w,) = warnings(caplog)
    assert "SCHED_FIFO" in w.message and "LimitRTPRIO" in w.message


def test_fifo_on_the_control_thread_only():
    r = rt.RealTime(svc(rt_priority=1, loop_cpu=-1, worker_cpu=-1, timer_slack_ns=0))
    out = in_thread(r.setup_control_thread)
    if r.outcome["SCHED_FIFO"] != "ok":
        pytest.skip("SCHED_FIFO not permitted here (no CAP_SYS_NICE / RLIMIT_RTPRIO)")
    assert out["policy"] & ~os.SCHED_RESET_ON_FORK == os.SCHED_FIFO
    assert os.sched_getscheduler(0) == os.SCHED_OTHER   # the calling (main) thread is untouched


def test_a_process_started_from_the_fifo_thread_is_not_real_time():
    r = rt.RealTime(svc(rt_priority=1, loop_cpu=-1, worker_cpu=-1, timer_slack_ns=0))

    def body():
        r.setup_control_thread()
        return subprocess.run([sys.executable, "-c", "import os; print(os.sched_getscheduler(0))"],
                              capture_output=True, text=True, timeout=30).stdout
    out = in_thread(body)
    if r.outcome["SCHED_FIFO"] != "ok":
        pytest.skip("SCHED_FIFO not permitted here")
    assert int(out["result"]) == os.SCHED_OTHER


def test_mlock_skipped_under_a_finite_memlock_limit(monkeypatch, caplog):
    monkeypatch.setattr(rt, "has_capability", lambda cap: False)
    monkeypatch.setattr(resource, "getrlimit", lambda which: (65536, 65536))
    called = []
    monkeypatch.setattr(rt, "libc", lambda: called.append(1))
    r = rt.RealTime(svc(mlock=True))
    with caplog.at_level(logging.WARNING):
        assert r.lock_memory() == "skipped"
    assert not called, "mlockall must not even be tried under a finite limit"
    (w,) = warnings(caplog)
    assert "LimitMEMLOCK" in w.message


def test_capability_check_reads_this_process():
    assert rt.has_capability(rt.CAP_IPC_LOCK) in (True, False)
    assert rt.has_capability(63) is False or os.geteuid() == 0


def test_gc_freeze_moves_objects_to_the_permanent_generation():
    r = rt.RealTime(svc(gc_freeze=True))
    try:
        assert r.freeze_gc() == "ok"
        assert gc.get_freeze_count() > 0
    finally:
        gc.unfreeze()


def test_helper_threads_go_fifo_one_below_a_fifo_control_thread_only():
    stop = threading.Event()
    helper = threading.Thread(target=stop.wait, name="planner_0")
    other = threading.Thread(target=stop.wait, name="telemetry")
    helper.start()
    other.start()
    try:
        h = rt.HelperThreads("planner", every_ticks=1)
        assert h.raise_now() == 0 and not h.raised            # the main thread is not FIFO
        r = rt.RealTime(svc(rt_priority=3, loop_cpu=-1, worker_cpu=-1, timer_slack_ns=0))

        def control():
            r.setup_control_thread()
            n = h.poll()
            return n, h.poll(), os.sched_getscheduler(helper.native_id), \
                os.sched_getparam(helper.native_id).sched_priority, os.sched_getscheduler(other.native_id)
        out = in_thread(control)
        if r.outcome["SCHED_FIFO"] != "ok":
            pytest.skip("SCHED_FIFO not permitted here")
        n, again, policy, prio, other_policy = out["result"]
        assert n == 1 and again == 0 and h.raised == {helper.native_id: 2}
        assert policy & ~os.SCHED_RESET_ON_FORK == os.SCHED_FIFO and prio == 2
        assert other_policy == os.SCHED_OTHER
    finally:
        stop.set()
        helper.join()
        other.join()
