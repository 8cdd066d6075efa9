"""Open/close life cycle shared by drivers and cameras: idempotent, and a context manager; and
helper processes that end with the process that started them."""
from __future__ import annotations

import signal

from firmware_iface.errors import DriverClosed


class Openable:
    """Subclasses implement `_open` and `_close`; `open`/`close` may be called any number of times."""

    _is_open = False

    @property
    def is_open(self) -> bool:
        return self._is_open

    def open(self):
        if not self._is_open:
            self._open()
            self._is_open = True
        return self

    def close(self) -> None:
        if self._is_open:
            self._is_open = False
            self._close()

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def _require_open(self) -> None:
        if not self._is_open:
            raise DriverClosed(f"{type(self).__name__} is not open")

    def _open(self) -> None:
        pass

    def _close(self) -> None:
        pass


def die_with_parent(sig: int = signal.SIGTERM) -> bool:
    """Have the kernel send `sig` to this process when its parent dies (Linux PR_SET_PDEATHSIG),
    so a helper process (perception worker, camera renderer, bench run) never outlives a
    controller that was killed. Returns False where the call is not available."""
    import ctypes
    try:
        return ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(sig)) == 0
    except (OSError, AttributeError):
        return False
