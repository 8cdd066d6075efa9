"""sd_notify(3) without libsystemd: READY/STATUS/STOPPING/WATCHDOG datagrams to $NOTIFY_SOCKET.

The socket is non-blocking and every send is best effort: an absent, missing or broken socket
never stops the controller (one warning, then counted silently). `Heartbeat` decides, from the
control loop's own counters, whether a WATCHDOG=1 is deserved, and sends at most one per interval.
`unit_timeout_stop_s` reads the unit's TimeoutStopSec, which the stop sequence must fit in.
"""
from __future__ import annotations

import logging
import math
import os
import re
import socket
import time
from pathlib import Path
from typing import Callable

log = logging.getLogger(__name__)


def _address(value: str) -> str | bytes:
    # A leading '@' names a Linux abstract socket (systemd passes those in containers).
    if value.startswith("@"):
        return b"\0" + value[1:].encode()
    return value


class Notifier:
    """One datagram per call. Safe to call from several threads: each call is one sendto()."""

    def __init__(self, address: str | None = None):
        self.address = address or None
        self.sent = 0
        self.failed = 0
        self._sock: socket.socket | None = None
        self._warned = False
        if self.address is None:
            return
        if not (self.address.startswith("/") or self.address.startswith("@")):
            self._warn(f"NOTIFY_SOCKET={self.address!r} is neither a path nor an abstract name")
            self.address = None
            return
        try:
            s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            s.setblocking(False)
            self._sock = s
        except OSError as e:
            self._warn(f"cannot create the notify socket: {e}")

    @classmethod
    def from_env(cls, environ=os.environ) -> "Notifier":
        return cls(environ.get("NOTIFY_SOCKET"))

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def _warn(self, msg: str) -> None:
        if not self._warned:
            self._warned = True
            log.warning("sd_notify: %s; carrying on without service-manager notifications", msg)

    def send(self, *fields: str) -> bool:
        """Send `KEY=value` fields as one message. False when it could not go out (never raises)."""
        if self._sock is None:
            return False
        try:
            self._sock.sendto("\n".join(fields).encode(), _address(self.address))
        except OSError as e:  # BlockingIOError (full), ENOENT/ECONNREFUSED (manager gone), ...
            self.failed += 1
            self._warn(f"send to {self.address} failed: {e}")
            return False
        self.sent += 1
        return True

    def ready(self, status: str = "") -> bool:
        return self.send("READY=1", *([f"STATUS={status}"] if status else []))

    def status(self, text: str) -> bool:
        return self.send(f"STATUS={text}")

    def stopping(self, status: str = "") -> bool:
        return self.send("STOPPING=1", *([f"STATUS={status}"] if status else []))

    def watchdog(self) -> bool:
        return self.send("WATCHDOG=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def watchdog_timeout_s(environ=os.environ, pid: int | None = None) -> float | None:
    """systemd's WatchdogSec for this process (sd_watchdog_enabled semantics), else None."""
    usec = environ.get("WATCHDOG_USEC")
    if not usec:
        return None
    owner = environ.get("WATCHDOG_PID")
    if owner and owner.strip() != str(os.getpid() if pid is None else pid):
        return None
    try:
        value = int(usec)
    except ValueError:
        log.warning("sd_notify: ignoring WATCHDOG_USEC=%r (not an integer)", usec)
        return None
    return value / 1e6 if value > 0 else None


class Heartbeat:
    """WATCHDOG=1 from the control loop, only while it meets its deadlines.

    Call `tick(ticks, missed)` from the loop after every tick. Once per interval it compares the
    deadlines missed since the last check with the number the interval held; above
    `max_miss_ratio` the ping is withheld (counted in `withheld`), so a loop that keeps overrunning
    lets systemd's watchdog fire. A loop that stops ticking sends nothing at all.
    """

    def __init__(self, notifier: Notifier, interval_s: float, period_s: float,
                 max_miss_ratio: float, now: Callable[[], float] = time.monotonic):
        if not interval_s > 0 or not period_s > 0:
            raise ValueError("interval_s and period_s must be > 0")
        self.notifier = notifier
        self.interval_s = float(interval_s)
        self.max_missed = max_miss_ratio * interval_s / period_s
        self.now = now
        self.pings = 0
        self.withheld = 0
        self._next_s = now() + self.interval_s
        self._missed_at_check = 0
        self._ticks_at_check = 0

    def tick(self, ticks: int, missed: int) -> None:
        t = self.now()
        if t < self._next_s:
            return
        self._next_s = t + self.interval_s
        missed_now = missed - self._missed_at_check
        advanced = ticks > self._ticks_at_check
        self._missed_at_check, self._ticks_at_check = missed, ticks
        if advanced and missed_now <= self.max_missed:
            if self.notifier.watchdog():
                self.pings += 1
        else:
            self.withheld += 1
            log.warning("watchdog: withheld WATCHDOG=1, %d deadlines missed in %.2f s (allowed %.0f)",
                        missed_now, self.interval_s, self.max_missed)


# -- the unit's stop timeout ---------------------------------------------------------------------
# The installed unit (and its drop-ins) wins; a source checkout has the shipped one.
UNIT_PATHS = (Path("/etc/systemd/system/rockstep.service"),
              Path(__file__).resolve().parents[1] / "deploy" / "rockstep.service")
_TIME_UNITS = {"us": 1e-6, "ms": 1e-3, "s": 1.0, "sec": 1.0, "m": 60.0, "min": 60.0,
               "h": 3600.0, "hr": 3600.0, "": 1.0}


def systemd_seconds(value: str) -> float | None:
    """systemd's time span syntax ("10s", "1min 30s", "90", "infinity"); None if unreadable."""
    v = value.strip()
    if v == "infinity":
        return math.inf
    parts = re.findall(r"(\d+(?:\.\d+)?)\s*([a-z]*)", v)
    if not parts or re.sub(r"[\d.\sa-z]", "", v):
        return None
    total = 0.0
    for num, unit in parts:
        if unit not in _TIME_UNITS:
            return None
        total += float(num) * _TIME_UNITS[unit]
    return total


def unit_timeout_stop_s(paths=UNIT_PATHS) -> tuple[float, Path] | None:
    """TimeoutStopSec of the first unit file found (its `.d/*.conf` drop-ins applied), with the
    file it came from; None when no unit is found or it does not set one."""
    for path in map(Path, paths):
        if not path.is_file():
            continue
        found = None
        files = [path] + sorted(path.with_name(path.name + ".d").glob("*.conf"))
        for f in files:
            try:
                text = f.read_text(errors="replace")
            except OSError:
                continue
            section = None
            for line in text.splitlines():
                line = line.strip()
                if line.startswith("["):
                    section = line
                elif section == "[Service]" and re.match(r"Timeout(Stop)?Sec\s*=", line):
                    s = systemd_seconds(line.split("=", 1)[1])
                    if s is not None:
                        found = (s, f)
        return found
    return None
