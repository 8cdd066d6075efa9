"""Progress of a long step on the command line: a line on stderr every few seconds while it runs,
so no command sits silent for more than `every_s`."""
from __future__ import annotations

import sys
import threading
import time


class Progress:
    """`with Progress("terrain seed 7: rock drop"):` prints `… 2 s`, `… 4 s` on stderr until the
    block ends, then the total when it took longer than every_s."""

    def __init__(self, label: str, every_s: float = 2.0, stream=None):
        self.label, self.every_s = label, every_s
        self.stream = stream if stream is not None else sys.stderr
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.lines = 0

    def _say(self, text: str) -> None:
        print(f"{self.label}: {text}", file=self.stream, flush=True)
        self.lines += 1

    def _run(self) -> None:
        while not self._stop.wait(self.every_s):
            self._say(f"{time.perf_counter() - self.t0:.0f} s …")

    def __enter__(self) -> "Progress":
        self.t0 = time.perf_counter()
        self._thread = threading.Thread(target=self._run, name="progress", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, exc_type, *exc) -> None:
        self._stop.set()
        self._thread.join()
        dt = time.perf_counter() - self.t0
        if dt >= self.every_s and exc_type is None:
            self._say(f"done in {dt:.1f} s")
