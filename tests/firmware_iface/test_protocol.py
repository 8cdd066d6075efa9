"""Wire protocol: golden bytes for every message type, round trips, strict decoding, and a
decoder that never raises and never accepts a corrupted frame (10⁵ mutated frames)."""
import random
import struct
import zlib

import msgpack
import numpy as np
import pytest
from cobs import cobs

from firmware_iface import protocol as P
from firmware_iface.messages import Fault, JointCommand, RobotState
from runtime.lab.benches.protocol import mutate


def golden_messages():
    q = np.arange(12) * 0.125 - 0.75
    cmd = JointCommand(q=q, qd=np.full(12, 0.5), kp=np.tile([7.5, 7.5, 6.75], 4),
                       kd=np.full(12, 0.25), tau_ff=np.full(12, -0.125))
    st = RobotState(t_s=12.345678, q=q, qd=np.full(12, -0.25), tau=np.full(12, 0.0625),
                    foot_contact=np.array([True, False, True, True]),
                    foot_force=np.tile([0.5, -0.5, 6.5], (4, 1)),
                    imu_quat_xyzw=np.array([0.0, 0.0, 0.0, 1.0]),
                    imu_gyro=np.array([0.01, -0.02, 0.03]), imu_accel=np.array([0.0, 0.0, 9.81]),
                    faults=Fault.DISARMED | Fault.WATCHDOG)
    return {"hello_host": (P.Hello(role="host", info="rockstep"), 0),
            "hello_hub": (P.Hello(role="hub", watchdog_ms=100, info="hub"), 0),
            "ping": (P.Ping(0x12345678), 7), "pong": (P.Pong(0x12345678), 9),
            "arm": (P.Arm(), 1), "disarm": (P.Disarm(), 2),
            "fault": (P.FaultReport(Fault.WATCHDOG | Fault.DISARMED, "watchdog"), 0xFFFFFFFF),
            "joint_command": (cmd, 258), "robot_state": (st, 65536)}


# Frames as a firmware author can check them byte for byte (docs/protocol.md explains them).
GOLDEN = {
    "hello_host": "0a960101a4686f73740c0aa8726f636b737465700101010543aa341500",
    "hello_hub": "0e960101a36875620c64a3687562010101050256773900",
    "ping": "099202ce1234567807010105d43e1c7200",
    "pong": "099203ce1234567809010105d922017d00",
    "arm": "04910401010105e0a5c42a00",
    "disarm": "04910502010105be23110500",
    "fault": "15933042a87761746368646f67ffffffff065ff67100",
    "joint_command": (
        "059210c4f0010340bf010320bf010102bf0103c0be010380be010102be010101010101023e0103803e0103c03e"
        "0101023f0103203f0101023f0101023f0101023f0101023f0101023f0101023f0101023f0101023f0101023f01"
        "01023f0101023f0101023f0103f0400103f0400103d8400103f0400103f0400103d8400103f0400103f0400103"
        "d8400103f0400103f0400103d8400103803e0103803e0103803e0103803e0103803e0103803e0103803e010380"
        "3e0103803e0103803e0103803e0103803e010102be010102be010102be010102be010102be010102be010102be"
        "010102be010102be010102be010102be010104be02010105e82a434a00"),
    "robot_state": (
        "049520ce06bc614ec4e8010340bf010320bf010102bf0103c0be010380be010102be010101010101023e010380"
        "3e0103c03e0101023f0103203f010380be010380be010380be010380be010380be010380be010380be010380be"
        "010380be010380be010380be010380be0103803d0103803d0103803d0103803d0103803d0103803d0103803d01"
        "03803d0103803d0103803d0103803d0103803d0101023f010102bf0103d0400101023f010102bf0103d0400101"
        "023f010102bf0103d0400101023f010102bf0103d040010101010101010101010101010f803f0ad7233c0ad7a3"
        "bc8fc2f53c0101010101010107c3f51c410d4201020105c93bcc6200"),
}


def same(a, b) -> bool:
    """Messages equal field by field (arrays compared exactly)."""
    if type(a) is not type(b):
        return False
    if isinstance(a, (JointCommand, RobotState)):
        for k, v in vars(a).items():
            w = getattr(b, k)
            if isinstance(v, np.ndarray):
                if not np.array_equal(v, w):
                    return False
            elif v != w:
                return False
        return True
    return a == b


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_golden_bytes(name):
    msg, seq = golden_messages()[name]
    frame = P.encode(msg, seq)
    assert frame.hex() == GOLDEN[name]
    (got_seq, got), = P.FrameDecoder().feed(bytes.fromhex(GOLDEN[name]))
    assert got_seq == seq
    if isinstance(msg, (JointCommand, RobotState)):
        # float32 on the wire: decoded arrays equal the float32 values, and re-encode identically
        assert P.encode(got, seq) == frame
        for k, v in vars(msg).items():
            if isinstance(v, np.ndarray):
                assert np.array_equal(getattr(got, k), v.astype(np.float32).astype(v.dtype)), k
        if isinstance(msg, RobotState):
            assert got.faults == msg.faults and got.t_s == pytest.approx(msg.t_s, abs=1e-6)
    else:
        assert got == msg


