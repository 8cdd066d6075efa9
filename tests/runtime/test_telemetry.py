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
    assert not log.truncated and log.header["rockstep_log"] == 2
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


# -- runs, per-record check, format versions --------------------------------------------------
def _write_run(path, n, start=0, **kw):
    with TelemetryWriter(path, **kw) as w:
        for i in range(start, start + n):
            w.put("tick", float(i), q=np.full(12, float(i)))
    return w


def test_a_new_run_after_a_torn_tail_is_read_in_full(tmp_path):
    path = tmp_path / "t.msgpack"
    first = _write_run(path, 145)
    path.write_bytes(path.read_bytes()[:-23])          # killed mid-write
    second = _write_run(path, 60, start=1000)
    new = read_log(path)
    assert [r["t_s"] for r in new.records] == [float(i) for i in range(1000, 1060)]
    assert not new.truncated and not new.damaged and new.header["run"] == second.run_id
    old = read_log(tmp_path / "t.1.msgpack")            # the earlier run, set aside, tear reported
    assert old.truncated and len(old.records) == 144 and old.header["run"] == first.run_id


def test_reader_resynchronises_after_a_tear_inside_one_file(tmp_path):
    """Bytes of two runs back to back (an appending writer, `cat a b`): the second run after the
    tear is read, its header marks the boundary, and the torn record is reported."""
    a, b = tmp_path / "a.msgpack", tmp_path / "b.msgpack"
    _write_run(a, 145)
    _write_run(b, 50, start=500)
    joined = tmp_path / "joined.msgpack"
    joined.write_bytes(a.read_bytes()[:-23] + b.read_bytes())
    log = read_log(joined)
    ts = [r["t_s"] for r in log.records]
    assert ts == [float(i) for i in range(144)] + [float(i) for i in range(500, 550)]
    assert len(log.headers) == 2 and log.run_starts == [0, 144]
    assert len(log.damaged) == 1 and log.damaged[0].lost is None    # the torn tail, not a record
    assert log.damaged[0].reason == "torn" and "torn" in log.damaged[0].describe()


def test_twelve_bit_flips_are_each_detected_and_the_rest_read(tmp_path):
    path = tmp_path / "t.msgpack"
    _write_run(path, 400)
    data = bytearray(path.read_bytes())
    clean = read_log(path)
    # record boundaries from the framing: a flip into 12 distinct tick records, anywhere in them
    starts, pos = [], 0
    while pos < len(data):
        length = int.from_bytes(data[pos + 8:pos + 12], "little")
        starts.append((pos, 16 + length))
        pos += 16 + length
    rng = np.random.default_rng(17)
    hit = sorted(rng.choice(np.arange(1, len(starts)), 12, replace=False))
    for seq in hit:
        off, size = starts[seq]
        byte = off + int(rng.integers(size))
        data[byte] ^= 1 << int(rng.integers(8))
    path.write_bytes(bytes(data))
    log = read_log(path)
    assert len(log.damaged) == 12
    assert [d.lost for d in log.damaged] == [(int(s), int(s)) for s in hit]
    assert all("lost" in d.describe() for d in log.damaged)
    assert len(log.records) == 400 - 12 and not log.truncated
    lost_t = {float(s - 1) for s in hit}                 # seq k holds tick k - 1 (seq 0: header)
    assert [r["t_s"] for r in log.records] == [float(i) for i in range(400) if i not in lost_t]
    for r in log.records:
        np.testing.assert_array_equal(r["q"], np.full(12, r["t_s"]))
    assert len(clean.records) == 400


def test_writing_twice_to_one_path_keeps_two_separate_runs(tmp_path):
    path = tmp_path / "run.msgpack"
    a = _write_run(path, 30)
    b = _write_run(path, 40, start=100)
    assert a.run_id != b.run_id
    newest, older = read_log(path), read_log(tmp_path / "run.1.msgpack")
    assert [r["t_s"] for r in newest.records] == [float(i) for i in range(100, 140)]
    assert [r["t_s"] for r in older.records] == [float(i) for i in range(30)]


