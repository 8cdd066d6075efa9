"""Crash-safe telemetry log: framed msgpack records written by a thread from a bounded queue.

The control tick only enqueues (never blocks, never touches the file); a full queue drops the
record and counts it. The writer flushes to the OS at least every `flush_s`, so after a crash or
kill -9 every record up to the last flush reads back.

Format (version 2): each record is `SYNC ‖ seq u32 ‖ length u32 ‖ crc u32 ‖ msgpack payload`, all
little-endian, the CRC-32 over seq, length and payload; seq counts the file's records from 0 (the
header). A reader checks every record's CRC: a flipped bit costs that record alone, reported with
its seq and byte offset, and the reader resynchronises at the next SYNC. A torn last record (a
kill mid-write) is reported, not fatal.

Every run writes new files: a file of an earlier run at the same path is rotated aside first, so a
run never appends after another run's torn tail. Files rotate by size within a run: `name.msgpack`
(newest), then `name.1.msgpack`, ...; the header of each names its run and its part, so the parts
of one run can be put back together (`read_run`). Version 1 files (plain msgpack records, no
framing) still read, without the per-record check.
"""
from __future__ import annotations

import logging
import os
import queue
import secrets
import struct
import threading
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import msgpack
import numpy as np

log = logging.getLogger(__name__)

FORMAT_VERSION = 2
MAGIC = {"rockstep_log": FORMAT_VERSION}
_ND = "__nd__"
SYNC = b"\xf5RSK"
_FRAME = struct.Struct("<4sIII")            # sync, seq, length, crc
MAX_RECORD_BYTES = 1 << 28                  # a larger length field is damage, not a record


class LogError(ValueError):
    """A file is not a readable rockstep telemetry log; the message names the file and why."""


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
        try:
            dtype, shape, raw = d[_ND]
            dt = np.dtype(dtype)
            if dt.hasobject:
                raise TypeError("object arrays are not logged")
            return np.frombuffer(raw, dtype=dt).reshape(shape).copy()
        except (TypeError, ValueError) as e:
            desc = d[_ND][0] if isinstance(d[_ND], list) and d[_ND] else d[_ND]
            raise LogError(f"an array of dtype {desc!r} cannot be decoded ({e})") from None
    return d


def pack(record: dict) -> bytes:
    return msgpack.packb(record, default=_default, use_bin_type=True)


def frame_record(seq: int, payload: bytes) -> bytes:
    """One version-2 record: SYNC ‖ seq ‖ length ‖ CRC-32(seq ‖ length ‖ payload) ‖ payload."""
    head = struct.pack("<II", seq & 0xFFFFFFFF, len(payload))
    return SYNC + head + struct.pack("<I", zlib.crc32(payload, zlib.crc32(head))) + payload


def new_run_id() -> str:
    return time.strftime("%Y%m%dT%H%M%SZ", time.gmtime()) + f"-{os.getpid()}-{secrets.token_hex(3)}"


@dataclass
class LogStats:
    written: int = 0
    dropped: int = 0
    bytes: int = 0
    files: int = 0
    errors: int = 0


def _numbered(path: Path, i: int) -> Path:
    return path.with_name(f"{path.stem}.{i}{path.suffix}") if i else path


class TelemetryWriter:
    """Background writer. `put` is safe to call from the control tick.

    `header` adds fields to each file's header record (e.g. which command wrote the log)."""

    def __init__(self, path: str | Path, queue_size: int = 8192, flush_s: float = 0.1,
                 rotate_bytes: int | None = None, keep_files: int = 10, header: dict | None = None):
        self.path = Path(path)
        self.flush_s = flush_s
        self.rotate_bytes = rotate_bytes
        self.keep_files = keep_files
        self.header = dict(header or {})
        self.run_id = new_run_id()
        self.stats = LogStats()
        self._q: queue.Queue = queue.Queue(maxsize=queue_size)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._f = None
        self._seq = 0
        self._part = 0

    def start(self) -> "TelemetryWriter":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.is_dir():
            raise IsADirectoryError(f"{self.path} is a directory")
        if self.path.exists() and self.path.stat().st_size > 0:
            # an earlier run's file (perhaps with a torn tail): this run starts its own
            self._shift_files()
            log.info("telemetry: %s held an earlier run; it is now %s", self.path,
                     _numbered(self.path, 1).name)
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
    def _write(self, payload: bytes) -> None:
        data = frame_record(self._seq, payload)
        self._f.write(data)
        self._seq += 1
        self.stats.bytes += len(data)

    def _open_file(self) -> None:
        self._f = open(self.path, "wb", buffering=1 << 16)
        self._seq = 0
        self._write(pack({"kind": "header", "t_s": time.time(), **MAGIC, "run": self.run_id,
                          "part": self._part, **self.header}))
        self.stats.files += 1

    def _shift_files(self) -> None:
        """name.msgpack -> name.1.msgpack -> ... ; the oldest beyond keep_files goes."""
        for i in range(self.keep_files - 1, -1, -1):
            src = _numbered(self.path, i)
            if src.exists():
                src.replace(_numbered(self.path, i + 1))
        oldest = _numbered(self.path, self.keep_files + 1)
        if oldest.exists():
            oldest.unlink()

    def _rotate(self) -> None:
        self._f.close()
        self._shift_files()
        self._part += 1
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
                self._write(data)
                self.stats.written += 1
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


