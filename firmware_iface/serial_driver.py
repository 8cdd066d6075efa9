"""SerialDriver: the motor hub over a serial port (USB CDC or UART), speaking firmware_iface.protocol.

The hub streams RobotState frames at its telemetry rate; `read()` returns the newest one that
arrived since the last read, waiting up to the timeout for one. Garbage on the line costs only
the frames it hit: the decoder resynchronises at the next 0x00. Decoding is budgeted per read()
(protocol.FEED_FRAMES frames, FEED_BYTES bytes): a read that spends its budget without a new
state returns none (a read timeout) and leaves the rest, in the decoder and in the port, for the
next read, so a flood of garbage costs each control tick a bounded amount of work.

Unplug: a SerialException becomes DriverDisconnected (the loop goes to its safe state), and
later reads and writes try to reopen the port every `reconnect_s`. After a reconnect the driver
is disarmed: it sends no command until `arm()` is called again, and the hub's latched watchdog
fault keeps the motors in their safe output until then too.

A fault the hub latches while armed (a FaultReport, or a state carrying a LATCHING_FAULTS bit)
disarms the driver the same way: every later reading carries DISARMED and the hub's bits, so the
supervisor stops the run; only `arm()` clears them. Only a Hello from a hub (role, protocol,
joint count, a command watchdog) is accepted, on connect and mid-session: a port that echoes
the host's own Hello back is refused. The hub samples every sensor into its state frame, whose
`t_s` is the sample time: a state whose hub time has not moved on within the freshness limit
(the lower of imu_stale_s and foot_stale_s) carries Fault.STALE.
"""
from __future__ import annotations

import logging
import select
import time
from dataclasses import dataclass

from firmware_iface import protocol as P
from firmware_iface.driver import Counters, RobotDriver
from firmware_iface.errors import ArmRefused, DriverError, DriverOpenError, DriverTimeout
from firmware_iface.messages import (LATCHING_FAULTS, N_JOINTS, Fault, JointCommand, JointLimits,
                                     RobotState)

__all__ = ["ArmRefused", "LinkStats", "SerialDriver", "hello_problem"]

log = logging.getLogger(__name__)


MAX_HUB_WATCHDOG_MS = 2000      # a dead host's last setpoint must not drive the robot longer


def hello_problem(h: P.Hello) -> str | None:
    """Why a Hello is not one this host can drive motors behind, or None when it is."""
    if h.role != "hub":
        return (f"the peer's Hello has role {h.role!r}, not 'hub': the port echoes what it is "
                "sent (a loopback, a tty with echo on) or another host is on it")
    if h.version != P.PROTOCOL_VERSION or h.n_joints != N_JOINTS:
        return (f"hub speaks protocol {h.version} with {h.n_joints} joints; this build needs "
                f"{P.PROTOCOL_VERSION} with {N_JOINTS}")
    if not 0 < h.watchdog_ms <= MAX_HUB_WATCHDOG_MS:
        return (f"hub reports a command watchdog of {h.watchdog_ms} ms; a hub must stop the "
                f"motors within 1 .. {MAX_HUB_WATCHDOG_MS} ms of the last command")
    return None


@dataclass
class LinkStats(Counters):
    """Transport counters beyond the base's DriverHealth."""

    connects: int = 0
    reconnects: int = 0
    disconnects: int = 0
    reconnect_attempts: int = 0
    states: int = 0
    stale_states: int = 0           # duplicates or reordered old states, dropped
    budget_reads: int = 0           # reads that spent their decode budget without a new state
    fault_reports: int = 0
    refused_hellos: int = 0         # Hellos not from a hub (an echo, another host) or unusable
    commands_sent: int = 0
    commands_suppressed: int = 0    # not sent because the driver is disarmed
    arms: int = 0


