"""The serial wire protocol between rockstep and the motor hub (docs/protocol.md).

A frame is COBS(payload ‖ u32 seq ‖ u32 CRC-32) followed by one 0x00 delimiter. The payload is
a msgpack array `[type, field, ...]`; a message's joint and sensor vectors travel together as
one msgpack `bin` of little-endian float32, which a microcontroller can memcpy into a struct.

`encode(msg, seq)` and `FrameDecoder.feed(chunk)` are pure: no I/O, and the decoder never raises
on bad bytes — it counts what it threw away in `decoder.stats` and carries on at the next 0x00.
Every decoded field is checked (type, length, finite, range) before it becomes a message.
A decoder may be given a budget per feed (frames and bytes examined); what it did not reach is
carried over to the next feed, so a flood of garbage costs each call a bounded amount of work.
"""
from __future__ import annotations

import re
import struct
import zlib
from dataclasses import asdict, dataclass

import msgpack
import numpy as np
from cobs import cobs

from firmware_iface.messages import N_JOINTS, N_LEGS, Fault, JointCommand, RobotState

PROTOCOL_VERSION = 1

MAX_PAYLOAD = 512                       # bytes of msgpack; the largest message is 245
TRAILER = struct.Struct("<II")          # seq, CRC-32 (IEEE 802.3, as zlib.crc32)
MAX_BODY = MAX_PAYLOAD + TRAILER.size
MAX_FRAME = cobs.max_encoded_length(MAX_BODY)   # without the delimiter
DELIMITER = b"\x00"
# The control thread's decode budget per read (SerialDriver). The costliest bytes are a stream of
# one-byte frames (01 00, about 1 µs a frame), the costliest frames full RobotStates with a good
# CRC (6 µs each on a quiet machine, 2-3 times that under load). 16 frames and 4 kB keep a flood
# of either near 0.1 ms, and take in eight times the state stream of a 1 kHz hub read at 500 Hz:
# a host starved to a fraction of its rate still catches up with the stream instead of reading
# ever older states.
FEED_FRAMES = 16
FEED_BYTES = 4096
_RUN = re.compile(b"[^\x00]+")     # one frame (or the start of one) between delimiters
SEQ_MOD = 1 << 32
CRC_RESIDUE = 0x2144DF1C                # zlib.crc32(data + crc32(data) as u32 LE), any data

# Message type ids: the first element of every payload array.
T_HELLO, T_PING, T_PONG, T_ARM, T_DISARM = 0x01, 0x02, 0x03, 0x04, 0x05
T_JOINT_COMMAND, T_ROBOT_STATE, T_FAULT = 0x10, 0x20, 0x30

ROLES = ("host", "hub")
KNOWN_FAULTS = int(Fault.BAD_READING | Fault.WATCHDOG | Fault.HOST_SKIPPED | Fault.OVER_TORQUE
                   | Fault.OVER_TEMPERATURE | Fault.ESTOP | Fault.DISARMED | Fault.COMMS)
MAX_TEXT = 200                          # characters of Hello.info / FaultReport.reason

# Wire sanity limits, independent of any one robot: a value outside them is a garbled frame.
# The robot's own joint limits are checked by the driver (host) and the firmware (hub).
WIRE_LIMITS = {
    "q": 2 * np.pi,          # rad
    "qd": 200.0,             # rad/s
    "kp": 1000.0,            # N·m/rad, and >= 0
    "kd": 100.0,             # N·m·s/rad, and >= 0
    "tau_ff": 100.0,         # N·m
    "tau": 100.0,            # N·m
    "foot_force": 1000.0,    # N
    "imu_gyro": 100.0,       # rad/s
    "imu_accel": 1000.0,     # m/s²
}
QUAT_NORM_TOL = 0.1


@dataclass(frozen=True)
class Hello:
    """Sent by each side on connect; the hub answers the host's Hello with its own."""

    version: int = PROTOCOL_VERSION
    role: str = "host"
    n_joints: int = N_JOINTS
    watchdog_ms: int = 0      # the hub's command watchdog; 0 from the host
    info: str = ""


@dataclass(frozen=True)
class Ping:
    nonce: int