# -- reading -------------------------------------------------------------------------------------
@dataclass
class Damage:
    """A stretch of a log that failed its check; the reader resumed after it."""
    offset: int                # first byte of the stretch
    nbytes: int
    reason: str                # "crc": a record failed its CRC; "sync": bytes with no record start
    lost: tuple | None = None  # seqs [first, last] of the records lost (last None: to the end)

    def describe(self) -> str:
        if self.reason == "torn":
            return (f"bytes {self.offset}-{self.offset + self.nbytes - 1}: the last record of a run, "
                    "torn (or damaged), before the next run's header")
        what = ("records from " + str(self.lost[0]) + " on may be lost (the stretch ends the file)"
                if self.lost is not None and self.lost[1] is None else
                "no record lost" if self.lost is None or self.lost[1] < self.lost[0] else
                f"record {self.lost[0]} lost" if self.lost[0] == self.lost[1] else
                f"records {self.lost[0]}-{self.lost[1]} lost")
        why = {"crc": "failed its CRC", "sync": "held no record start",
               "length": "had an impossible length"}.get(self.reason, self.reason)
        return f"bytes {self.offset}-{self.offset + self.nbytes - 1} {why}: {what}"


@dataclass
class LogContents:
    records: list
    truncated: bool          # the file ended inside a record (crash mid-write)
    header: dict | None
    damaged: list = field(default_factory=list)     # Damage, in file order
    version: int = FORMAT_VERSION
    headers: list = field(default_factory=list)     # every header (more than one: runs were joined)
    run_starts: list = field(default_factory=list)  # index in records where each header's run starts


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise LogError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise LogError(f"{path}: is a directory, not a telemetry log (the service's are "
                       f"{path}/telemetry*.msgpack)") from None
    except OSError as e:
        raise LogError(f"{path}: cannot be read: {e.strerror or e}") from None


def _check_header(path: Path, rec: Any) -> dict:
    if not (isinstance(rec, dict) and rec.get("kind") == "header"):
        raise LogError(f"{path}: not a rockstep telemetry log (no header record)")
    v = rec.get("rockstep_log")
    if v not in (1, FORMAT_VERSION):
        raise LogError(f"{path}: telemetry format version {v!r}; this rockstep reads versions 1 "
                       f"and {FORMAT_VERSION}")
    return rec


def _unpack(path: Path, payload: bytes, where: str) -> Any:
    try:
        return msgpack.unpackb(payload, raw=False, object_hook=_hook, strict_map_key=False)
    except LogError as e:
        raise LogError(f"{path}: {where}: {e}") from None
    except (ValueError, msgpack.UnpackException, TypeError) as e:
        # the CRC held, so the writer wrote this: a format this reader does not know
        raise LogError(f"{path}: {where}: not a msgpack record ({type(e).__name__})") from None


def _read_v2(path: Path, data: bytes) -> LogContents:
    out = LogContents([], False, None)
    n = len(data)
    view = memoryview(data)            # payloads are checked and decoded without a copy
    pos, expect = 0, 0
    pending: Damage | None = None      # a damaged stretch whose lost seqs the next record tells

    def damage(start: int, reason: str) -> None:
        nonlocal pending
        if pending is None:
            pending = Damage(start, 0, reason)

    def resync(start: int) -> int:
        nxt = data.find(SYNC, start + 1)
        return n if nxt < 0 else nxt

    while pos < n:
        if data[pos:pos + 4] != SYNC[:min(4, n - pos)]:
            damage(pos, "sync")
            pos = resync(pos)
            continue
        if pos + _FRAME.size > n:
            out.truncated = True       # torn inside the frame head
            break
        _, seq, length, crc = _FRAME.unpack_from(data, pos)
        end = pos + _FRAME.size + length
        if length > MAX_RECORD_BYTES or end > n:
            nxt = data.find(SYNC, pos + 1)
            if nxt < 0 and length <= MAX_RECORD_BYTES:
                out.truncated = True   # the last record was cut short
                break
            damage(pos, "length")
            pos = n if nxt < 0 else nxt
            continue
        payload = view[pos + _FRAME.size:end]
        if zlib.crc32(payload, zlib.crc32(view[pos + 4:pos + 12])) != crc:
            damage(pos, "crc")
            pos = resync(pos)
            continue
        rec = _unpack(path, payload, f"record {seq} at byte {pos}")
        is_header = isinstance(rec, dict) and rec.get("kind") == "header"
        if pending is not None:
            pending.nbytes = pos - pending.offset
            if not (is_header and seq == 0) and seq >= expect:
                pending.lost = (expect, seq - 1)
            elif is_header and seq == 0:
                pending.reason = "torn"       # the end of an earlier run, then another run's file
            out.damaged.append(pending)
            pending = None
        elif seq > expect:
            # whole records missing with no damaged bytes: cannot happen from one writer
            out.damaged.append(Damage(pos, 0, "gap", (expect, seq - 1)))
        if is_header and seq == 0:
            _check_header(path, rec)
            if out.header is None:
                out.header = rec
            out.headers.append(rec)
            out.run_starts.append(len(out.records))
        else:
            out.records.append(rec)
        expect = seq + 1
        pos = end
    if pending is not None:
        pending.nbytes = n - pending.offset
        # a CRC failure is that one record; damage of another kind at the end of the file may
        # have taken any records after the last good one with it
        pending.lost = (expect, expect) if pending.reason == "crc" else (expect, None)
        out.damaged.append(pending)
    return out


