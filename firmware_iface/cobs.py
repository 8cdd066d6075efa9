"""Consistent Overhead Byte Stuffing (Cheshire & Baker 1999): removes every 0x00 from a block so
that 0x00 can delimit frames on a byte stream.

Canonical COBS: a block of 254 non-zero bytes is coded 0xFF and carries no implied zero; the
final block never gets a trailing empty code. Both functions are pure and loop once per zero
byte (not per byte), which is what keeps a 12-joint frame in the microseconds in Python.
"""
from __future__ import annotations

import re

import numpy as np

_CODE = [bytes([n + 1]) for n in range(254)]     # code byte of a block of n data bytes
_NOT_ONE = re.compile(b"[^\x01]")
_NUMPY_ABOVE_ZEROS = 48      # measured crossover of the split loop and the numpy path


class CobsError(ValueError):
    """The block is not valid COBS (a zero byte, or a code that runs past the end)."""


def encode(data: bytes) -> bytes:
    data = bytes(data)
    if data.count(0) > _NUMPY_ABOVE_ZEROS:
        out = _encode_numpy(data)
        if out is not None:
            return out
    segments = data.split(b"\x00")
    lengths = list(map(len, segments))
    if max(lengths) < 254:
        # Common case, iterated in C: one code byte in front of every zero-free segment.
        parts: list = [None] * (2 * len(segments))
        parts[0::2] = map(_CODE.__getitem__, lengths)
        parts[1::2] = segments
        return b"".join(parts)
    out = bytearray()
    last = len(segments) - 1
    for i, seg in enumerate(segments):
        # A run of >= 254 non-zero bytes: 0xFF blocks carry no zero after them.
        start = 0
        while len(seg) - start >= 254:
            out.append(0xFF)
            out += seg[start:start + 254]
            start += 254
        rest = seg[start:]
        if rest or start == 0 or i != last:
            out += _CODE[len(rest)]
            out += rest
    return bytes(out)


def _encode_numpy(data: bytes) -> bytes | None:
    """Zero-heavy data (a limp command is half zeros): each zero becomes the distance to the
    next zero, in fixed numpy time. None when a run of >= 254 non-zero bytes needs 0xFF codes."""
    a = np.frombuffer(data, dtype=np.uint8)
    pos = np.flatnonzero(a == 0)
    marks = np.empty(pos.size + 2, dtype=np.int64)
    marks[0] = -1
    marks[1:-1] = pos
    marks[-1] = a.size
    codes = np.diff(marks)
    if codes.max() >= 255:
        return None
    out = np.empty(a.size + 1, dtype=np.uint8)
    out[1:] = a
    out[marks[:-1] + 1] = codes
    return out.tobytes()


def decode(block: bytes) -> bytes:
    """Inverse of `encode` for one frame without its 0x00 delimiter. Raises CobsError."""
    m = len(block)
    if m == 0:
        raise CobsError("empty block")
    if 0 in block:
        raise CobsError("zero byte inside a COBS block")
    if 0xFF not in block:
        # Every code implies one zero except the last; long runs of code 1 (runs of zeros in
        # the data, like an all-zero vector) are skipped in one regex step.
        parts: list = []
        p = 0
        while p < m:
            c = block[p]
            if c == 1 and p + 2 < m and block[p + 1] == 1 and block[p + 2] == 1:
                mo = _NOT_ONE.search(block, p)
                q = mo.start() if mo is not None else m
                parts += [b""] * (q - p)
                p = q
                continue
            parts.append(block[p + 1:p + c])
            p += c
        if p != m:
            raise CobsError("last code runs past the end of the block")
        return b"\x00".join(parts)
    out = bytearray()
    p = 0
    while p < m:
        c = block[p]
        end = p + c
        if end > m:
            raise CobsError("code runs past the end of the block")
        out += block[p + 1:end]
        p = end
        if c != 0xFF and p < m:
            out.append(0)
    return bytes(out)


def max_encoded_len(n: int) -> int:
    """Worst-case COBS size of n bytes (one code per 254 bytes, plus the first)."""
    return n + n // 254 + 1