@dataclass(frozen=True)
class Pong:
    nonce: int


@dataclass(frozen=True)
class Arm:
    """Host asks the hub to clear latched faults and accept commands again."""


@dataclass(frozen=True)
class Disarm:
    """Host asks the hub to go to its safe output (damping or torque off) now."""


@dataclass(frozen=True)
class FaultReport:
    """Hub tells the host a fault latched (or an Arm was refused) and why."""

    faults: Fault
    reason: str = ""


Message = Hello | Ping | Pong | Arm | Disarm | FaultReport | JointCommand | RobotState


class ProtocolError(ValueError):
    """A message cannot be encoded (wrong shape, non-finite or out-of-range field)."""


_F32 = np.dtype("<f4")     # dtype objects, not strings: numpy parses a string on every call
_F64 = np.dtype(np.float64)


# -- vector layouts -------------------------------------------------------------------------------
class _Layout:
    """The float32 vectors of one message type, concatenated in one msgpack bin (one memcpy
    from a packed struct on the firmware side), checked and converted as one block."""

    def __init__(self, fields: list[tuple[str, int, float, float]]):
        self.names = [f[0] for f in fields]
        self.sizes = [f[1] for f in fields]
        self.offsets = np.cumsum([0] + self.sizes)
        self.lo = np.concatenate([np.full(n, lo) for _, n, lo, _ in fields])
        self.hi = np.concatenate([np.full(n, hi) for _, n, _, hi in fields])
        self.total = int(self.offsets[-1])

    def pack(self, values) -> bytes:
        try:
            # The usual case, 1-D float64 arrays of the right sizes, in five numpy calls.
            if list(map(len, values)) == self.sizes:
                a = np.concatenate(values)
                if a.ndim == 1 and a.dtype is _F64 and self._within(a):
                    return a.astype(_F32).tobytes()
        except (TypeError, ValueError):
            pass
        # Not the usual 1-D float arrays, or a value is out of range: convert each, and name
        # the one that is wrong.
        arrays = []
        for k, v in enumerate(values):
            v = np.asarray(v, dtype=np.float64)
            if v.size != self.sizes[k]:
                raise ProtocolError(f"{self.names[k]}: expected {self.sizes[k]} values, "
                                    f"got {v.size}") from None
            arrays.append(v.reshape(-1))
        a = np.concatenate(arrays)
        self._check(a, ProtocolError)
        return a.astype(_F32).tobytes()

    def _within(self, a: np.ndarray) -> bool:
        # argmin stops at the first NaN, so the comparison that follows is also the finite
        # check; it costs a fifth of min().
        d = a - self.lo
        if d[d.argmin()] >= 0.0:
            d = self.hi - a
            return bool(d[d.argmin()] >= 0.0)
        return False

    def _check(self, a: np.ndarray, error: type) -> None:
        if self._within(a):
            return
        ok = (a >= self.lo) & (a <= self.hi)
        k = int(np.searchsorted(self.offsets, int(np.argmin(ok)), side="right")) - 1
        raise error(f"{self.names[k]}: not finite or outside the wire limits "
                    f"[{self.lo[self.offsets[k]]:g}, {self.hi[self.offsets[k]]:g}]")

    def unpack(self, raw, offset: int = 0) -> np.ndarray:
        if type(raw) is not bytes or len(raw) != offset + 4 * self.total:
            raise SchemaError(f"{'‖'.join(self.names)}: expected bin of {4 * self.total} bytes")
        a = np.frombuffer(raw, _F32, offset=offset).astype(_F64)
        self._check(a, SchemaError)
        return a


_L = WIRE_LIMITS
_CMD = _Layout([("q", N_JOINTS, -_L["q"], _L["q"]), ("qd", N_JOINTS, -_L["qd"], _L["qd"]),
                ("kp", N_JOINTS, 0.0, _L["kp"]), ("kd", N_JOINTS, 0.0, _L["kd"]),
                ("tau_ff", N_JOINTS, -_L["tau_ff"], _L["tau_ff"])])