def _read_v1(path: Path, data: bytes) -> LogContents:
    """Version 1: msgpack records back to back, no framing, no check."""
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
    except LogError as e:
        raise LogError(f"{path}: record {len(records) + 1}: {e}") from None
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError, TypeError):
        return LogContents(records, True, header, version=1, headers=[header], run_starts=[0])
    return LogContents(records, consumed < len(data), header, version=1, headers=[header],
                       run_starts=[0])


def read_log(path: str | Path) -> LogContents:
    """All intact records of one log file, what was damaged, and whether its tail was torn.

    LogError (one line, naming the file) for a path that is no telemetry log."""
    path = Path(path)
    data = _read_bytes(path)
    if not data:
        return LogContents([], False, None)
    if data.startswith(SYNC):
        return _read_v2(path, data)
    if data[:1] == SYNC[:1] and len(data) < 4 and SYNC.startswith(data):
        return LogContents([], True, None)        # torn inside the first record's sync
    # version 1 begins with its header, a msgpack map; anything else is not a log
    unpacker = msgpack.Unpacker(raw=False, max_buffer_size=max(len(data), 1 << 20))
    unpacker.feed(data[:1 << 16])
    try:
        first = next(unpacker)
    except (StopIteration, ValueError, TypeError, msgpack.UnpackException, msgpack.ExtraData):
        first = None
    if not (isinstance(first, dict) and first.get("kind") == "header") and SYNC in data:
        # a version-2 file whose first record start is damaged: read on from the next one
        contents = _read_v2(path, data)
        if contents.records or contents.header is not None:
            return contents
    _check_header(path, first)
    return _read_v1(path, data)


def read_header(path: str | Path) -> dict | None:
    """The header of a version-2 file, reading only its start; None if it has none."""
    try:
        with open(path, "rb") as f:
            head = f.read(_FRAME.size)
            if len(head) < _FRAME.size or not head.startswith(SYNC):
                return None
            _, seq, length, crc = _FRAME.unpack(head)
            if seq != 0 or length > 1 << 16:
                return None
            payload = f.read(length)
    except OSError:
        return None
    if zlib.crc32(payload, zlib.crc32(head[4:12])) != crc:
        return None
    try:
        rec = msgpack.unpackb(payload, raw=False)
    except Exception:
        return None
    return rec if isinstance(rec, dict) and rec.get("kind") == "header" else None


@dataclass
class RunContents:
    records: list
    truncated: bool
    header: dict | None
    files: list                   # the parts read, oldest first
    damaged: list                 # (file, Damage)


def read_run(path: str | Path) -> RunContents:
    """The records of the run that wrote `path`: its earlier parts (size rotation) are the
    sibling files `name.N.msgpack` whose header names the same run, read oldest first."""
    path = Path(path)
    first = read_log(path)
    part0 = first.header.get("part", 0) if first.header else 0
    parts = [(part0 if isinstance(part0, int) and not isinstance(part0, bool) else 0, path, first)]
    run = first.header.get("run") if first.header else None
    if run is not None:
        for sib in path.parent.glob(f"{path.stem.split('.')[0]}*{path.suffix}"):
            if sib == path or not sib.is_file():
                continue
            h = read_header(sib)
            part = h.get("part", 0) if h is not None else None
            if not isinstance(part, int) or isinstance(part, bool):
                continue                # not a part this reader can place in the run
            if h.get("run") == run and part != parts[0][0]:
                parts.append((part, sib, None))
    parts.sort(key=lambda p: p[0])
    records, damaged, files = [], [], []
    truncated = False
    for _, f, contents in parts:
        c = contents if contents is not None else read_log(f)
        records += c.records
        damaged += [(f, d) for d in c.damaged]
        truncated = truncated or c.truncated
        files.append(f)
    return RunContents(records, truncated, first.header, files, damaged)


def iter_records(path: str | Path, kind: str | None = None) -> Iterator[dict]:
    for rec in read_log(path).records:
        if kind is None or rec.get("kind") == kind:
            yield rec