class SerialDriver(RobotDriver):
    """The motor hub on `port`: RobotDriver's link and arming hooks over the serial protocol."""

    needs_arm = True
    TEXT = {**RobotDriver.TEXT,
            "reconnected": "hub on {name} reconnected; disarmed until arm()",
            "lost": "hub on {name} lost: {why}",
            "latched": "hub on {name} latched {faults} ({why}): disarmed until arm()",
            "armed": "hub on {name} armed"}

    def __init__(self, port: str, baud: int = 2_000_000, read_timeout_s: float = 0.05,
                 limits: JointLimits | None = None, reconnect_s: float = 0.2,
                 hello_timeout_s: float = 0.5, write_timeout_s: float = 0.02,
                 imu_stale_s: float = 0.03, foot_stale_s: float = 0.03):
        super().__init__(limits, read_timeout_s, reconnect_s)
        if not (imu_stale_s > 0 and foot_stale_s > 0):
            raise ValueError("imu_stale_s and foot_stale_s must be > 0")
        # IMU and feet share the state frame's sample time: the stricter limit holds for both
        self.stale_s = min(float(imu_stale_s), float(foot_stale_s))
        self.port = port
        self.baud = int(baud)
        self.hello_timeout_s = float(hello_timeout_s)
        self.write_timeout_s = float(write_timeout_s)
        self.link = LinkStats()
        self.decoder = P.FrameDecoder(max_frames=P.FEED_FRAMES, max_bytes=P.FEED_BYTES)
        self.hub: P.Hello | None = None
        self.last_fault: P.FaultReport | None = None
        self._ser = None
        self._seq = 0
        self._newest: RobotState | None = None
        self._newest_seq: int | None = None
        self._fresh = False
        self._pongs: dict[int, float] = {}
        self._rejected_seen = 0
        self._sample_t: float | None = None      # newest hub sample time used ...
        self._sample_host_t = 0.0                # ... and the host time it first arrived

    # -- connection (RobotDriver's link hooks) --------------------------------------------------
    @property
    def link_name(self) -> str:
        return self.port

    def _connect(self) -> None:
        import serial

        try:
            ser = serial.Serial(self.port, self.baud, timeout=0, write_timeout=self.write_timeout_s,
                                exclusive=True)
        except (serial.SerialException, OSError, ValueError) as e:
            raise DriverOpenError(f"cannot open {self.port}: {e}") from None
        self._ser = ser
        self.decoder.reset()
        self._newest, self._newest_seq, self._fresh = None, None, False
        self._sample_t = None
        self.hub = None
        try:
            ser.reset_input_buffer()
            t0 = time.perf_counter()
            deadline = t0 + self.hello_timeout_s
            # Say hello again now and then: one Hello lost to line noise must not fail the open.
            resend_s = max(0.02, self.hello_timeout_s / 5)
            next_hello = t0
            while self.hub is None:
                now = time.perf_counter()
                if now >= deadline:
                    raise DriverOpenError(f"{self.port}: no Hello from the hub within "
                                          f"{self.hello_timeout_s * 1e3:.0f} ms")
                if now >= next_hello:
                    self._send(P.Hello(role="host", info="rockstep"))
                    next_hello = now + resend_s
                self._pump(min(deadline, next_hello) - now)
        except DriverOpenError:
            self._drop()
            raise
        except (DriverError, OSError) as e:
            # lost again, or a write that blocked: the port is not usable yet
            self._drop()
            raise DriverOpenError(f"{self.port}: {e}") from None
        h = self.hub
        log.info("hub on %s: %s, protocol %d, watchdog %d ms", self.port, h.info, h.version,
                 h.watchdog_ms)

    def _drop(self) -> None:
        ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except Exception:  # closing a vanished device can fail in several ways
                log.debug("closing %s failed", self.port, exc_info=True)

    def _link_up(self) -> bool:
        return self._ser is not None

    def _count(self, event: str) -> None:
        # the base's link events (connects, reconnects, disconnects, ...) are LinkStats fields
        setattr(self.link, event, getattr(self.link, event) + 1)

    # -- bytes in and out -----------------------------------------------------------------------
    def _send(self, msg) -> None:
        import serial

        data = P.encode(msg, self._seq)
        self._seq = (self._seq + 1) % P.SEQ_MOD
        try:
            self._ser.write(data)
        except serial.SerialTimeoutException:
            raise DriverTimeout(f"{self.port}: write blocked for {self.write_timeout_s * 1e3:.0f} ms",
                                self.write_timeout_s) from None
        except (serial.SerialException, OSError) as e:
            raise self._lost(f"write failed: {e}") from None

    def _pump(self, wait_s: float, max_frames: int = P.FEED_FRAMES,
              max_bytes: int = P.FEED_BYTES) -> None:
        """Take in what has arrived, decoding at most max_frames frames from at most max_bytes
        new bytes; if nothing has arrived, wait up to wait_s for bytes first."""
        import serial

        ser = self._ser
        dec = self.decoder
        try:
            if wait_s > 0 and not dec.backlog and not ser.in_waiting:
                select.select([ser.fileno()], [], [], wait_s)
            # no more than the decoder can look at: the rest waits in the port
            n = min(dec.room, max_bytes)
            data = ser.read(n) if n > 0 else b""
        except (serial.SerialException, OSError, TypeError) as e:
            # TypeError: pyserial on a port closed under it
            raise self._lost(f"read failed: {e}") from None
        if data or dec.backlog:
            for seq, msg in dec.feed(data, max_frames):
                self._take(seq, msg)

    def _take(self, seq: int, msg) -> None:
        if isinstance(msg, RobotState):
            if not P.seq_newer(seq, self._newest_seq):
                self.link.stale_states += 1
                return
            self.link.states += 1
            self._newest, self._newest_seq, self._fresh = msg, seq, True
            if msg.faults & LATCHING_FAULTS and self.armed:
                self._latch(msg.faults & LATCHING_FAULTS, "in its state")
        elif isinstance(msg, P.FaultReport):
            self.link.fault_reports += 1
            self.last_fault = msg
            # a report means a fault latched, whatever its bits: the hub is in its safe output
            self._latch(msg.faults | Fault.DISARMED, f"reported: {msg.reason}")
        elif isinstance(msg, P.Hello):
            problem = hello_problem(msg)
            if problem is not None:
                self.link.refused_hellos += 1
                if self.hub is None:
                    raise DriverOpenError(f"{self.port}: {problem}")
                raise self._lost(f"Hello mid-session refused: {problem}")
            if self.hub is not None:
                self._latch(Fault.DISARMED, "the hub restarted: a new Hello")
            self.hub = msg
            self.decoder.reset_sequence()
            self._newest_seq = None
            self._sample_t = None              # a restarted hub's clock starts again
        elif isinstance(msg, P.Pong):
            self._pongs[msg.nonce] = time.perf_counter()

    # -- RobotDriver hooks ----------------------------------------------------------------------
    def _read(self, timeout_s: float) -> RobotState | None:
        deadline = time.perf_counter() + timeout_s
        st = self.decoder.stats
        frames0, bytes0 = st.frames, st.bytes_in
        self._pump(0.0)
        while not self._fresh:
            frames_left = P.FEED_FRAMES - (st.frames - frames0)
            bytes_left = P.FEED_BYTES - (st.bytes_in - bytes0)
            if self.decoder.backlog or frames_left <= 0 or bytes_left <= 0:
                self.link.budget_reads += 1      # this read's decode budget is spent
                return None
            left = deadline - time.perf_counter()
            if left <= 0:
                return None
            self._pump(left, frames_left, bytes_left)
        self._fresh = False
        s = self._newest
        now = time.perf_counter()
        if self._sample_t is None or s.t_s > self._sample_t:
            self._sample_t, self._sample_host_t = s.t_s, now
        elif now - self._sample_host_t > self.stale_s:
            s.faults |= Fault.STALE             # new frames, but the hub's sample is old
            self.health.stale_readings += 1
        rejected = self.decoder.stats.rejected
        if rejected != self._rejected_seen:
            s.faults |= Fault.COMMS           # frames were lost to corruption since the last read
            self._rejected_seen = rejected
        return s

    def _write(self, cmd: JointCommand) -> None:
        if not self.armed:
            self.link.commands_suppressed += 1
            return
        self._send(cmd)
        self.link.commands_sent += 1

    def _arm(self, timeout_s: float) -> None:
        """The hub clears its latched faults and accepts commands again once it says so in a
        state without DISARMED or WATCHDOG."""
        self.last_fault = None          # a report names the fault of the armed period it ends
        self._send(P.Arm())
        deadline = time.perf_counter() + timeout_s
        while True:
            left = deadline - time.perf_counter()
            if left <= 0:
                faults = self._newest.faults if self._newest is not None else "no state"
                raise ArmRefused(f"{self.port}: hub did not arm within {timeout_s * 1e3:.0f} ms "
                                 f"(faults {faults})")
            self._fresh = False
            self._pump(left)
            s = self._newest
            if self._fresh and s is not None and not s.faults & (Fault.DISARMED | Fault.WATCHDOG):
                return

    def _disarm(self) -> None:
        self._send(P.Disarm())

    def _stats(self) -> dict:
        return {"link": self.link.as_dict(), "decoder": self.decoder.stats.as_dict()}

    # -- diagnostics ----------------------------------------------------------------------------
    def ping(self, nonce: int, timeout_s: float = 0.1) -> float | None:
        """Round trip of a Ping in seconds, or None on timeout (telemetry keeps flowing)."""
        self._require_open()
        self._ensure_connected()
        t0 = time.perf_counter()
        self._send(P.Ping(nonce))
        deadline = t0 + timeout_s
        while nonce not in self._pongs:
            left = deadline - time.perf_counter()
            if left <= 0:
                return None
            self._pump(left)
        return self._pongs.pop(nonce) - t0
