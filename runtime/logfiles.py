"""Telemetry files in the state directory: a bounded queue, a writer thread, size-based rotation.

The control thread only calls `put()` (never blocks, counts drops when the queue is full); the
writer thread encodes JSON lines and writes them through `RotatingFile`. The full crash-safe
telemetry log replaces `JsonlTelemetry` behind the same `TelemetrySink` interface later.
"""
from __future__ import annotations

import json
import logging
import os
import queue
import threading
from pathlib import Path
from typing import Protocol

import numpy as np

log = logging.getLogger(__name__)


class TelemetrySink(Protocol):
    written: int
    dropped: int

    def put(self, record: dict) -> bool:
        """Hand over a record (numpy arrays allowed); False when it had to be dropped."""

    def close(self) -> None: ...


class NullTelemetry:
    written = 0
    dropped = 0

    def put(self, record: dict) -> bool:
        return True

    def close(self) -> None:
        pass


class RotatingFile:
    """Appends to DIR/NAME; when a write would take it past max_bytes, NAME becomes NAME.1,
    NAME.1 becomes NAME.2, ... and the oldest beyond `keep` rotated files is deleted."""

    def __init__(self, directory: str | Path, name: str, max_bytes: int, keep: int):
        if max_bytes <= 0 or keep < 1:
            raise ValueError("max_bytes must be > 0 and keep >= 1")
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.path = self.dir / name
        self.max_bytes = int(max_bytes)
        self.keep = int(keep)
        self.rotations = 0
        self._f = open(self.path, "ab")
        self._size = self._f.tell()

    def _rotated(self, i: int) -> Path:
        return self.path.with_name(f"{self.path.name}.{i}")

    def rotate(self) -> None:
        self._f.close()
        self._rotated(self.keep).unlink(missing_ok=True)
        for i in range(self.keep - 1, 0, -1):
            if self._rotated(i).exists():
                os.replace(self._rotated(i), self._rotated(i + 1))
        os.replace(self.path, self._rotated(1))
        self._f = open(self.path, "ab")
        self._size = 0
        self.rotations += 1

    def write(self, data: bytes) -> None:
        # A record is never split across files; one larger than max_bytes gets a file to itself.
        if self._size and self._size + len(data) > self.max_bytes:
            self.rotate()
        self._f.write(data)
        self._size += len(data)

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        self._f.close()


def _plain(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    return v


class JsonlTelemetry:
    """One JSON object per line, written by a daemon thread from a bounded queue."""

    def __init__(self, directory: str | Path, max_bytes: int, keep: int, name: str = "telemetry.jsonl",
                 queue_size: int = 4096, flush_every: int = 64):
        self.file = RotatingFile(directory, name, max_bytes, keep)
        self.written = 0
        self.dropped = 0
        self.flush_every = flush_every
        self._q: queue.Queue = queue.Queue(queue_size)
        self._thread = threading.Thread(target=self._run, name="telemetry-writer", daemon=True)
        self._thread.start()

    def put(self, record: dict) -> bool:
        try:
            self._q.put_nowait(record)
        except queue.Full:
            self.dropped += 1
            return False
        return True

    def _run(self) -> None:
        while True:
            rec = self._q.get()
            if rec is None:
                break
            try:
                line = json.dumps({k: _plain(v) for k, v in rec.items()}, separators=(",", ":"))
                self.file.write(line.encode() + b"\n")
                self.written += 1
                if self.written % self.flush_every == 0 or self._q.empty():
                    self.file.flush()
            except (OSError, TypeError, ValueError) as e:
                self.dropped += 1
                log.error("telemetry: record lost: %s", e)
        self.file.flush()

    def close(self) -> None:
        try:
            self._q.put(None, timeout=2.0)   # queued records are written before it
        except queue.Full:
            log.error("telemetry: writer stuck, %d records not written", self._q.qsize())
        self._thread.join(timeout=5.0)
        self.file.close()


def state_dir(configured: str = "") -> Path:
    """[service] telemetry_dir, else systemd's $STATE_DIRECTORY, else the user's XDG state dir."""
    if configured:
        return Path(configured).expanduser()
    env = os.environ.get("STATE_DIRECTORY")
    if env:
        return Path(env.split(":")[0])
    base = os.environ.get("XDG_STATE_HOME") or os.path.join(os.path.expanduser("~"), ".local", "state")
    return Path(base) / "rockstep"


def open_telemetry(directory: Path, hz: float, max_bytes: int, keep: int) -> TelemetrySink:
    """The telemetry sink for a run; telemetry is not safety-critical, so a directory that
    cannot be written costs one warning and turns telemetry off."""
    if hz <= 0:
        return NullTelemetry()
    try:
        sink = JsonlTelemetry(directory, max_bytes, keep)
    except OSError as e:
        log.warning("telemetry off: cannot write %s: %s", directory, e)
        return NullTelemetry()
    log.info("telemetry: %s (%.0f Hz, rotating at %d bytes, %d kept)", sink.file.path, hz,
             max_bytes, keep)
    return sink


# -- journald ------------------------------------------------------------------------------------
# systemd reads a "<N>" prefix on a stdout/stderr line as its syslog priority (SyslogLevelPrefix).
_SYSLOG_PRIORITY = ((logging.CRITICAL, 2), (logging.ERROR, 3), (logging.WARNING, 4),
                    (logging.INFO, 6), (logging.DEBUG, 7))


class JournalFormatter(logging.Formatter):
    """`<priority>logger: message`; journald adds the timestamp, unit and pid itself."""

    def format(self, record: logging.LogRecord) -> str:
        prio = next((p for lvl, p in _SYSLOG_PRIORITY if record.levelno >= lvl), 7)
        text = super().format(record).replace("\n", "\n    ")
        return f"<{prio}>{record.name}: {text}"


def stderr_is_journal(environ=os.environ, fd: int = 2) -> bool:
    """True when stderr is the journal stream systemd connected (JOURNAL_STREAM=dev:inode)."""
    ident = environ.get("JOURNAL_STREAM", "")
    try:
        dev, ino = (int(x) for x in ident.split(":"))
        st = os.fstat(fd)
    except (ValueError, OSError):
        return False
    return (st.st_dev, st.st_ino) == (dev, ino)


def configure_service_logging(level: int | str = logging.INFO) -> bool:
    """Log to stderr with levels: journald priorities under systemd, timestamps otherwise."""
    import sys
    handler = logging.StreamHandler(sys.stderr)
    journal = stderr_is_journal()
    handler.setFormatter(JournalFormatter("%(message)s") if journal else
                         logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    root.addHandler(handler)
    root.setLevel(level)
    return journal
