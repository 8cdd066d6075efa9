"""sd_notify(3) without libsystemd: READY/STATUS/STOPPING/WATCHDOG datagrams to $NOTIFY_SOCKET.

The socket is non-blocking and every send is best effort: an absent, missing or broken socket
never stops the controller (one warning, then counted silently). `Heartbeat` decides, from the
control loop's own counters, whether a WATCHDOG=1 is deserved, and sends at most one per interval.
"""
from __future__ import annotations

import logging
import os
import socket
import time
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
