"""The `cobs` package as the wire protocol uses it: canonical COBS without the 0x00 delimiter
(a block of 254 non-zero bytes is coded 0xFF, the last block gets no empty code), checked
against the textbook byte loop below on the kinds of blocks frames hold."""
import random

import pytest
from cobs import cobs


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


def reference_decode(block: bytes) -> bytes | None:
    """Inverse of reference_encode, one byte at a time; None for an invalid block."""
    out = bytearray()
    p = 0
    while p < len(block):
        code = block[p]
        if code == 0:
            return None
        p += 1
        for _ in range(code - 1):
            if p >= len(block) or block[p] == 0:
                return None
            out.append(block[p])
            p += 1
        if code != 0xFF and p < len(block):
            out.append(0)
    return bytes(out)


def _decode_or_none(block: bytes) -> bytes | None:
    try:
        return cobs.decode(block)
    except cobs.DecodeError:
        return None


@pytest.mark.parametrize("data, encoded", [
    (b"", b"\x01"),
    (b"\x00", b"\x01\x01"),
    (b"\x00\x00", b"\x01\x01\x01"),
    (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
    (b"\x11\x22\x33\x44", b"\x05\x11\x22\x33\x44"),
    (b"\x11\x00\x00\x00", b"\x02\x11\x01\x01\x01"),
    (bytes(range(1, 255)), b"\xff" + bytes(range(1, 255))),
    (bytes(range(0, 255)), b"\x01\xff" + bytes(range(1, 255))),
    (bytes(range(1, 256)), b"\xff" + bytes(range(1, 255)) + b"\x02\xff"),
])
def test_reference_vectors(data, encoded):
    assert reference_encode(data) == encoded
    assert cobs.encode(data) == encoded
    assert cobs.decode(encoded) == data


def _inputs(rng: random.Random):
    """Random blocks of the kinds frames hold: sparse and dense zeros, runs of zeros (a limp
    command), and non-zero runs at and around the 254-byte block limit."""
    for n in list(range(0, 40)) + list(range(40, 600, 13)) + [252, 253, 254, 255, 256, 508, 509]:
        for p0 in (0.0, 0.01, 0.1, 0.5, 0.9, 1.0):
            yield bytes(0 if rng.random() < p0 else rng.randint(1, 255) for _ in range(n))
    for run in (253, 254, 255, 508, 509):
        nz = bytes(rng.randint(1, 255) for _ in range(run))
        for pre, post in ((b"", b""), (b"\x00", b""), (b"", b"\x00"), (b"\x00\x00", b"\x01\x00"),
                          (bytes(60), b""), (b"", bytes(60))):
            yield pre + nz + post
    yield bytes(3000)
    yield b"\x07" * 3000 + bytes(1500) + b"\x07"
    for _ in range(300):       # runs of 0x00 and of 0x01 (code 1 in COBS, or just data)
        chunks = []
        for _ in range(rng.randint(1, 8)):
            k = rng.choice((1, 2, 5, 23, 24, 25, 60, 300))
            chunks.append(rng.choice((bytes(k), b"\x01" * k,
                                      bytes(rng.randint(1, 255) for _ in range(k)))))
        yield b"".join(chunks)


def test_package_agrees_with_the_reference_byte_loop_and_its_size_bound():
    rng = random.Random(5)
    n_blocks = n_bad = 0
    for data in _inputs(rng):
        enc = cobs.encode(data)
        assert enc == reference_encode(data), data.hex()
        assert 0 not in enc and len(enc) <= cobs.max_encoded_length(len(data))
        assert cobs.decode(enc) == data
        n_blocks += 1
        # Corrupted blocks: the same verdict, and the same bytes when both accept.
        for _ in range(3):
            bad = bytearray(enc)
            bad[rng.randrange(len(bad))] = rng.randrange(256)
            if rng.random() < 0.3:
                del bad[rng.randrange(1, len(bad) + 1):]
            ref = reference_decode(bytes(bad))
            assert _decode_or_none(bytes(bad)) == ref, bytes(bad).hex()
            n_bad += ref is None
    assert n_blocks > 800 and n_bad > 300


@pytest.mark.parametrize("bad", [b"\x00", b"\x05\x11", b"\x02\x11\x00", b"\xff\x01"])
def test_invalid_blocks_raise(bad):
    with pytest.raises(cobs.DecodeError):
        cobs.decode(bad)
