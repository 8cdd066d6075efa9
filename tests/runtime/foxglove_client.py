"""A small Foxglove WebSocket client for the tests (RFC 6455 over a plain socket, the
foxglove.websocket.v1 subprotocol): connect, subscribe to every advertised channel, collect the
messages and decode protobuf ones with the schema the server advertised."""
from __future__ import annotations

import base64
import json
import os
import socket
import struct
import threading
import time


def decoder(schema_name: str, schema_b64: str):
    """protobuf message class of an advertised channel (its schema: a FileDescriptorSet)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(schema_b64))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


class FoxgloveClient:
    def __init__(self, host: str, port: int):
        self.host, self.port = host, port
        self.channels: dict = {}          # channel id → advertise entry
        self.messages: dict = {}          # topic → [payload bytes]
        self.server_info: dict | None = None
        self._subs: dict = {}             # subscription id → channel id
        self._sock: socket.socket | None = None
        self._stop = threading.Event()
        self.thread: threading.Thread | None = None

    # -- WebSocket ------------------------------------------------------------------------------
    def connect(self, timeout_s: float = 30.0) -> None:
        """Retry until the server accepts (it may not have started yet)."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                s = socket.create_connection((self.host, self.port), timeout=1.0)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)
        key = base64.b64encode(os.urandom(16)).decode()
        s.sendall((f"GET / HTTP/1.1\r\nHost: {self.host}:{self.port}\r\nUpgrade: websocket\r\n"
                   f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                   "Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: foxglove.sdk.v1, foxglove.websocket.v1\r\n"
                   "\r\n").encode())
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = s.recv(4096)
            if not chunk:
                raise ConnectionError("the server closed during the handshake")
            head += chunk
        status = head.split(b"\r\n", 1)[0]
        if b" 101 " not in status:
            raise ConnectionError(f"handshake refused: {status!r}")
        self._buf = head.split(b"\r\n\r\n", 1)[1]
        s.settimeout(0.2)
        self._sock = s

    def _read(self, n: int) -> bytes:
        while len(self._buf) < n:
            try:
                chunk = self._sock.recv(1 << 16)
            except socket.timeout:
                if self._stop.is_set():
                    raise ConnectionError("stopped") from None
                continue
            if not chunk:
                raise ConnectionError("closed")
            self._buf += chunk
        out, self._buf = self._buf[:n], self._buf[n:]
        return out

    def _frame(self) -> tuple[int, bytes]:
        """One whole message (continuation frames joined): (opcode, payload)."""
        opcode, data = None, b""
        while True:
            b0, b1 = self._read(2)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._read(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._read(8))[0]
            mask = self._read(4) if b1 & 0x80 else None
            payload = self._read(n)
            if mask:
                payload = bytes(c ^ mask[i % 4] for i, c in enumerate(payload))
            op = b0 & 0x0F
            if op >= 0x8:                         # control frames come between fragments
                if op == 0x8:
                    raise ConnectionError("closed by the server")
                if op == 0x9:
                    self._send(0xA, payload)
                continue
            if op != 0:
                opcode = op
            data += payload
            if b0 & 0x80:
                return opcode, data

    def _send(self, opcode: int, payload: bytes) -> None:
        mask = os.urandom(4)
        n = len(payload)
        head = bytes([0x80 | opcode])
        head += bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + struct.pack(">H", n)
        self._sock.sendall(head + mask + bytes(c ^ mask[i % 4] for i, c in enumerate(payload)))

    # -- Foxglove protocol ----------------------------------------------------------------------
    def _handle(self, opcode: int, data: bytes) -> None:
        if opcode == 0x1:
            msg = json.loads(data)
            if msg.get("op") == "serverInfo":
                self.server_info = msg
            elif msg.get("op") == "advertise":
                subs = []
                for ch in msg["channels"]:
                    self.channels[ch["id"]] = ch
                    sid = len(self._subs) + 1
                    self._subs[sid] = ch["id"]
                    subs.append({"id": sid, "channelId": ch["id"]})
                self._send(0x1, json.dumps({"op": "subscribe", "subscriptions": subs}).encode())
        elif opcode == 0x2 and data[:1] == b"\x01":       # message data
            sid, _t_ns = struct.unpack_from("<IQ", data, 1)
            ch = self.channels.get(self._subs.get(sid))
            if ch is not None:
                self.messages.setdefault(ch["topic"], []).append(data[13:])

    def run(self) -> None:
        try:
            while not self._stop.is_set():
                self._handle(*self._frame())
        except (ConnectionError, OSError):
            pass

    def start(self) -> "FoxgloveClient":
        def body():
            try:
                self.connect()
            except OSError:
                return
            self.run()
        self.thread = threading.Thread(target=body, daemon=True)
        self.thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._sock is not None:
            try:
                self._send(0x8, struct.pack(">H", 1000))      # a clean close
            except OSError:
                pass
        if self.thread is not None:
            self.thread.join(5.0)
        if self._sock is not None:
            self._sock.close()

    def decode(self, topic: str, i: int = -1):
        ch = next(c for c in self.channels.values() if c["topic"] == topic)
        if ch["encoding"] == "json":
            return json.loads(self.messages[topic][i])
        return decoder(ch["schemaName"], ch["schema"]).FromString(self.messages[topic][i])


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