def test_golden_frame_structure_by_hand():
    """Arm, seq 1: payload msgpack [4] = 91 04; seq 01 00 00 00; CRC-32 of those six bytes."""
    payload = bytes([0x91, 0x04])
    head = payload + struct.pack("<I", 1)
    body = head + struct.pack("<I", zlib.crc32(head))
    assert P.encode(P.Arm(), 1) == cobs.encode(body) + b"\x00"
    assert zlib.crc32(body) == P.CRC_RESIDUE      # what the decoder checks instead of slicing
    assert msgpack.unpackb(payload) == [P.T_ARM]


def test_round_trip_every_type_and_float32_exactness():
    rng = np.random.default_rng(0)
    cmd = JointCommand(q=rng.uniform(-1, 1, 12), qd=rng.uniform(-5, 5, 12),
                       kp=rng.uniform(0, 10, 12), kd=rng.uniform(0, 1, 12),
                       tau_ff=rng.uniform(-0.7, 0.7, 12))
    dec = P.FrameDecoder()
    (_, got), = dec.feed(P.encode(cmd, 5))
    for k in ("q", "qd", "kp", "kd", "tau_ff"):
        assert np.array_equal(getattr(got, k), getattr(cmd, k).astype(np.float32))
    for msg, _ in golden_messages().values():
        (_, back), = P.FrameDecoder().feed(P.encode(msg, 1))
        assert type(back) is type(msg)


def test_joint_command_without_msgpack_matches_msgpack():
    """The decoder reads the canonical JointCommand payload directly; other msgpack spellings of
    the same array (bin 16 header, type id as uint8) decode to the same message, and the
    encoder's bytes are what msgpack packs."""
    cmd, _ = golden_messages()["joint_command"]
    payload = P.encode_payload(cmd)
    block = msgpack.unpackb(payload)[1]
    assert payload == msgpack.packb([P.T_JOINT_COMMAND, block], use_bin_type=True)
    fast = P.parse_payload(payload)
    for other in (b"\x92\x10\xc5\x00\xf0" + block, b"\x92\xcc\x10\xc4\xf0" + block):
        assert same(P.parse_payload(other), fast)
    with pytest.raises(P.SchemaError):
        P.parse_payload(payload[:-4] + np.float32(np.nan).tobytes())


def test_encode_takes_any_array_like_and_names_a_wrong_size():
    """Lists, float32, int and column arrays encode as the float64 vectors do (the slow path);
    a vector of the wrong size, 2-D or a scalar is refused by name."""
    cmd, _ = golden_messages()["joint_command"]
    frame = P.encode(cmd, 3)
    for convert in (list, lambda v: v.astype(np.float32), lambda v: v.reshape(12, 1)):
        assert P.encode(JointCommand(**{k: convert(v) for k, v in vars(cmd).items()}), 3) == frame
    assert P.encode(JointCommand(kp=np.arange(12)), 0) == \
        P.encode(JointCommand(kp=np.arange(12.0)), 0)
    for bad in (np.zeros(11), np.zeros((12, 2)), 0.5):
        with pytest.raises(P.ProtocolError, match="tau_ff"):
            P.encode(JointCommand(tau_ff=bad), 0)


@pytest.mark.parametrize("field, value", [
    ("q", np.nan), ("qd", np.inf), ("kp", -1.0), ("kd", 1e3), ("tau_ff", 1e6), ("q", 7.0)])
def test_encode_refuses_what_the_decoder_would_refuse(field, value):
    cmd, _ = golden_messages()["joint_command"]
    getattr(cmd, field)[3] = value
    with pytest.raises(P.ProtocolError, match=field):
        P.encode(cmd, 0)


def _pack_frame(obj) -> bytes:
    return P.frame(msgpack.packb(obj, use_bin_type=True), 0)


f32 = lambda *v: np.array(v, "<f4").tobytes()  # noqa: E731
GOOD_BLOCK = f32(*[0.1] * 60)


