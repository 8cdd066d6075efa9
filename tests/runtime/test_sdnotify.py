import logging
import os
import socket

import pytest

from runtime.sdnotify import Heartbeat, Notifier, watchdog_timeout_s


@pytest.fixture
def notify_socket(tmp_path):
    path = str(tmp_path / "notify")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    s.settimeout(1.0)
    yield path, s
    s.close()


def recv_all(s):
    out = []
    s.setblocking(False)
    try:
        while True:
            out.append(s.recv(4096).decode())
    except BlockingIOError:
        pass
    return out


def test_messages_arrive_as_datagrams(notify_socket):
    path, s = notify_socket
    n = Notifier(path)
    assert n.enabled
    assert n.ready("standing")
    assert n.status("ticks 3")
    assert n.watchdog()
    assert n.stopping()
    assert recv_all(s) == ["READY=1\nSTATUS=standing", "STATUS=ticks 3", "WATCHDOG=1", "STOPPING=1"]
    assert n.sent == 4 and n.failed == 0


def test_abstract_socket_address():
    name = f"rockstep-test-{os.getpid()}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(b"\0" + name.encode())
    try:
        assert Notifier("@" + name).ready()
        assert s.recv(100) == b"READY=1"
    finally:
        s.close()


def test_absent_socket_is_a_silent_no_op(monkeypatch):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    n = Notifier.from_env()
    assert not n.enabled
    assert n.ready() is False and n.watchdog() is False


def test_broken_socket_warns_once_and_never_raises(tmp_path, caplog):
    n = Notifier(str(tmp_path / "nobody-listens"))
    with caplog.at_level(logging.WARNING):
        for _ in range(5):
            assert n.watchdog() is False
    assert n.failed == 5
    assert sum("sd_notify" in r.message for r in caplog.records) == 1
    assert not Notifier("relative/path").enabled


def test_full_socket_does_not_block(notify_socket):
    path, s = notify_socket
    n = Notifier(path)
    # nobody reads: the receive queue fills, and sends fail fast instead of blocking the loop
    results = [n.status("x" * 1000) for _ in range(5000)]
    assert results[0] and not all(results)
    assert n.failed > 0


def test_watchdog_timeout_env():
    assert watchdog_timeout_s({"WATCHDOG_USEC": "2000000"}) == 2.0
    assert watchdog_timeout_s({}) is None
    assert watchdog_timeout_s({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "1"}, pid=2) is None
    assert watchdog_timeout_s({"WATCHDOG_USEC": "500000", "WATCHDOG_PID": "7"}, pid=7) == 0.5
    assert watchdog_timeout_s({"WATCHDOG_USEC": "junk"}) is None


class FakeNotifier:
    def __init__(self):
        self.pings = 0

    def watchdog(self):
        self.pings += 1
        return True


def test_heartbeat_pings_once_per_interval_while_deadlines_are_met():
    t = [0.0]
    fake = FakeNotifier()
    hb = Heartbeat(fake, interval_s=0.5, period_s=0.002, max_miss_ratio=0.1, now=lambda: t[0])
    ticks = 0
    for _ in range(950):             # 1.9 s of 500 Hz ticks, no misses
        t[0] += 0.002
        ticks += 1
        hb.tick(ticks, 0)
    assert fake.pings == 3 and hb.withheld == 0  # at 0.5, 1.0 and 1.5 s


def test_heartbeat_withholds_while_the_loop_overruns_and_when_it_stalls():
    t = [0.0]
    fake = FakeNotifier()
    hb = Heartbeat(fake, interval_s=0.5, period_s=0.002, max_miss_ratio=0.1, now=lambda: t[0])
    ticks = missed = 0
    for _ in range(250):             # 0.5 s with 30 % of deadlines missed
        t[0] += 0.002
        ticks += 1
        missed += 1 if ticks % 10 < 3 else 0
        hb.tick(ticks, missed)
    assert fake.pings == 0 and hb.withheld == 1
    for _ in range(250):             # healthy again
        t[0] += 0.002
        ticks += 1
        hb.tick(ticks, missed)
    assert fake.pings == 1
    t[0] += 1.0
    hb.tick(ticks, missed)           # called without a new tick: no progress, no ping
    assert fake.pings == 1 and hb.withheld == 2
