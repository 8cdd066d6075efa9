import logging
import os

import numpy as np

from runtime import logfiles
from runtime.logfiles import JournalFormatter, MsgpackTelemetry
from runtime.telemetry import read_log


def chronological(directory):
    """telemetry.N.msgpack (oldest, highest N) ... telemetry.msgpack (newest)."""
    files = list(directory.glob("telemetry*.msgpack"))
    index = lambda p: int(p.name.split(".")[1]) if p.name.count(".") == 2 else 0  # noqa: E731
    return sorted(files, key=index, reverse=True)


def test_records_with_numpy_arrays_round_trip(tmp_path):
    t = MsgpackTelemetry(tmp_path, max_bytes=1 << 20, keep=2)
    for i in range(100):
        assert t.put({"tick": i, "t_s": i * 0.002, "q": np.arange(3) * 0.5, "phase": "hold"})
    t.close()
    assert t.written == 100 and t.dropped == 0
    recs = [r for f in chronological(tmp_path) for r in read_log(f).records]
    assert [r["tick"] for r in recs] == list(range(100))
    assert recs[7]["kind"] == "tick" and recs[7]["t_s"] == 0.014 and recs[7]["phase"] == "hold"
    np.testing.assert_array_equal(recs[7]["q"], [0.0, 0.5, 1.0])


def test_rotation_by_size_keeps_the_newest_files(tmp_path):
    t = MsgpackTelemetry(tmp_path, max_bytes=4096, keep=2)
    for i in range(400):                 # about 140 bytes each: several rotations
        t.put({"tick": i, "q": np.zeros(12)})
    t.close()
    files = chronological(tmp_path)
    assert [f.name for f in files] == ["telemetry.2.msgpack", "telemetry.1.msgpack", "telemetry.msgpack"]
    assert all(f.stat().st_size < 4096 + 512 for f in files)
    ticks = [r["tick"] for f in files for r in read_log(f).records]
    assert ticks == list(range(ticks[0], 400)) and ticks[0] > 0      # the oldest went away


def test_a_full_queue_drops_and_counts_instead_of_blocking(tmp_path):
    t = MsgpackTelemetry(tmp_path, max_bytes=1 << 20, keep=2, queue_size=4)
    results = [t.put({"i": i, "big": np.zeros(2000)}) for i in range(2000)]
    t.close()
    assert not all(results) and t.dropped == results.count(False)
    assert t.written + t.dropped == 2000


def test_unwritable_directory_turns_telemetry_off(tmp_path, caplog):
    blocker = tmp_path / "file"
    blocker.write_text("")
    with caplog.at_level(logging.WARNING):
        sink = logfiles.open_telemetry(blocker / "sub", 50.0, 4096, 2)
    assert isinstance(sink, logfiles.NullTelemetry) and "telemetry off" in caplog.text
    assert isinstance(logfiles.open_telemetry(tmp_path, 0.0, 4096, 2), logfiles.NullTelemetry)


def test_state_dir_prefers_config_then_systemd(monkeypatch, tmp_path):
    monkeypatch.setenv("STATE_DIRECTORY", "/var/lib/rockstep")
    assert str(logfiles.state_dir("")) == "/var/lib/rockstep"
    assert logfiles.state_dir(str(tmp_path)) == tmp_path
    monkeypatch.delenv("STATE_DIRECTORY")
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path))
    assert logfiles.state_dir("") == tmp_path / "rockstep"


def test_journal_lines_carry_syslog_priorities():
    fmt = JournalFormatter("%(message)s")
    rec = lambda lvl: logging.LogRecord("runtime.x", lvl, __file__, 1, "msg", None, None)  # noqa: E731
    assert fmt.format(rec(logging.ERROR)) == "<3>runtime.x: msg"
    assert fmt.format(rec(logging.WARNING)).startswith("<4>")
    assert fmt.format(rec(logging.INFO)).startswith("<6>")
    assert fmt.format(rec(logging.DEBUG)).startswith("<7>")


def test_journal_stream_detection(tmp_path):
    f = open(tmp_path / "x", "w")
    st = os.fstat(f.fileno())
    assert logfiles.stderr_is_journal({"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"}, fd=f.fileno())
    assert not logfiles.stderr_is_journal({"JOURNAL_STREAM": "1:2"}, fd=f.fileno())
    assert not logfiles.stderr_is_journal({}, fd=f.fileno())
    f.close()


def test_a_restart_after_a_torn_tail_keeps_every_record_of_the_new_run(tmp_path):
    """The service killed mid-write, then started again in the same state directory."""
    from runtime.telemetry import read_run
    first = MsgpackTelemetry(tmp_path, max_bytes=1 << 20, keep=4)
    for i in range(145):
        first.put({"tick": i, "q": np.zeros(12)})
    first.close()
    f = tmp_path / logfiles.TELEMETRY_NAME
    f.write_bytes(f.read_bytes()[:-30])
    second = MsgpackTelemetry(tmp_path, max_bytes=1 << 20, keep=4)
    for i in range(80):
        second.put({"tick": 1000 + i, "q": np.ones(12)})
    second.close()
    run = read_run(f)
    assert [r["tick"] for r in run.records] == [1000 + i for i in range(80)]
    assert run.header["source"] == "serve" and not run.truncated and not run.damaged
    old = read_log(tmp_path / "telemetry.1.msgpack")
    assert old.truncated and [r["tick"] for r in old.records] == list(range(144))