@pytest.mark.parametrize("obj", [
    [P.T_JOINT_COMMAND, GOOD_BLOCK, GOOD_BLOCK],                               # arity
    [P.T_JOINT_COMMAND, GOOD_BLOCK[:-4]],                                      # short bin
    [P.T_JOINT_COMMAND, f32(*[np.nan] + [0.1] * 59)],                          # q not finite
    [P.T_JOINT_COMMAND, f32(*[0.1] * 24 + [-1.0] + [0.1] * 35)],               # kp < 0
    [P.T_JOINT_COMMAND, f32(*[0.1] * 59 + [np.inf])],                          # tau_ff inf
    [P.T_JOINT_COMMAND, [0.5] * 12],                                           # list, not bin
    [P.T_JOINT_COMMAND, "x" * 240],                                            # str, not bin
    [0x7F],                                                                    # unknown type
    {"type": 1},                                                               # not an array
    [P.T_PING, -1], [P.T_PING, 1 << 32], [P.T_PING, 1.5], [P.T_PING, True],
    [P.T_HELLO, 1, "robot", 12, 0, ""],                                        # bad role
    [P.T_HELLO, 1, "hub", 12, 0, "x" * 201],                                   # long text
    [P.T_FAULT, 1 << 20, "unknown bit"],
    "just a string",
])
def test_schema_errors_are_counted_not_raised(obj):
    dec = P.FrameDecoder()
    assert dec.feed(_pack_frame(obj)) == []
    assert dec.stats.schema_errors == 1 and dec.stats.frames == 1


def test_state_with_non_unit_quaternion_is_refused():
    st = golden_messages()["robot_state"][0]
    st.imu_quat_xyzw = np.array([0.0, 0.0, 0.0, 0.5])
    with pytest.raises(P.ProtocolError):
        P.encode(st, 0)
    payload = msgpack.unpackb(P.encode_payload(golden_messages()["robot_state"][0]))
    block = bytearray(payload[2])
    block[4 * 48:4 * 52] = f32(0, 0, 0, 0.5)          # the quaternion inside the vector block
    payload[2] = bytes(block)
    dec = P.FrameDecoder()
    assert dec.feed(_pack_frame(payload)) == [] and dec.stats.schema_errors == 1


def test_resync_after_garbage_split_chunks_and_oversize():
    frames = [P.encode(P.Ping(i), i) for i in range(6)]
    stream = (b"\x13\x37garbage" + frames[0] + b"\x00\x00" + frames[1] + bytes([7] * 2000)
              + b"\x00" + frames[2] + frames[3][:5] + b"\x00" + frames[4] + frames[5])
    dec = P.FrameDecoder()
    got = []
    rng = random.Random(0)
    i = 0
    while i < len(stream):           # arbitrary chunking must not matter
        n = rng.randint(1, 40)
        got += dec.feed(stream[i:i + n])
        i += n
    assert [s for s, _ in got] == [1, 2, 4, 5]     # 0 merged with garbage, 3 truncated
    st = dec.stats
    assert st.oversize == 1 and st.ok == 4
    assert st.frames == st.ok + st.rejected
    assert st.seq_gaps == 1 and st.lost == 1         # 3 missing between 2 and 4


def test_sequence_gaps_repeats_and_wraparound():
    dec = P.FrameDecoder()
    seqs = [P.SEQ_MOD - 2, P.SEQ_MOD - 1, 0, 0, 3, 1, 4]
    for s in seqs:
        dec.feed(P.encode(P.Ping(1), s))
    st = dec.stats
    assert st.ok == 7 and st.repeats == 2 and st.seq_gaps == 1 and st.lost == 2
    assert P.seq_newer(0, P.SEQ_MOD - 1) and not P.seq_newer(5, 5) and P.seq_newer(3, None)


def test_1e5_mutated_frames_never_raise_never_accept_wrong_content():
    rng = random.Random(7)
    nprng = np.random.default_rng(7)
    pool = {}
    for seq in range(1, 257):
        kind = seq % 4
        if kind == 0:
            msg = JointCommand(q=nprng.uniform(-1, 1, 12), qd=nprng.uniform(-1, 1, 12),
                               kp=np.full(12, 7.5), kd=np.full(12, 0.32),
                               tau_ff=nprng.uniform(-0.3, 0.3, 12))
        elif kind == 1:
            msg = RobotState(t_s=seq * 0.002, q=nprng.uniform(-1, 1, 12),
                             foot_contact=nprng.uniform(size=4) > 0.5)
        elif kind == 2:
            msg = P.Ping(rng.randrange(1 << 32))
        else:
            msg = P.FaultReport(Fault.WATCHDOG, f"fault {seq}")
        pool[seq] = P.encode(msg, seq)
    sentinel = P.encode(P.Pong(42), 0)
    dec = P.FrameDecoder()
    accepted = sentinels = 0
    n_mutated = 100_000
    frames = list(pool.items())
    batch = 100
    for start in range(0, n_mutated, batch):
        chunk = b"".join(mutate(frames[rng.randrange(len(frames))][1], rng) for _ in range(batch))
        # The stream goes on after line noise: a delimiter and a good frame must always come through.
        for seq, msg in dec.feed(chunk) + dec.feed(b"\x00" + sentinel):
            if seq == 0:
                assert msg == P.Pong(42)
                sentinels += 1
                continue
            assert P.encode(msg, seq) == pool[seq], "a corrupted frame was accepted"
            accepted += 1
    st = dec.stats
    assert sentinels == n_mutated // batch
    assert st.ok == accepted + sentinels
    assert st.frames == st.ok + st.rejected
    # A mutation that removes a delimiter merges frames, so fewer frames than mutations are seen.
    assert st.rejected > 0.6 * n_mutated
    assert accepted < 0.001 * n_mutated     # only mutations that left a frame intact
    assert st.crc_errors > 0 and st.cobs_errors > 0 and st.short > 0


