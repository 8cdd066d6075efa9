"""Crash-safe telemetry log: a msgpack record stream written by a thread from a bounded queue.

The control tick only enqueues (never blocks, never touches the file); a full queue drops the
record and counts it. The writer flushes to the OS at least every `flush_s`, so after a crash or
kill -9 every record up to the last flush reads back; a torn last record is reported by the
reader, not fatal. Files rotate by size: `name.msgpack`, then `name.1.msgpack`, ...
"""
from __future__ import annotations

import logging
import os
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import msgpack
import numpy as np

log = logging.getLogger(__name__)

MAGIC = {"rockstep_log": 1}
_ND = "__nd__"


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        a = np.ascontiguousarray(obj)
        return {_ND: [a.dtype.str, list(a.shape), a.tobytes()]}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, (set, tuple)):
        return list(obj)
    raise TypeError(f"cannot log a {type(obj).__name__}")


def _hook(d: dict) -> Any:
    if _ND in d and len(d) == 1:
        dtype, shape, raw = d[_ND]
        return np.frombuffer(raw, dtype=np.dtype(dtype)).reshape(shape).copy()
    return d


def pack(record: dict) -> bytes:
    return msgpack.packb(record, default=_default, use_bin_type=True)


@dataclass
class LogStats:
    written: int = 0
    dropped: int = 0
    bytes: int = 0
    files: int = 0
    errors: int = 0


class TelemetryWriter:
    """Background writer. `put` is safe to call from the control tick."""

    def __init__(self, path: str | Path, queue_size: int = 8192, flush_s: float = 0.1,
                 rotate_bytes: int | None = None, keep_files: int = 10):
        self.path = Path(path)
        self.flush_s = flush_s
        self.rotate_bytes = rotate_bytes
        self.keep_files = keep_files
        self.stats = LogStats()
        self._q: queue.Queue = queue.Queue(maxsize=queue_size)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._f = None

    def start(self) -> "TelemetryWriter":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._open_file()
        self._thread = threading.Thread(target=self._run, name="telemetry-writer", daemon=True)
        self._thread.start()
        return self

    def put(self, kind: str, t_s: float, **fields: Any) -> bool:
        """Enqueue one record; False (and counted) when the queue is full."""
        try:
            self._q.put_nowait((kind, t_s, fields))
            return True
        except queue.Full:
            self.stats.dropped += 1
            return False

    def close(self, timeout_s: float = 5.0) -> LogStats:
        if self._thread is not None:
            self._stop.set()
            self._thread.join(timeout_s)
            self._thread = None
        if self._f is not None:
            self._f.close()
            self._f = None
        return self.stats

    def __enter__(self) -> "TelemetryWriter":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- writer thread ------------------------------------------------------------------------
    def _open_file(self) -> None:
        self._f = open(self.path, "ab", buffering=1 << 16)
        if self._f.tell() == 0:
            self._f.write(pack({"kind": "header", "t_s": time.time(), **MAGIC}))
        self.stats.files += 1

    def _rotate(self) -> None:
        self._f.close()
        stem, suffix = self.path.stem, self.path.suffix
        for i in range(self.keep_files - 1, 0, -1):
            src = self.path.with_name(f"{stem}.{i}{suffix}")
            if src.exists():
                src.replace(self.path.with_name(f"{stem}.{i + 1}{suffix}"))
        self.path.replace(self.path.with_name(f"{stem}.1{suffix}"))
        oldest = self.path.with_name(f"{stem}.{self.keep_files + 1}{suffix}")
        if oldest.exists():
            oldest.unlink()
        self._open_file()

    def _run(self) -> None:
        last_flush = time.monotonic()
        while True:
            stopping = self._stop.is_set()
            try:
                kind, t_s, fields = self._q.get(timeout=self.flush_s / 2)
                try:
                    data = pack({"kind": kind, "t_s": t_s, **fields})
                except (TypeError, ValueError) as e:
                    self.stats.errors += 1
                    log.warning("telemetry record %r not logged: %s", kind, e)
                    continue
                self._f.write(data)
                self.stats.written += 1
                self.stats.bytes += len(data)
                if self.rotate_bytes and self._f.tell() >= self.rotate_bytes:
                    self._f.flush()
                    self._rotate()
            except queue.Empty:
                if stopping:
                    break
            now = time.monotonic()
            if now - last_flush >= self.flush_s:
                self._f.flush()
                last_flush = now
        self._f.flush()
        os.fsync(self._f.fileno())


@dataclass
class LogContents:
    records: list
    truncated: bool          # the file ended inside a record (crash mid-write)
    header: dict | None


def read_log(path: str | Path) -> LogContents:
    """All complete records of one log file, and whether its tail was torn."""
    data = Path(path).read_bytes()
    unpacker = msgpack.Unpacker(raw=False, object_hook=_hook, max_buffer_size=max(len(data), 1 << 20))
    unpacker.feed(data)
    records, header = [], None
    consumed = 0
    try:
        for rec in unpacker:
            consumed = unpacker.tell()
            if header is None and isinstance(rec, dict) and rec.get("kind") == "header":
                header = rec
                continue
            records.append(rec)
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError):
        return LogContents(records, True, header)
    return LogContents(records, consumed < len(data), header)


def iter_records(path: str | Path, kind: str | None = None) -> Iterator[dict]:
    for rec in read_log(path).records:
        if kind is None or rec.get("kind") == kind:
            yield rec