_STATE = _Layout([("q", N_JOINTS, -_L["q"], _L["q"]), ("qd", N_JOINTS, -_L["qd"], _L["qd"]),
                  ("tau", N_JOINTS, -_L["tau"], _L["tau"]),
                  ("foot_force", 3 * N_LEGS, -_L["foot_force"], _L["foot_force"]),
                  ("imu_quat_xyzw", 4, -1.0 - QUAT_NORM_TOL, 1.0 + QUAT_NORM_TOL),
                  ("imu_gyro", 3, -_L["imu_gyro"], _L["imu_gyro"]),
                  ("imu_accel", 3, -_L["imu_accel"], _L["imu_accel"])])


# A JointCommand payload is msgpack [T_JOINT_COMMAND, bin of fixed length]: always these bytes
# followed by the vector block, so both sides can skip msgpack for it (any other encoding of
# the same array still goes through msgpack when decoding).
_CMD_BIN = 4 * _CMD.total
_CMD_HEAD = msgpack.packb([T_JOINT_COMMAND, bytes(_CMD_BIN)], use_bin_type=True)[:-_CMD_BIN]
_CMD_PAYLOAD_LEN = len(_CMD_HEAD) + _CMD_BIN


def _unit_quaternion(quat: np.ndarray) -> bool:
    """|q|² within 2·QUAT_NORM_TOL of 1, for a checked finite 4-vector (in Python floats: a
    numpy dot product of four numbers costs three times as much)."""
    x, y, z, w = quat.tolist()
    return abs(x * x + y * y + z * z + w * w - 1.0) <= 2 * QUAT_NORM_TOL


# -- encoding ------------------------------------------------------------------------------------
def _check_int(name: str, v, lo: int, hi: int) -> int:
    v = int(v)
    if not lo <= v <= hi:
        raise ProtocolError(f"{name}: {v} is outside [{lo}, {hi}]")
    return v


def _check_str(name: str, v, choices=None) -> str:
    if not isinstance(v, str) or len(v) > MAX_TEXT:
        raise ProtocolError(f"{name}: expected a string of at most {MAX_TEXT} characters")
    if choices is not None and v not in choices:
        raise ProtocolError(f"{name}: {v!r} is not one of {choices}")
    return v


def _check_faults(v) -> int:
    f = _check_int("faults", v, 0, SEQ_MOD - 1)
    if f & ~KNOWN_FAULTS:
        raise ProtocolError(f"faults: unknown bits {f & ~KNOWN_FAULTS:#x}")
    return f


def _payload(msg: Message) -> list:
    if isinstance(msg, JointCommand):
        return [T_JOINT_COMMAND, _CMD.pack((msg.q, msg.qd, msg.kp, msg.kd, msg.tau_ff))]
    if isinstance(msg, RobotState):
        c = msg.foot_contact
        if len(c) != N_LEGS:
            raise ProtocolError(f"foot_contact: expected {N_LEGS} flags, got {len(c)}")
        bits = (1 if c[0] else 0) | (2 if c[1] else 0) | (4 if c[2] else 0) | (8 if c[3] else 0)
        t_s = float(msg.t_s)
        if not 0.0 <= t_s < 1.8e13:
            raise ProtocolError(f"t_s: {msg.t_s!r} is not a time the hub can send")
        quat = np.asarray(msg.imu_quat_xyzw, dtype=np.float64).reshape(-1)
        vectors = _STATE.pack((msg.q, msg.qd, msg.tau, np.asarray(msg.foot_force).reshape(-1),
                               quat, msg.imu_gyro, msg.imu_accel))
        if not _unit_quaternion(quat):
            raise ProtocolError("imu_quat_xyzw: not a unit quaternion")
        return [T_ROBOT_STATE, int(round(t_s * 1e6)), vectors, bits, _check_faults(msg.faults)]
    if isinstance(msg, Hello):
        return [T_HELLO, _check_int("version", msg.version, 0, 255),
                _check_str("role", msg.role, ROLES), _check_int("n_joints", msg.n_joints, 1, 64),
                _check_int("watchdog_ms", msg.watchdog_ms, 0, 60_000), _check_str("info", msg.info)]
    if isinstance(msg, Ping):
        return [T_PING, _check_int("nonce", msg.nonce, 0, SEQ_MOD - 1)]
    if isinstance(msg, Pong):
        return [T_PONG, _check_int("nonce", msg.nonce, 0, SEQ_MOD - 1)]
    if isinstance(msg, Arm):
        return [T_ARM]
    if isinstance(msg, Disarm):
        return [T_DISARM]
    if isinstance(msg, FaultReport):
        return [T_FAULT, _check_faults(msg.faults), _check_str("reason", msg.reason)]
    raise ProtocolError(f"not a protocol message: {type(msg).__name__}")