def test_frame_size_limit_is_the_worst_case_cobs_of_the_largest_body_and_the_doc_says_so():
    import re
    from pathlib import Path

    worst = bytes(range(1, 256)) * 3                   # no zero byte: the most code bytes
    assert len(cobs.encode(worst[:P.MAX_BODY])) == P.MAX_FRAME == 523
    text = (Path(__file__).resolve().parents[2] / "docs" / "protocol.md").read_text()
    limit, = re.findall(r"encoded length exceeds (\d+) bytes", text)
    assert int(limit) == P.MAX_FRAME
    dec = P.FrameDecoder()
    dec.feed(b"\x01" * P.MAX_FRAME + b"\x00" + b"\x01" * (P.MAX_FRAME + 1) + b"\x00")
    assert dec.stats.frames == 2 and dec.stats.oversize == 1 and dec.stats.crc_errors == 1


def _hostile_stream(rng: random.Random) -> tuple[bytes, int]:
    """Good frames among one-byte frames (the costliest bytes), zero runs, garbage and an
    oversize run; returns the stream and how many good frames it holds."""
    parts, good = [], 0
    for k in range(300):
        kind = rng.randrange(6)
        if kind == 0:
            parts.append(b"\x01\x00" * rng.randint(1, 300))
        elif kind == 1:
            parts.append(b"\x00" * rng.randint(1, 50))
        elif kind == 2:
            parts.append(bytes(rng.randrange(1, 256) for _ in range(rng.randint(1, 40))) + b"\x00")
        elif kind == 3 and k % 50 == 0:
            parts.append(b"\x07" * (P.MAX_FRAME + rng.randint(1, 900)) + b"\x00")
        else:
            parts.append(P.encode(RobotState(t_s=k * 1e-3, q=np.full(12, 0.01 * k)), k))
            good += 1
    return b"".join(parts), good


@pytest.mark.parametrize("seed", [0, 1])
def test_budgeted_decoder_carries_the_rest_over_and_bounds_each_feed(seed):
    rng = random.Random(seed)
    stream, good = _hostile_stream(rng)
    whole = P.FrameDecoder()
    want = whole.feed(stream)
    dec = P.FrameDecoder(max_frames=P.FEED_FRAMES, max_bytes=P.FEED_BYTES)
    got, feeds, at = [], 0, 0
    while at < len(stream) or dec.backlog:
        n = min(dec.room, rng.randint(0, 3000))           # a port read: at most the room left
        chunk, at = stream[at:at + n], at + n
        before_frames, before = dec.stats.frames, dec.pending + len(chunk)
        got += dec.feed(chunk)
        feeds += 1
        assert dec.stats.frames - before_frames <= P.FEED_FRAMES       # frames examined
        assert before - dec.pending <= P.FEED_BYTES                     # bytes consumed
    assert [(s, m.t_s) for s, m in got] == [(s, m.t_s) for s, m in want] and len(got) == good
    a, b = dec.stats.as_dict(), whole.stats.as_dict()
    assert a.pop("budget_stops") > 100 and b.pop("budget_stops") == 0
    assert a == b and dec.stats.short > 5000                        # nothing lost, all counted
    assert feeds >= dec.stats.frames / P.FEED_FRAMES


def test_a_64k_flood_of_one_byte_frames_is_worked_off_a_budget_at_a_time():
    dec = P.FrameDecoder(max_frames=P.FEED_FRAMES, max_bytes=P.FEED_BYTES)
    flood = b"\x01\x00" * 32768
    state = P.encode(RobotState(t_s=1.0), 5)
    assert dec.feed(flood + state) == [] and dec.backlog
    assert dec.stats.frames == P.FEED_FRAMES
    assert dec.pending == len(flood) + len(state) - 2 * P.FEED_FRAMES
    calls, out = 1, []
    while dec.backlog:
        out += dec.feed(b"")
        calls += 1
    assert calls == 32768 // P.FEED_FRAMES + 1 and [s for s, _ in out] == [5]
    assert dec.stats.short == 32768 and dec.stats.ok == 1 and dec.pending == 0
    with pytest.raises(ValueError, match="max_bytes must exceed max_frame"):
        P.FrameDecoder(max_bytes=P.MAX_FRAME)
