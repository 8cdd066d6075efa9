import json
import logging
import os

import numpy as np

from runtime import logfiles
from runtime.logfiles import JournalFormatter, JsonlTelemetry, RotatingFile


def test_rotation_by_size_keeps_the_newest_files(tmp_path):
    f = RotatingFile(tmp_path, "t.jsonl", max_bytes=100, keep=2)
    for i in range(30):
        f.write(b"%09d\n" % i)          # 10 bytes each: 10 records a file
    f.close()
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["t.jsonl", "t.jsonl.1", "t.jsonl.2"]
    assert f.rotations == 2
    assert (tmp_path / "t.jsonl").read_bytes().split() == [b"%09d" % i for i in range(20, 30)]
    assert (tmp_path / "t.jsonl.2").read_bytes().split()[0] == b"000000000"
    f = RotatingFile(tmp_path, "t.jsonl", max_bytes=100, keep=2)   # reopening appends
    f.write(b"x" * 10)
    f.close()
    assert (tmp_path / "t.jsonl.1").read_bytes().split()[0] == b"000000020"
    assert not (tmp_path / "t.jsonl.3").exists()
    assert all(p.stat().st_size <= 100 for p in tmp_path.iterdir())


def test_telemetry_writes_numpy_records_as_json_lines(tmp_path):
    t = JsonlTelemetry(tmp_path, max_bytes=1 << 20, keep=2)
    for i in range(100):
        assert t.put({"tick": i, "q": np.arange(3) * 0.5, "phase": "hold"})
    t.close()
    lines = (tmp_path / "telemetry.jsonl").read_text().splitlines()
    assert len(lines) == 100 and t.written == 100 and t.dropped == 0
    assert json.loads(lines[7]) == {"tick": 7, "q": [0.0, 0.5, 1.0], "phase": "hold"}


def test_a_full_queue_drops_and_counts_instead_of_blocking(tmp_path):
    t = JsonlTelemetry(tmp_path, max_bytes=1 << 20, keep=2, queue_size=4)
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