def test_read_run_joins_the_parts_of_one_run_only(tmp_path):
    from runtime.telemetry import read_run
    path = tmp_path / "t.msgpack"
    _write_run(path, 50, start=900)                      # an earlier run in the same place
    w = _write_run(path, 400, rotate_bytes=8_000, keep_files=20)
    run = read_run(path)
    assert [r["t_s"] for r in run.records] == [float(i) for i in range(400)]
    assert len(run.files) == w.stats.files > 3 and run.header["run"] == w.run_id


def test_version_1_logs_still_read_and_unknown_versions_are_named(tmp_path):
    import msgpack
    import pytest
    from runtime.telemetry import LogError, pack
    old = tmp_path / "old.msgpack"
    old.write_bytes(pack({"kind": "header", "t_s": 0.0, "rockstep_log": 1}) +
                    b"".join(pack({"kind": "tick", "t_s": float(i), "q": np.zeros(3)}) for i in range(5)))
    log = read_log(old)
    assert log.version == 1 and [r["t_s"] for r in log.records] == [0.0, 1.0, 2.0, 3.0, 4.0]
    future = tmp_path / "future.msgpack"
    future.write_bytes(msgpack.packb({"kind": "header", "t_s": 0.0, "rockstep_log": 7}))
    with pytest.raises(LogError, match="format version 7"):
        read_log(future)


def test_bench_telemetry_smoke(capsys):
    from runtime.cli import main
    assert main(["bench", "telemetry", "--records", "200", "--rounds", "1"]) == 0
    out = capsys.readouterr().out
    assert "format 1:" in out and "format 2:" in out and "size 1.0" in out


def test_random_damage_never_breaks_the_reader_and_never_passes_a_bad_record(tmp_path):
    path = tmp_path / "t.msgpack"
    _write_run(path, 100)
    base = path.read_bytes()
    rng = np.random.default_rng(3)
    header_lost = 0
    for _ in range(150):
        data = bytearray(base)
        for _ in range(int(rng.integers(1, 30))):
            data[int(rng.integers(len(data)))] ^= 1 << int(rng.integers(8))
        if rng.random() < 0.3:
            data = data[:int(rng.integers(len(data)))]
        path.write_bytes(bytes(data))
        log = read_log(path)                      # never raises: the first record may go too
        header_lost += log.header is None
        for r in log.records:
            np.testing.assert_array_equal(r["q"], np.full(12, r["t_s"]))
    assert header_lost > 0


def test_a_sibling_with_a_hostile_part_number_is_left_out_of_the_run(tmp_path):
    """A file beside the log whose header passes its CRC but names its part with a string: the run
    reads without it instead of raising."""
    from runtime.telemetry import frame_record, pack, read_run
    log = tmp_path / "t.msgpack"
    _write_run(log, 20)
    run = read_log(log).header["run"]
    (tmp_path / "t.1.msgpack").write_bytes(
        frame_record(0, pack({"kind": "header", "t_s": 0.0, "rockstep_log": 2, "run": run,
                              "part": "x"})) +
        frame_record(1, pack({"kind": "tick", "t_s": 99.0})))
    contents = read_run(log)
    assert [r["t_s"] for r in contents.records] == [float(i) for i in range(20)]


def test_damage_that_ends_the_file_says_records_may_be_lost(tmp_path):
    log = tmp_path / "t.msgpack"
    _write_run(log, 20)
    from runtime.telemetry import SYNC
    data = bytearray(log.read_bytes())
    last = data.rfind(SYNC)
    data[last:last + 4] = bytes(4)                # the last record's sync word is gone
    log.write_bytes(bytes(data))
    out = read_log(log)
    assert out.damaged and "may be lost" in out.damaged[-1].describe()
