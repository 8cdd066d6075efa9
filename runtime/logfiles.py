"""Telemetry files in the state directory, and log lines that journald reads with their levels.

Serve talks to telemetry through `TelemetrySink` only: the control thread calls `put()` (never
blocks; a full queue drops and counts). `open_telemetry` backs it with the crash-safe msgpack
log of runtime.telemetry (bounded queue, writer thread, size-based rotation, CRC per record);
each service start begins a new file, the previous run's rotated aside.
"""
from __future__ import annotations

import logging
import math
import os
from pathlib import Path
from typing import Protocol

log = logging.getLogger(__name__)

TELEMETRY_NAME = "telemetry.msgpack"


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


class MsgpackTelemetry:
    """TelemetrySink over runtime.telemetry.TelemetryWriter: each record is one "tick" record."""

    def __init__(self, directory: str | Path, max_bytes: int, keep: int, queue_size: int = 8192):
        from runtime.telemetry import TelemetryWriter
        self.path = Path(directory) / TELEMETRY_NAME
        self._w = TelemetryWriter(self.path, queue_size=queue_size, rotate_bytes=max_bytes,
                                  keep_files=keep, header={"source": "serve"}).start()

    @property
    def written(self) -> int:
        return self._w.stats.written

    @property
    def dropped(self) -> int:
        return self._w.stats.dropped

    def put(self, record: dict) -> bool:
        fields = dict(record)
        return self._w.put("tick", fields.pop("t_s", math.nan), **fields)

    def close(self) -> None:
        self._w.close()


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
        sink = MsgpackTelemetry(directory, max_bytes, keep)
    except OSError as e:
        log.warning("telemetry off: cannot write %s: %s", directory, e)
        return NullTelemetry()
    log.info("telemetry: %s (%.0f Hz, rotating at %d bytes, %d kept)", sink.path, hz,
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
