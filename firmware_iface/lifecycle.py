"""Open/close life cycle shared by drivers and cameras: idempotent, and a context manager."""
from __future__ import annotations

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
