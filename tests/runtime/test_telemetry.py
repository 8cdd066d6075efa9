import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np

from runtime.telemetry import TelemetryWriter, read_log

ROOT = Path(__file__).resolve().parents[2]


def test_round_trip_with_arrays(tmp_path):
    path = tmp_path / "t.msgpack"
    q = np.linspace(-1, 1, 12)
    img = np.arange(12, dtype=np.float32).reshape(3, 4)
    with TelemetryWriter(path) as w:
        for i in range(100):
            assert w.put("tick", i * 0.002, q=q * i, mode="run", n=i)
        w.put("frame", 0.5, depth=img, stages={"icp_s": 0.003})
    log = read_log(path)
    assert not log.truncated and log.header["rockstep_log"] == 1
    ticks = [r for r in log.records if r["kind"] == "tick"]
    assert len(ticks) == 100
    np.testing.assert_array_equal(ticks[7]["q"], q * 7)
    frame = [r for r in log.records if r["kind"] == "frame"][0]
    assert frame["depth"].dtype == np.float32 and frame["depth"].shape == (3, 4)
    np.testing.assert_array_equal(frame["depth"], img)


def test_full_queue_drops_and_counts(tmp_path):
    w = TelemetryWriter(tmp_path / "t.msgpack", queue_size=10)   # not started: nothing drains
    ok = sum(w.put("tick", 0.0, i=i) for i in range(25))
    assert ok == 10 and w.stats.dropped == 15


def test_truncated_tail_is_reported_not_fatal(tmp_path):
    path = tmp_path / "t.msgpack"
    with TelemetryWriter(path) as w:
        for i in range(50):
            w.put("tick", float(i), v=np.ones(100) * i)
    data = path.read_bytes()
    path.write_bytes(data[:-37])                   # tear the last record
    log = read_log(path)
    assert log.truncated and len(log.records) == 49
    assert log.records[-1]["t_s"] == 48.0


def test_rotation_by_size(tmp_path):
    path = tmp_path / "t.msgpack"
    with TelemetryWriter(path, rotate_bytes=20_000, keep_files=3) as w:
        for i in range(400):
            w.put("tick", float(i), v=np.ones(50) * i)
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files == ["t.1.msgpack", "t.2.msgpack", "t.3.msgpack", "t.msgpack"]
    assert all(p.stat().st_size < 25_000 for p in tmp_path.iterdir())
    assert read_log(path).records[-1]["t_s"] == 399.0


def test_survives_kill_9_of_the_writer_process(tmp_path):
    path = tmp_path / "t.msgpack"
    script = textwrap.dedent(f"""
        import sys, time
        import numpy as np
        from runtime.telemetry import TelemetryWriter
        w = TelemetryWriter({str(path)!r}, flush_s=0.02).start()
        i = 0
        while True:
            w.put("tick", float(i), q=np.full(12, float(i)))
            if i == 300:
                print("ready", flush=True)
            i += 1
            time.sleep(0.0005)
    """)
    p = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "ready"
    time.sleep(0.3)
    os.kill(p.pid, signal.SIGKILL)
    p.wait(10)
    log = read_log(path)
    ts = [r["t_s"] for r in log.records]
    assert len(ts) > 300
    assert ts == [float(i) for i in range(len(ts))]    # contiguous: nothing lost before the flush
    np.testing.assert_array_equal(log.records[-1]["q"], np.full(12, ts[-1]))