def encode_payload(msg: Message) -> bytes:
    """The msgpack payload of a message; every field checked as strictly as the decoder will."""
    if type(msg) is JointCommand:
        return _CMD_HEAD + _CMD.pack((msg.q, msg.qd, msg.kp, msg.kd, msg.tau_ff))
    return msgpack.packb(_payload(msg), use_bin_type=True)


def encode(msg: Message, seq: int) -> bytes:
    """One complete frame: COBS(payload ‖ u32 seq ‖ u32 CRC-32) ‖ 0x00."""
    return frame(encode_payload(msg), seq)


def frame(payload: bytes, seq: int) -> bytes:
    """Frame an already packed payload (no schema check: tests and fault injection use it)."""
    if len(payload) > MAX_PAYLOAD:
        raise ProtocolError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    head = payload + _SEQ.pack(seq % SEQ_MOD)
    return cobs.encode(head + _SEQ.pack(zlib.crc32(head))) + DELIMITER


_SEQ = struct.Struct("<I")


# -- decoding ------------------------------------------------------------------------------------
class SchemaError(ValueError):
    """A payload unpacked but is not a valid message."""


def _unpack(payload: bytes):
    return msgpack.unpackb(payload, raw=False, use_list=True, strict_map_key=True,
                           max_bin_len=MAX_PAYLOAD, max_str_len=4 * MAX_TEXT, max_array_len=16,
                           max_map_len=0, max_ext_len=0)


def _int(name: str, v, lo: int, hi: int) -> int:
    if type(v) is not int or not lo <= v <= hi:
        raise SchemaError(f"{name}: expected an integer in [{lo}, {hi}]")
    return v


def _str(name: str, v, choices=None) -> str:
    if type(v) is not str or len(v) > MAX_TEXT:
        raise SchemaError(f"{name}: expected a string of at most {MAX_TEXT} characters")
    if choices is not None and v not in choices:
        raise SchemaError(f"{name}: {v!r} is not one of {choices}")
    return v


_FAULTS = {f: Fault(f) for f in range(KNOWN_FAULTS + 1) if not f & ~KNOWN_FAULTS}


def _faults(v) -> Fault:
    f = _FAULTS.get(v) if type(v) is int else None   # building an IntFlag costs a microsecond
    if f is None:
        raise SchemaError(f"faults: expected an integer made of the known bits {KNOWN_FAULTS:#x}")
    return f


_ARITY = {T_HELLO: 6, T_PING: 2, T_PONG: 2, T_ARM: 1, T_DISARM: 1, T_JOINT_COMMAND: 2,
          T_ROBOT_STATE: 5, T_FAULT: 3}
_CONTACT_BITS = np.array([[bool(b >> i & 1) for i in range(N_LEGS)] for b in range(1 << N_LEGS)])


