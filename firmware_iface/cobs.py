"""Consistent Overhead Byte Stuffing (Cheshire & Baker 1999): removes every 0x00 from a block so
that 0x00 can delimit frames on a byte stream.

Canonical COBS: a block of 254 non-zero bytes is coded 0xFF and carries no implied zero; the
final block never gets a trailing empty code. `encode` and `decode` are pure and do their per-byte
work in C (bytes.split/join, bytearray, numpy); Python only loops once per zero byte, or not at
all for long zero runs, which keeps a 12-joint frame at one to two microseconds each way.
`reference_encode` / `reference_decode` are the textbook byte loops, kept as the definition the
fast ones are tested against and as the benchmark's baseline.
"""
from __future__ import annotations

import re

import numpy as np

_CODE = [bytes([n + 1]) for n in range(254)]     # code byte of a block of n data bytes
_U8 = np.dtype(np.uint8)      # a dtype object: numpy resolves a type or string on every call
_ONES = re.compile(b"\x01+")
_ZEROS = memoryview(bytes(1024))
# Measured crossovers: the encoder's join costs ~55 ns per zero byte and its numpy path ~2.5 µs
# flat; the decoder's walk costs ~35 ns per code and skipping a run of code 1 ~0.8 µs.
_NUMPY_ABOVE_ZEROS = 40
_LONG_ONES = b"\x01" * 24


class CobsError(ValueError):
    """The block is not valid COBS (a zero byte, or a code that runs past the end)."""


def encode(data: bytes) -> bytes:
    data = bytes(data)
    if data.count(0) > _NUMPY_ABOVE_ZEROS:
        out = _encode_numpy(data)
        if out is not None:
            return out
    segments = data.split(b"\x00")
    # One code byte in front of every zero-free segment, joined in C.
    parts: list = [None] * (2 * len(segments))
    try:
        parts[0::2] = [_CODE[len(s)] for s in segments]
    except IndexError:          # a run of >= 254 non-zero bytes, which needs 0xFF blocks
        return _encode_long_runs(segments)
    parts[1::2] = segments
    return b"".join(parts)


def _encode_long_runs(segments: list) -> bytes:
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
    """Zero-heavy data (a limp command is three quarters zeros): with a zero put in front and one
    behind, each zero becomes the distance to the next one, in a fixed number of numpy calls.
    None when a run of >= 254 non-zero bytes needs 0xFF codes."""
    a = np.frombuffer(b"\x00" + data + b"\x00", dtype=_U8)
    zeros = (a == 0).nonzero()[0]
    if len(data) >= 254 and (zeros[1:] - zeros[:-1]).max() >= 255:
        return None
    # uint8 arithmetic wraps modulo 256, which is exact for the codes 1..254 that remain.
    z8 = zeros.astype(_U8)
    out = a[:-1].copy()
    out[zeros[:-1]] = z8[1:] - z8[:-1]
    return out.tobytes()


def decode(block: bytes) -> bytes:
    """Inverse of `encode` for one frame without its 0x00 delimiter. Raises CobsError."""
    m = len(block)
    if m == 0:
        raise CobsError("empty block")
    if 0 in block:
        raise CobsError("zero byte inside a COBS block")
    # A 0xFF code needs 254 data bytes after it, so a block of <= 254 bytes (or one without a
    # 0xFF byte) has none: every code implies a zero, i.e. each code position becomes 0x00 and
    # the first one is dropped. Python steps once per code.
    if m > 254 and 0xFF in block:
        return _decode_with_ff(block, m)
    out = bytearray(block)
    p = block[0]
    s = block.find(_LONG_ONES)
    if s < 0:
        while p < m:
            out[p] = 0
            p += block[p]
    else:
        # A long run of code 1 is a long run of zeros in the data (an all-zero vector): once
        # the walk lands in one, the rest of it is cleared in one slice.
        zeros = _ZEROS if m <= len(_ZEROS) else memoryview(bytes(m))
        e = _ONES.match(block, s).end()
        while p < m:
            if p >= s:
                if p < e:
                    out[p:e] = zeros[:e - p]
                    p = e
                s = block.find(_LONG_ONES, e)
                if s < 0:
                    s = m
                else:
                    e = _ONES.match(block, s).end()
                continue
            out[p] = 0
            p += block[p]
    if p != m:
        raise CobsError("last code runs past the end of the block")
    del out[0]
    return bytes(out)


def _decode_with_ff(block: bytes, m: int) -> bytes:
    """The general case: after a 0xFF block the next code byte is dropped, not made a zero."""
    out = bytearray(block)
    dropped = []
    p = 0
    while True:
        c = block[p]
        q = p + c
        if q >= m:
            break
        if c == 0xFF:
            dropped.append(q)
        else:
            out[q] = 0
        p = q
    if q != m:
        raise CobsError("last code runs past the end of the block")
    for q in reversed(dropped):
        del out[q]
    del out[0]
    return bytes(out)


def max_encoded_len(n: int) -> int:
    """Worst-case COBS size of n bytes (one code per 254 bytes, plus the first)."""
    return n + n // 254 + 1


def reference_encode(data: bytes) -> bytes:
    """Canonical COBS one byte at a time, as a microcontroller would write it."""
    out = bytearray([0])
    code_at, code = 0, 1
    for i, b in enumerate(data):
        if b:
            out.append(b)
            code += 1
        if not b or code == 0xFF:
            out[code_at] = code
            code = 1
            if b and i == len(data) - 1:
                return bytes(out)     # a full block ended the data: no trailing empty block
            code_at = len(out)
            out.append(0)
    out[code_at] = code
    return bytes(out)


def reference_decode(block: bytes) -> bytes:
    """Inverse of reference_encode, one byte at a time. Raises CobsError."""
    if not block:
        raise CobsError("empty block")
    out = bytearray()
    p = 0
    while p < len(block):
        code = block[p]
        if code == 0:
            raise CobsError("zero byte inside a COBS block")
        p += 1
        for _ in range(code - 1):
            if p >= len(block):
                raise CobsError("code runs past the end of the block")
            if block[p] == 0:
                raise CobsError("zero byte inside a COBS block")
            out.append(block[p])
            p += 1
        if code != 0xFF and p < len(block):
            out.append(0)
    return bytes(out)
