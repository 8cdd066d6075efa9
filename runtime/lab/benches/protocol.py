"""`rockstep bench protocol`: wire-protocol speed and robustness, side by side with baselines.

1. encode + decode of a 12-joint JointCommand (stand-up command and an all-zero limp one, the
   COBS worst case), and of a RobotState; target ≤ 15 µs for the command; then the COBS layer
   alone on the same frames: the `cobs` package's C codec next to its pure-Python byte loop;
2. N mutated frames (bit flips, bursts, truncation, garbage, dropped bytes) through one decoder:
   none accepted with wrong content, the counters add up;
3. round trips over a real pty against `rockstep firmware-sim` in its own process: Ping→Pong
   and JointCommand→RobotState, next to a raw byte echo on a pty; target ≤ 1 ms median;
4. the worst-case stream (one-byte frames `01 00`, the most Python work per byte) next to a
   normal one (RobotStates at 1 kHz), CPU time per read: the decoder fed as the old driver fed
   it (64 kB per read, no budget) beside the budgeted one, then SerialDriver.read() itself on a
   pty flooded by a hub thread; target ≤ 0.2 ms per read.
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import random
import select
import subprocess
import sys
import threading
import time
import timeit
import tty

import numpy as np

from cobs import cobs
from cobs.cobs import _cobs_py as cobs_py      # the package's byte-loop fallback, as a baseline

from firmware_iface import protocol as P
from firmware_iface.messages import Fault, JointCommand, RobotState


def register(sub) -> None:
    p = sub.add_parser("protocol", help="wire protocol: codec speed, mutated frames, pty round trip")
    p.add_argument("--frames", type=int, default=1_000_000, help="mutated frames to decode")
    p.add_argument("--pings", type=int, default=2000, help="round trips per pty measurement")
    p.add_argument("--reads", type=int, default=2000, help="reads per worst-case stream case")
    p.add_argument("--only", choices=("codec", "mutated", "pty", "worst"),
                   help="run one part only")
    p.set_defaults(func=run)


def mutate(frame: bytes, rng: random.Random) -> bytes:
    """One random corruption of a frame: bit flips, a burst, truncation, garbage, a lost byte."""
    b = bytearray(frame)
    kind = rng.randrange(5)
    if kind == 0:
        for _ in range(rng.randint(1, 8)):
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
    elif kind == 1:
        n = rng.randint(2, 32)
        at = rng.randrange(len(b))
        b[at:at + n] = bytes(rng.randrange(256) for _ in range(n))
    elif kind == 2:
        del b[rng.randrange(1, len(b)):]
    elif kind == 3:
        at = rng.randrange(len(b))
        b[at:at] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 16)))
    else:
        del b[rng.randrange(len(b))]
    return bytes(b)


def _stand_command() -> JointCommand:
    from control.standup import REST_Q
    rng = np.random.default_rng(0)
    return JointCommand(q=REST_Q + rng.uniform(-0.05, 0.05, 12), qd=rng.uniform(-1, 1, 12),
                        kp=np.tile([7.5, 7.5, 6.7], 4), kd=np.full(12, 0.32),
                        tau_ff=rng.uniform(-0.3, 0.3, 12))


def _median_us(fn, number=2000, repeat=15, timer=time.perf_counter) -> float:
    return float(np.median(timeit.repeat(fn, number=number, repeat=repeat, timer=timer))
                 / number * 1e6)


def _codec_cases() -> list[tuple[str, object]]:
    rng = np.random.default_rng(1)
    state = RobotState(t_s=3.25, q=rng.uniform(-1, 1, 12), qd=rng.uniform(-1, 1, 12),
                       tau=rng.uniform(-0.5, 0.5, 12), foot_contact=np.array([1, 1, 0, 1], bool),
                       foot_force=rng.uniform(-1, 8, (4, 3)),
                       imu_quat_xyzw=np.array([0.01, -0.02, 0.0, 0.9997]),
                       imu_gyro=rng.uniform(-0.1, 0.1, 3), imu_accel=np.array([0.1, 0.0, 9.8]),
                       faults=Fault.NONE)
    # After 2³² µs (72 min) of hub uptime the timestamp needs a uint64: a 255-byte body, past
    # the 254-byte COBS block, where 0xFF codes become possible.
    late = RobotState(**{**vars(state), "t_s": 5000.0})
    return [("JointCommand (stand-up)", _stand_command()),
            ("JointCommand (limp, zeros)", JointCommand.limp(np.zeros(12))),
            ("RobotState", state), ("RobotState (t > 72 min)", late)]


def bench_codec() -> None:
    cases = _codec_cases()
    # CPU time (thread_time) beside wall time: on a shared machine the wall clock also counts
    # the time this process was not scheduled.
    print(f"codec: median of 15 × 2000 calls (load average {os.getloadavg()[0]:.1f})")
    print(f"  {'message':28} {'bytes':>5} {'encode µs':>10} {'decode µs':>10} {'sum µs':>8} "
          f"{'vs 15 µs':>9} {'sum, wall µs':>13}")
    for name, msg in cases:
        frame = P.encode(msg, 1)
        dec = P.FrameDecoder()
        enc_us = _median_us(lambda: P.encode(msg, 1), timer=time.thread_time)
        dec_us = _median_us(lambda: dec.feed(frame), timer=time.thread_time)
        wall = _median_us(lambda: P.encode(msg, 1)) + _median_us(lambda: dec.feed(frame))
        total = enc_us + dec_us
        print(f"  {name:28} {len(frame):5d} {enc_us:10.1f} {dec_us:10.1f} {total:8.1f} "
              f"{total / 15.0:8.2f}x {wall:13.1f}")
    print("COBS alone on those frames: the cobs package in Python vs in C, CPU µs")
    print(f"  {'message':28} {'zeros':>5} {'encode py':>10} {'C':>6} {'ratio':>6} "
          f"{'decode py':>10} {'C':>6} {'ratio':>6}")
    for name, msg in cases:
        block = P.encode(msg, 1)[:-1]
        body = cobs.decode(block)
        assert cobs_py.encode(body) == block and cobs_py.decode(block) == body
        us = [_median_us(fn, number=500, timer=time.thread_time)
              for fn in (lambda: cobs_py.encode(body), lambda: cobs.encode(body),
                         lambda: cobs_py.decode(block), lambda: cobs.decode(block))]
        print(f"  {name:28} {body.count(0):5d} {us[0]:10.1f} {us[1]:6.1f} {us[0] / us[1]:5.1f}x "
              f"{us[2]:10.1f} {us[3]:6.1f} {us[2] / us[3]:5.1f}x")


def bench_mutated(n_frames: int) -> None:
    rng = random.Random(11)
    nprng = np.random.default_rng(11)
    pool = {}
    for seq in range(1, 257):
        if seq % 2:
            msg = JointCommand(q=nprng.uniform(-1, 1, 12), qd=nprng.uniform(-1, 1, 12),
                               kp=np.full(12, 7.5), kd=np.full(12, 0.32),
                               tau_ff=nprng.uniform(-0.3, 0.3, 12))
        else:
            msg = RobotState(t_s=seq * 0.002, q=nprng.uniform(-1, 1, 12))
        pool[seq] = P.encode(msg, seq)
    frames = list(pool.values())
    sentinel = P.encode(P.Pong(1), 0)
    dec = P.FrameDecoder()
    wrong = accepted = sentinels = 0
    batch = 100
    t_mut = t_dec = 0.0
    t_print = time.perf_counter()
    for start in range(0, n_frames, batch):
        t0 = time.perf_counter()
        chunk = b"".join(mutate(frames[rng.randrange(len(frames))], rng) for _ in range(batch))
        t1 = time.perf_counter()
        out = dec.feed(chunk) + dec.feed(b"\x00" + sentinel)
        t_dec += time.perf_counter() - t1
        t_mut += t1 - t0
        for seq, msg in out:
            if seq == 0:
                sentinels += 1
            elif P.encode(msg, seq) == pool.get(seq):
                accepted += 1
            else:
                wrong += 1
        if time.perf_counter() - t_print > 5:
            print(f"  ... {start + batch:,} frames", flush=True)
            t_print = time.perf_counter()
    st = dec.stats
    print(f"mutated frames: {n_frames:,} mutated + {sentinels:,} good sentinels, "
          f"decode {t_dec / (n_frames + sentinels) * 1e6:.1f} µs/frame "
          f"(mutation itself {t_mut / n_frames * 1e6:.1f} µs/frame)")
    print(f"  accepted with WRONG content: {wrong}   accepted intact: {accepted}   "
          f"sentinels through: {sentinels}/{n_frames // batch}")
    print(f"  frames seen {st.frames:,} = ok {st.ok:,} + cobs {st.cobs_errors:,} + short "
          f"{st.short:,} + crc {st.crc_errors:,} + schema {st.schema_errors:,} + oversize "
          f"{st.oversize:,}  -> {'adds up' if st.frames == st.ok + st.rejected else 'MISMATCH'}")


def _echo(master: int, stop) -> None:
    while not stop.is_set():
        r, _, _ = select.select([master], [], [], 0.05)
        if r:
            try:
                os.write(master, os.read(master, 4096))
            except OSError:
                return


def _stats(rtts: list[float]) -> str:
    a = np.array(rtts) * 1e6
    return f"median {np.median(a):7.0f} µs  p90 {np.percentile(a, 90):7.0f}  p99 {np.percentile(a, 99):7.0f}"


def bench_pty(n: int) -> None:
    import serial

    from firmware_iface.errors import DriverTimeout
    from firmware_iface.serial_driver import SerialDriver

    # Baseline: the same pty path with a process that echoes raw bytes.
    master, slave = os.openpty()
    tty.setraw(slave)
    stop = mp.Event()
    echo = mp.Process(target=_echo, args=(master, stop), daemon=True)
    echo.start()
    ser = serial.Serial(os.ttyname(slave), 1_000_000, timeout=0.1)
    frame = P.encode(P.Ping(7), 0)
    raw = []
    for _ in range(n):
        t0 = time.perf_counter()
        ser.write(frame)
        got = b""
        while len(got) < len(frame):
            got += ser.read(len(frame) - len(got))
        raw.append(time.perf_counter() - t0)
        time.sleep(0.0005)
    ser.close()
    stop.set()
    echo.join(2)
    os.close(master)
    os.close(slave)

    emu = subprocess.Popen([sys.executable, "-m", "runtime.cli", "--log-level", "WARNING",
                            "firmware-sim", "--pty"], stdout=subprocess.PIPE, text=True)
    try:
        path = emu.stdout.readline().split()[1]
        d = SerialDriver(path, read_timeout_s=0.1, hello_timeout_s=5.0).open()
        def ping(i):
            try:
                return d.ping(i)
            except DriverTimeout:              # the emulator starved of CPU: a lost Pong
                return None
        pings = [ping(i) for i in range(n)]
        lost = sum(p is None for p in pings)
        d.arm()
        s = d.read()
        cmd = JointCommand(q=np.clip(s.q, d.limits.q_min, d.limits.q_max),
                           kp=np.full(12, 2.0), kd=np.full(12, 0.1))
        cmd_rtt = []
        blocked = 0
        for _ in range(n):
            time.sleep(0.0015)                 # like a 500 Hz loop: leave the idle stream out
            d._pump(0.0)
            d._fresh = False
            t0 = time.perf_counter()
            try:
                d.write(cmd)
                d.read()
            except DriverTimeout:
                # an emulator starved of CPU stops draining the pty: count it, as a loop would
                blocked += 1
                continue
            cmd_rtt.append(time.perf_counter() - t0)
        d.close()
    finally:
        emu.terminate()
        emu.wait(10)
    print(f"pty round trip ({n} each; emulator in its own process, physics running):")
    print(f"  raw byte echo            {_stats(raw)}")
    print(f"  Ping -> Pong             {_stats([p for p in pings if p is not None])}"
          f"  ({lost} lost)")
    print(f"  JointCommand -> State    {_stats(cmd_rtt)}"
          + (f"  ({blocked} timed out: the emulator fell behind)" if blocked else ""))
    print(f"  median Ping/raw ratio {np.median([p for p in pings if p]) / np.median(raw):.1f}x, "
          f"Ping vs 1 ms target {np.median([p for p in pings if p]) / 1e-3:.2f}x")


def _per_read(times: list[float]) -> str:
    a = np.array(times) * 1e6
    return f"{np.median(a):8.1f} {np.percentile(a, 99):8.1f} {a.max():8.1f}"


def bench_worst_decoder(n_reads: int) -> None:
    """The decoder alone, fed as a driver feeds it, per read: CPU µs median, p99, max."""
    states = [P.encode(RobotState(t_s=k * 1e-3, q=np.full(12, 0.3)), k) for k in range(4096)]
    flood = b"\x01\x00" * 32768

    def unbudgeted(reads):
        dec, out = P.FrameDecoder(), []
        for chunk in reads:
            t0 = time.thread_time()
            dec.feed(chunk)
            out.append(time.thread_time() - t0)
        return out

    def budgeted(source, arrivals=None):
        # as SerialDriver._pump: read what arrived, but no more than the decoder can look at
        dec, out, at = P.FrameDecoder(max_frames=P.FEED_FRAMES, max_bytes=P.FEED_BYTES), [], 0
        for k in range(n_reads):
            n = dec.room if arrivals is None else min(dec.room, arrivals[k])
            chunk, at = source[at:at + n], at + n
            t0 = time.thread_time()
            dec.feed(chunk)
            out.append(time.thread_time() - t0)
        assert dec.pending < P.FEED_BYTES
        return out

    normal = [states[2 * k % 4096] + states[(2 * k + 1) % 4096] for k in range(n_reads)]
    worst_reads = max(20, n_reads // 50)      # each one is a whole 64 kB flood
    print(f"worst-case stream, decoder alone: CPU µs per read, median / p99 / max "
          f"(budget {P.FEED_FRAMES} frames, {P.FEED_BYTES} B per read)")
    print(f"  {'stream':40} {'median':>8} {'p99':>8} {'max':>8}")
    print(f"  {'normal: 2 RobotStates per read':40} {_per_read(unbudgeted(normal))}")
    print(f"  {'  budgeted':40} {_per_read(budgeted(b''.join(normal), list(map(len, normal))))}")
    old = unbudgeted([flood] * worst_reads)
    new = budgeted(flood * (1 + n_reads * P.FEED_BYTES // len(flood)))
    print(f"  {'worst: 64 kB of 01 00 per read, whole':40} {_per_read(old)}")
    print(f"  {'  budgeted (the rest carried over)':40} {_per_read(new)}   "
          f"median ratio {np.median(old) / np.median(new):.0f}x")
    backlog = b"".join(states)
    print(f"  {'backlog: 1 MB of RobotStates, budgeted':40} "
          f"{_per_read(budgeted(backlog * (1 + n_reads * P.FEED_BYTES // len(backlog))))}")


class _FloodHub:
    """A hub on a pty in a thread: answers Hello, sends a RobotState every millisecond and,
    when flooding, fills the rest of the line with one-byte frames."""

    def __init__(self):
        self.master, slave = os.openpty()
        tty.setraw(slave)
        self.path = os.ttyname(slave)
        os.close(slave)
        self.flood = False
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        dec, seq, next_state = P.FrameDecoder(), 0, 0.0
        junk = b"\x01\x00" * 2048
        while not self.stop.is_set():
            r, w, _ = select.select([self.master], [self.master] if self.flood else [], [], 0.0005)
            try:
                for _, m in (dec.feed(os.read(self.master, 4096)) if r else []):
                    if isinstance(m, P.Hello):
                        os.write(self.master, P.encode(P.Hello(role="hub", watchdog_ms=100), seq))
                        seq += 1
                now = time.perf_counter()
                if now >= next_state:
                    os.write(self.master, P.encode(RobotState(t_s=seq * 1e-3), seq))
                    seq += 1
                    next_state = now + 1e-3
                elif w:
                    os.write(self.master, junk)
            except OSError:           # the host's end not open yet, or gone
                pass

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2)
        os.close(self.master)


def bench_worst_driver(n_reads: int) -> None:
    from firmware_iface.errors import DriverTimeout
    from firmware_iface.serial_driver import SerialDriver

    hub = _FloodHub()
    print("worst-case stream, SerialDriver.read() on a pty at 500 Hz: CPU µs per read (this "
          "thread, kernel time included), all of read() and its decoding alone")
    print(f"  {'stream':32} {'read() median':>13} {'p99':>7} {'max':>7}   {'decode median':>13} "
          f"{'p99':>7} {'max':>7} {'states':>7} {'timeouts':>8} {'frames/read':>11}")
    try:
        with SerialDriver(hub.path, read_timeout_s=0.002, hello_timeout_s=2.0) as d:
            feed, spent = d.decoder.feed, [0.0]

            def timed_feed(*a):
                t0 = time.thread_time()
                try:
                    return feed(*a)
                finally:
                    spent[0] += time.thread_time() - t0

            d.decoder.feed = timed_feed
            for flood in (False, True):
                hub.flood = flood
                time.sleep(0.1)
                times, decode, got, timeouts = [], [], 0, 0
                f0 = d.decoder.stats.frames
                for _ in range(n_reads):
                    spent[0] = 0.0
                    t0 = time.thread_time()
                    try:
                        d.read()
                        got += 1
                    except DriverTimeout:
                        timeouts += 1
                    times.append(time.thread_time() - t0)
                    decode.append(spent[0])
                    time.sleep(0.002)
                name = "worst: 01 00 between states" if flood else "normal: a RobotState each ms"
                r, c = _per_read(times).split(), _per_read(decode).split()
                print(f"  {name:32} {r[0]:>13} {r[1]:>7} {r[2]:>7}   {c[0]:>13} {c[1]:>7} "
                      f"{c[2]:>7} {got:7d} {timeouts:8d} "
                      f"{(d.decoder.stats.frames - f0) / n_reads:11.1f}")
    finally:
        hub.close()


def run(args: argparse.Namespace) -> int:
    parts = {"codec": bench_codec, "mutated": lambda: bench_mutated(args.frames),
             "pty": lambda: bench_pty(args.pings),
             "worst": lambda: (bench_worst_decoder(args.reads), bench_worst_driver(args.reads))}
    for name, fn in parts.items():
        if args.only in (None, name):
            fn()
    return 0