def parse_payload(payload: bytes) -> Message:
    """msgpack payload to a validated message. Raises SchemaError on anything else."""
    if (type(payload) is bytes and len(payload) == _CMD_PAYLOAD_LEN
            and payload.startswith(_CMD_HEAD)):
        a = _CMD.unpack(payload, len(_CMD_HEAD)).reshape(5, N_JOINTS)
        return JointCommand(q=a[0], qd=a[1], kp=a[2], kd=a[3], tau_ff=a[4])
    try:
        obj = _unpack(payload)
    except Exception as e:  # msgpack raises several unrelated types on garbage
        raise SchemaError(f"not msgpack: {type(e).__name__}") from None
    if type(obj) is not list or not obj or type(obj[0]) is not int:
        raise SchemaError("payload must be an array starting with a type id")
    t = obj[0]
    if _ARITY.get(t) != len(obj):
        raise SchemaError(f"type {t:#x}: unknown or wrong number of fields ({len(obj)})")
    if t == T_JOINT_COMMAND:
        a = _CMD.unpack(obj[1]).reshape(5, N_JOINTS)
        return JointCommand(q=a[0], qd=a[1], kp=a[2], kd=a[3], tau_ff=a[4])
    if t == T_ROBOT_STATE:
        t_us = _int("t_us", obj[1], 0, (1 << 64) - 1)
        a = _STATE.unpack(obj[2])
        bits = _int("foot_contact", obj[3], 0, (1 << N_LEGS) - 1)
        quat = a[48:52]
        if not _unit_quaternion(quat):
            raise SchemaError("imu_quat_xyzw: not a unit quaternion")
        return RobotState(t_s=t_us * 1e-6, q=a[0:12], qd=a[12:24], tau=a[24:36],
                          foot_contact=_CONTACT_BITS[bits].copy(),
                          foot_force=a[36:48].reshape(N_LEGS, 3), imu_quat_xyzw=quat,
                          imu_gyro=a[52:55], imu_accel=a[55:58], faults=_faults(obj[4]))
    if t == T_HELLO:
        return Hello(version=_int("version", obj[1], 0, 255), role=_str("role", obj[2], ROLES),
                     n_joints=_int("n_joints", obj[3], 1, 64),
                     watchdog_ms=_int("watchdog_ms", obj[4], 0, 60_000), info=_str("info", obj[5]))
    if t == T_PING:
        return Ping(_int("nonce", obj[1], 0, SEQ_MOD - 1))
    if t == T_PONG:
        return Pong(_int("nonce", obj[1], 0, SEQ_MOD - 1))
    if t == T_ARM:
        return Arm()
    if t == T_DISARM:
        return Disarm()
    return FaultReport(_faults(obj[1]), _str("reason", obj[2]))


@dataclass
class DecoderStats:
    """What the decoder saw. frames == ok + cobs_errors + short + crc_errors + schema_errors
    + oversize always holds; seq_gaps/lost/repeats describe the accepted frames' sequence."""

    bytes_in: int = 0
    frames: int = 0          # delimited chunks examined (empty chunks between delimiters excluded)
    ok: int = 0
    cobs_errors: int = 0
    short: int = 0           # decoded body too short to hold seq and CRC
    crc_errors: int = 0
    schema_errors: int = 0
    oversize: int = 0
    seq_gaps: int = 0        # accepted frames whose seq was not last + 1 (forward jump)
    lost: int = 0            # frames missing in those jumps
    repeats: int = 0         # accepted frames whose seq was not newer than the last (dup/reorder)
    budget_stops: int = 0    # feeds that reached their budget and carried bytes over

    def as_dict(self) -> dict:
        return asdict(self)

    @property
    def rejected(self) -> int:
        return self.cobs_errors + self.short + self.crc_errors + self.schema_errors + self.oversize


