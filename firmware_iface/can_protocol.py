"""CAN wire format (docs/protocol.md): MIT-mode actuators, foot force sensors and the IMU.

Pure packing functions; python-can is not imported here. One actuator node per joint speaks
the widely used MIT mini-cheetah protocol:

- command, host → node (arbitration id = node id), 8 bytes, big-endian bit fields:
  position 16 bit | velocity 12 | kp 12 | kd 12 | feed-forward torque 12, each an unsigned
  fixed-point value spanning a configured [min, max];
- reply, node → host (arbitration id = host id), 6 bytes: node id | position 16 | velocity 12 |
  torque 12;
- special frames FF FF FF FF FF FF FF FC / FD / FE: enter motor mode, exit motor mode, set zero.

Sensors stream on their own ids: foot k sends fx, fy, fz as int16 (0.01 N) plus a contact byte
and a rolling counter; the IMU sends its quaternion (int16 / 32767) on imu_id, gyro (int16,
0.001 rad/s) on imu_id + 1 and acceleration (int16, 0.01 m/s²) on imu_id + 2.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from firmware_iface.messages import N_JOINTS, N_LEGS

ENTER_MOTOR_MODE = bytes([0xFF] * 7 + [0xFC])
EXIT_MOTOR_MODE = bytes([0xFF] * 7 + [0xFD])
SET_ZERO = bytes([0xFF] * 7 + [0xFE])
SPECIAL = (ENTER_MOTOR_MODE, EXIT_MOTOR_MODE, SET_ZERO)

FOOT_FORCE_N = 0.01
GYRO_RADS = 0.001
ACCEL_MS2 = 0.01
QUAT_SCALE = 32767.0
_I16x3 = struct.Struct("<hhh")
_FOOT = struct.Struct("<hhhBB")
_QUAT = struct.Struct("<hhhh")


class CanFrameError(ValueError):
    """A CAN payload has the wrong length or content for its id."""


@dataclass(frozen=True)
class MitRanges:
    """Fixed-point spans of the actuator firmware; they must match the nodes' own constants."""

    p_max_rad: float = 12.5
    v_max_rads: float = 20.0
    kp_max: float = 50.0
    kd_max: float = 2.0
    t_max_nm: float = 2.0

    @property
    def spans(self):
        return ((-self.p_max_rad, self.p_max_rad), (-self.v_max_rads, self.v_max_rads),
                (0.0, self.kp_max), (0.0, self.kd_max), (-self.t_max_nm, self.t_max_nm))


@dataclass(frozen=True)
class CanIds:
    host_id: int = 0
    joint_ids: tuple = tuple(range(1, N_JOINTS + 1))
    foot_ids: tuple = (0x21, 0x22, 0x23, 0x24)
    imu_id: int = 0x30

    def check(self) -> None:
        ids = [self.host_id, *self.joint_ids, *self.foot_ids, self.imu_id, self.imu_id + 1,
               self.imu_id + 2]
        if len(self.joint_ids) != N_JOINTS or len(self.foot_ids) != N_LEGS:
            raise ValueError(f"CAN ids: need {N_JOINTS} joint ids and {N_LEGS} foot ids")
        if any(not 0 <= i < 0x800 for i in ids):
            raise ValueError("CAN ids: every id must be an 11-bit standard id (0 .. 0x7FF)")
        if len(set(ids)) != len(ids):
            raise ValueError(f"CAN ids: ids must be distinct (imu uses imu_id .. imu_id + 2): {ids}")
        if any(not 0 <= i <= 0xFF for i in self.joint_ids):
            raise ValueError("CAN ids: joint node ids must fit the reply's one-byte id field")


def float_to_uint(x: float, lo: float, hi: float, bits: int) -> int:
    """Clamp to [lo, hi] and round to the nearest of 2**bits levels."""
    top = (1 << bits) - 1
    x = min(max(float(x), lo), hi)
    return int(round((x - lo) * top / (hi - lo)))


def uint_to_float(u: int, lo: float, hi: float, bits: int) -> float:
    return u * (hi - lo) / ((1 << bits) - 1) + lo


