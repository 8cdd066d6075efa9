"""Live Foxglove view: a WebSocket server (foxglove-sdk) fed with telemetry records.

The control thread only enqueues (`put`, the same call as TelemetryWriter.put: never blocks, a
full queue drops the record and counts it); a thread of its own converts records to messages
and hands them to the server, whose I/O runs in the SDK's own threads. Open it in Foxglove with
"Open connection" → `ws://HOST:PORT`.
"""
from __future__ import annotations

import logging
import math
import queue
import threading

from runtime.viz.convert import Converter, Publisher

log = logging.getLogger(__name__)


class LiveView:
    """A Foxglove WebSocket server on host:port (port 0: any free port; `port` tells which)."""

    wants_maps = True           # result records carry the maps (runtime.onboard)

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, queue_size: int = 512,
                 name: str = "rockstep"):
        self.host, self.requested_port, self.name = host, port, name
        self.dropped = 0
        self.published = 0
        self.errors = 0
        self._q: queue.Queue = queue.Queue(maxsize=queue_size)
        self._thread: threading.Thread | None = None
        self._server = None
        self._pub: Publisher | None = None

    @property
    def port(self) -> int:
        return self._server.port if self._server is not None else self.requested_port

    def start(self) -> "LiveView":
        import time

        from runtime.config import ConfigError
        try:
            import foxglove
        except ImportError:
            raise ConfigError("[service] viz: the live view needs foxglove-sdk "
                              "(pip install 'rockstep[viz]')") from None
        ctx = foxglove.Context()
        try:
            self._server = foxglove.start_server(name=self.name, host=self.host,
                                                 port=self.requested_port, context=ctx)
        except Exception as e:          # the SDK raises its own error for a port in use
            raise ConfigError(f"[service] viz_port: cannot serve the live view on "
                              f"{self.host}:{self.requested_port}: {e}") from None
        self._pub = Publisher(ctx)
        self._pub.declare()
        # the result records sent here carry the whole maps (wants_maps): no rebuilding
        self._conv = Converter({"kind": "header", "t_s": time.time()}, window_maps=False)
        self._thread = threading.Thread(target=self._run, name="foxglove-live", daemon=True)
        self._thread.start()
        log.info("live view: ws://%s:%d (Foxglove: Open connection)", self.host, self.port)
        return self

    def put(self, kind: str, t_s: float, **fields) -> bool:
        try:
            self._q.put_nowait((kind, t_s, fields))
            return True
        except queue.Full:
            self.dropped += 1
            return False

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            kind, t_s, fields = item
            try:
                for topic, msg, ns in self._conv.convert({"kind": kind, "t_s": t_s, **fields}):
                    self._pub.log(topic, msg, ns)
                    self.published += 1
            except Exception as e:           # a view must never take the robot down
                self.errors += 1
                if self.errors == 1:
                    log.warning("live view: record %r not shown: %s", kind, e)

    def close(self, timeout_s: float = 2.0) -> None:
        if self._thread is not None:
            try:
                self._q.put(None, timeout=timeout_s)
            except queue.Full:
                pass
            self._thread.join(timeout_s)
            self._thread = None
        if self._server is not None:
            self._server.stop()
            self._server = None


class Tee:
    """TelemetryWriter.put to several sinks (the log and the live view); `wants_maps` if any."""

    def __init__(self, *sinks):
        self.sinks = [s for s in sinks if s is not None]
        self.wants_maps = any(getattr(s, "wants_maps", False) for s in self.sinks)

    def put(self, kind: str, t_s: float, **fields) -> bool:
        ok = True
        lean = None
        for s in self.sinks:
            if "maps" in fields and not getattr(s, "wants_maps", False):
                if lean is None:
                    lean = {k: v for k, v in fields.items() if k != "maps"}
                ok = s.put(kind, t_s, **lean) and ok
            else:
                ok = s.put(kind, t_s, **fields) and ok
        return ok


class LiveSink:
    """The service's TelemetrySink (runtime.logfiles: put(record)) teed into a LiveView."""

    def __init__(self, sink, live: LiveView):
        self.sink, self.live = sink, live

    @property
    def written(self) -> int:
        return self.sink.written

    @property
    def dropped(self) -> int:
        return self.sink.dropped

    def put(self, record: dict) -> bool:
        fields = dict(record)
        self.live.put("tick", fields.pop("t_s", math.nan), **fields)
        return self.sink.put(record)

    def close(self) -> None:
        self.sink.close()
        self.live.close()