class FrameDecoder:
    """Stream of bytes in, list of (seq, message) out. Never raises on input bytes.

    With a budget, one feed() examines at most `max_frames` non-empty frames and looks at most
    `max_bytes` bytes ahead; the rest waits in the decoder, `backlog` is set, and the next feed
    (new bytes or b"") goes on from there. Nothing is dropped: only when the oversize rule
    says so, as without a budget."""

    def __init__(self, max_frame: int = MAX_FRAME, max_frames: int | None = None,
                 max_bytes: int | None = None):
        if max_frames is not None and max_frames < 1:
            raise ValueError(f"max_frames must be >= 1, got {max_frames}")
        if max_bytes is not None and max_bytes <= max_frame:
            # a window must hold the largest frame and its delimiter, or it would never finish
            raise ValueError(f"max_bytes must exceed max_frame ({max_frame}), got {max_bytes}")
        self.max_frame = max_frame
        self.max_frames = max_frames
        self.max_bytes = max_bytes
        self.stats = DecoderStats()
        self.backlog = False        # the last feed stopped at its budget with bytes unexamined
        self._buf = bytearray()     # bytes not yet examined, from the start of a frame
        self._skipping = False      # inside an oversize frame: drop bytes until the next 0x00
        self._last_seq: int | None = None

    @property
    def pending(self) -> int:
        """Bytes received and not yet consumed (a partial frame, or the carried-over backlog)."""
        return len(self._buf)

    @property
    def room(self) -> int | None:
        """How many new bytes the next feed can examine (None: no byte budget)."""
        return None if self.max_bytes is None else max(0, self.max_bytes - len(self._buf))

    def reset(self) -> None:
        """Drop any partial frame and backlog and the sequence (a reopened port); the stats are
        kept."""
        self._buf.clear()
        self._skipping = False
        self.backlog = False
        self._last_seq = None

    def reset_sequence(self) -> None:
        """Forget the last seq (the peer restarted, e.g. after a Hello)."""
        self._last_seq = None

    def feed(self, chunk: bytes = b"", max_frames: int | None = None) -> list[tuple[int, Message]]:
        """Messages completed by chunk (and by the backlog); max_frames lowers this call's frame
        budget (a caller sharing one budget among several feeds)."""
        st = self.stats
        st.bytes_in += len(chunk)
        out: list[tuple[int, Message]] = []
        buf = self._buf
        if not buf and not self._skipping and chunk.find(0) == len(chunk) - 1 > 0:
            self.backlog = False               # the usual case: exactly one whole frame
            self._one(bytes(chunk[:-1]), out)
            return out
        buf += chunk
        n = len(buf)
        end = n if self.max_bytes is None else min(n, self.max_bytes)
        frames_left = self.max_frames if max_frames is None else max_frames
        if frames_left is None:
            frames_left = -1
        pos = 0
        if self._skipping:
            d = buf.find(0, 0, end)
            if d < 0:
                pos = end                      # all of it is the oversize frame: dropped
            else:
                self._skipping = False
                pos = d + 1
        search = _RUN.search
        while frames_left and pos < end:
            m = search(buf, pos, end)
            if m is None:                      # only delimiters (empty frames) up to the window
                pos = end
                break
            start, stop = m.span()
            if stop < n and buf[stop] == 0:
                self._one(bytes(buf[start:stop]), out)
                frames_left -= 1
                pos = stop + 1
            elif stop - start > self.max_frame:
                st.frames += 1                 # too long already: drop it without buffering
                st.oversize += 1
                self._skipping = True
                pos = stop
                break
            else:
                pos = start                    # a frame still arriving, or past the window
                break
        del buf[:pos]
        self.backlog = bool(buf) and (frames_left == 0 or end < n)
        if self.backlog:
            st.budget_stops += 1
        return out

    def _one(self, block: bytes, out: list) -> None:
        st = self.stats
        st.frames += 1
        if len(block) > self.max_frame:
            st.oversize += 1
            return
        try:
            body = cobs.decode(block)
        except cobs.DecodeError:
            st.cobs_errors += 1
            return
        if len(body) < TRAILER.size + 1:
            st.short += 1
            return
        # CRC-32 over data followed by its own CRC (little-endian) is a constant, and equals
        # it only if that CRC is right: no slice, no unpack.
        if zlib.crc32(body) != CRC_RESIDUE:
            st.crc_errors += 1
            return
        seq = _SEQ.unpack_from(body, len(body) - TRAILER.size)[0]
        try:
            msg = parse_payload(body[:-TRAILER.size])
        except Exception:  # SchemaError, or a validation bug: either way the frame is not used
            st.schema_errors += 1
            return
        st.ok += 1
        last = self._last_seq
        if last is None:
            self._last_seq = seq
        else:
            delta = (seq - last) & (SEQ_MOD - 1)
            if delta == 1:
                self._last_seq = seq
            elif delta == 0 or delta >= SEQ_MOD // 2:
                st.repeats += 1
            else:
                st.seq_gaps += 1
                st.lost += delta - 1
                self._last_seq = seq
        out.append((seq, msg))


def seq_newer(seq: int, than: int | None) -> bool:
    """True when seq comes after `than` in the u32 sequence space (wrap-around aware)."""
    return than is None or 0 < (seq - than) % SEQ_MOD < SEQ_MOD // 2