def pack_command(p: float, v: float, kp: float, kd: float, t: float, r: MitRanges) -> bytes:
    (plo, phi), (vlo, vhi), (klo, khi), (dlo, dhi), (tlo, thi) = r.spans
    pi = float_to_uint(p, plo, phi, 16)
    vi = float_to_uint(v, vlo, vhi, 12)
    ki = float_to_uint(kp, klo, khi, 12)
    di = float_to_uint(kd, dlo, dhi, 12)
    ti = float_to_uint(t, tlo, thi, 12)
    data = bytes([pi >> 8, pi & 0xFF, vi >> 4, ((vi & 0xF) << 4) | (ki >> 8), ki & 0xFF,
                  di >> 4, ((di & 0xF) << 4) | (ti >> 8), ti & 0xFF])
    if data[:7] == b"\xff" * 7 and data[7] >= 0xFC:
        # Full-scale p, v, kp, kd and near-full torque would read as a mode frame; one torque
        # step lower keeps it a command.
        data = data[:7] + b"\xfb"
    return data


def unpack_command(data: bytes, r: MitRanges) -> tuple[float, float, float, float, float]:
    if len(data) != 8:
        raise CanFrameError(f"command must be 8 bytes, got {len(data)}")
    pi = data[0] << 8 | data[1]
    vi = data[2] << 4 | data[3] >> 4
    ki = (data[3] & 0xF) << 8 | data[4]
    di = data[5] << 4 | data[6] >> 4
    ti = (data[6] & 0xF) << 8 | data[7]
    (plo, phi), (vlo, vhi), (klo, khi), (dlo, dhi), (tlo, thi) = r.spans
    return (uint_to_float(pi, plo, phi, 16), uint_to_float(vi, vlo, vhi, 12),
            uint_to_float(ki, klo, khi, 12), uint_to_float(di, dlo, dhi, 12),
            uint_to_float(ti, tlo, thi, 12))


def pack_reply(node_id: int, p: float, v: float, t: float, r: MitRanges) -> bytes:
    (plo, phi), (vlo, vhi), _, _, (tlo, thi) = r.spans
    pi = float_to_uint(p, plo, phi, 16)
    vi = float_to_uint(v, vlo, vhi, 12)
    ti = float_to_uint(t, tlo, thi, 12)
    return bytes([node_id & 0xFF, pi >> 8, pi & 0xFF, vi >> 4, ((vi & 0xF) << 4) | (ti >> 8),
                  ti & 0xFF])


def unpack_reply(data: bytes, r: MitRanges) -> tuple[int, float, float, float]:
    if len(data) != 6:
        raise CanFrameError(f"reply must be 6 bytes, got {len(data)}")
    pi = data[1] << 8 | data[2]
    vi = data[3] << 4 | data[4] >> 4
    ti = (data[4] & 0xF) << 8 | data[5]
    (plo, phi), (vlo, vhi), _, _, (tlo, thi) = r.spans
    return (data[0], uint_to_float(pi, plo, phi, 16), uint_to_float(vi, vlo, vhi, 12),
            uint_to_float(ti, tlo, thi, 12))


def _i16(x: float, scale: float) -> int:
    return max(-32767, min(32767, int(round(float(x) / scale))))


def pack_foot(force_n, contact: bool, counter: int) -> bytes:
    return _FOOT.pack(*(_i16(f, FOOT_FORCE_N) for f in force_n), 1 if contact else 0,
                      counter & 0xFF)


def unpack_foot(data: bytes) -> tuple[np.ndarray, bool, int]:
    if len(data) != _FOOT.size:
        raise CanFrameError(f"foot frame must be {_FOOT.size} bytes, got {len(data)}")
    fx, fy, fz, contact, counter = _FOOT.unpack(data)
    if contact > 1:
        raise CanFrameError(f"foot contact byte must be 0 or 1, got {contact}")
    return np.array([fx, fy, fz]) * FOOT_FORCE_N, bool(contact), counter


def pack_imu(quat_xyzw, gyro, accel) -> tuple[bytes, bytes, bytes]:
    q = _QUAT.pack(*(_i16(c, 1.0 / QUAT_SCALE) for c in quat_xyzw))
    return (q, _I16x3.pack(*(_i16(g, GYRO_RADS) for g in gyro)),
            _I16x3.pack(*(_i16(a, ACCEL_MS2) for a in accel)))


def unpack_quat(data: bytes) -> np.ndarray:
    if len(data) != _QUAT.size:
        raise CanFrameError(f"IMU quaternion frame must be 8 bytes, got {len(data)}")
    q = np.array(_QUAT.unpack(data)) / QUAT_SCALE
    n = float(np.linalg.norm(q))
    if not 0.9 < n < 1.1:
        raise CanFrameError(f"IMU quaternion norm {n:.3f} is not 1")
    return q / n


def unpack_vec3(data: bytes, scale: float) -> np.ndarray:
    if len(data) != _I16x3.size:
        raise CanFrameError(f"IMU vector frame must be 6 bytes, got {len(data)}")
    return np.array(_I16x3.unpack(data)) * scale
