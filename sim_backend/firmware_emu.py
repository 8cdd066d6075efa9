"""Firmware emulator: the motor hub (serial) and the actuator nodes (CAN) in front of the
pybullet world, for the hardware-in-loop bench.

The physics is the same SimWorld and the readings are assembled like SimDriver's; what is added
is the firmware's side of the wire and its safety behaviour:

- a command watchdog per joint (100 ms by default) fed only by command frames — not by pings,
  hellos or anything the firmware sends itself;
- on expiry, or on Disarm / exit motor mode: the safe output (damping, or torque off) with the
  fault latched until an explicit re-arm (Arm frame, enter-motor-mode frame);
- fault injection on the link: drop, delay, duplicate, corrupt bytes, disconnect;
- readings saturated to what each wire can carry (a foot pressed into the ground can read more
  than the serial protocol's 1 000 N): the value is clipped and counted, never a reason to stop
  sending; a non-finite value is sent as 0 with Fault.BAD_READING.

Real time: `Emulator.run()` steps the physics at its own rate against the wall clock and answers
frames as they arrive (select on the pty). Lockstep: `Emulator.advance(dt)` is a SimClock hook.
"""
from __future__ import annotations

import collections
import errno
import logging
import os
import random
import select
import threading
import time
import tty
from dataclasses import dataclass, field

import numpy as np

from firmware_iface import can_protocol as cp
from firmware_iface import protocol as P
from firmware_iface.messages import N_JOINTS, N_LEGS, Fault, JointCommand, RobotState
from sim_backend.driver import SimDriver
from sim_backend.world import SimWorld

log = logging.getLogger(__name__)


@dataclass
class FaultInjection:
    """Link faults. Probabilities apply per frame; corruption flips 1-3 random bytes."""

    drop_p: float = 0.0
    duplicate_p: float = 0.0
    corrupt_p: float = 0.0
    delay_s: float = 0.0
    seed: int = 0

    def __post_init__(self):
        for name in ("drop_p", "duplicate_p", "corrupt_p"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {p}")
        if not 0.0 <= self.delay_s <= 5.0:
            raise ValueError(f"delay_s must be in [0, 5] s, got {self.delay_s}")


def _f32_inside(lo: float, hi: float) -> tuple[float, float]:
    """[lo, hi] shrunk to float32 values inside it: the serial wire sends float32, and a limit
    such as 2π rounds up past itself, which the receiver refuses."""
    lo32, hi32 = np.float32(lo), np.float32(hi)
    if float(lo32) < lo:          # compared as float64: numpy would compare a float32 with a
        lo32 = np.nextafter(lo32, np.float32(np.inf))       # Python float in float32
    if float(hi32) > hi:
        hi32 = np.nextafter(hi32, np.float32(-np.inf))
    return float(lo32), float(hi32)


class Saturator:
    """Clips each reading of a RobotState into one wire's encodable range, as sensor firmware
    saturates rather than stop reporting; counts the values it changed, per field."""

    FIELDS = ("q", "qd", "tau", "foot_force", "imu_gyro", "imu_accel")

    def __init__(self, wire: str, bounds: dict[str, tuple[float, float]]):
        self.wire = wire
        self.bounds = bounds
        sizes = {"q": N_JOINTS, "qd": N_JOINTS, "tau": N_JOINTS, "foot_force": 3 * N_LEGS,
                 "imu_gyro": 3, "imu_accel": 3}
        self._sizes = [sizes[f] for f in self.FIELDS]
        self._lo = np.concatenate([np.full(sizes[f], bounds[f][0]) for f in self.FIELDS])
        self._hi = np.concatenate([np.full(sizes[f], bounds[f][1]) for f in self.FIELDS])
        self.counts: collections.Counter = collections.Counter()   # values clipped per field
        self.readings = 0          # readings with at least one value clipped or replaced
        self.non_finite = 0        # values that were NaN or inf (sent as 0, BAD_READING)

    @classmethod
    def serial(cls) -> "Saturator":
        L = P.WIRE_LIMITS
        b = {f: _f32_inside(-L[k], L[k]) for f, k in (("q", "q"), ("qd", "qd"), ("tau", "tau"),
             ("foot_force", "foot_force"), ("imu_gyro", "imu_gyro"), ("imu_accel", "imu_accel"))}
        return cls("serial", b)

    @classmethod
    def can(cls, r: cp.MitRanges) -> "Saturator":
        i16 = 32767
        return cls("can", {"q": (-r.p_max_rad, r.p_max_rad), "qd": (-r.v_max_rads, r.v_max_rads),
                           "tau": (-r.t_max_nm, r.t_max_nm),
                           "foot_force": (-i16 * cp.FOOT_FORCE_N, i16 * cp.FOOT_FORCE_N),
                           "imu_gyro": (-i16 * cp.GYRO_RADS, i16 * cp.GYRO_RADS),
                           "imu_accel": (-i16 * cp.ACCEL_MS2, i16 * cp.ACCEL_MS2)})

    def __call__(self, s: RobotState) -> RobotState:
        """s, saturated in place."""
        a = np.concatenate([s.q, s.qd, s.tau, s.foot_force.ravel(), s.imu_gyro, s.imu_accel])
        d = a - self._lo        # argmin stops at the first NaN: one pass is the finite check too
        quat_ok = _unit_quaternion(s.imu_quat_xyzw)
        if d[d.argmin()] >= 0.0 and quat_ok:
            d = self._hi - a
            if d[d.argmin()] >= 0.0:
                return s
        bad = ~np.isfinite(a)
        if bad.any():
            self.non_finite += int(bad.sum())
            a[bad] = 0.0
            s.faults |= Fault.BAD_READING
        c = np.clip(a, self._lo, self._hi)
        changed = (c != a) | bad
        off = 0
        for f, n in zip(self.FIELDS, self._sizes):
            k = int(np.count_nonzero(changed[off:off + n]))
            if k:
                if not self.counts[f]:
                    log.warning("%s: %s saturated to [%g, %g] (first of its kind; counted in "
                                "stats)", self.wire, f, *self.bounds[f])
                self.counts[f] += k
                setattr(s, f, c[off:off + n].reshape(np.shape(getattr(s, f))))
            off += n
        if not quat_ok:
            q = np.asarray(s.imu_quat_xyzw, dtype=float)
            n = float(np.linalg.norm(q)) if np.isfinite(q).all() else 0.0
            if n > 0.0:
                s.imu_quat_xyzw = q / n
            else:
                s.imu_quat_xyzw = np.array([0.0, 0.0, 0.0, 1.0])
                s.faults |= Fault.BAD_READING
                self.non_finite += 1
            self.counts["imu_quat_xyzw"] += 1
        self.readings += 1
        return s

    def stats(self) -> dict:
        return {"readings": self.readings, "values": dict(self.counts),
                "non_finite": self.non_finite}


def _unit_quaternion(q) -> bool:
    x, y, z, w = np.asarray(q, dtype=float).tolist()
    return 0.9 < x * x + y * y + z * z + w * w < 1.1    # inside what both wires accept


@dataclass
class EmuEvent:
    t_s: float
    what: str
    detail: str = ""


class FirmwareCore:
    """Per-joint arming, command watchdog and safe output; transport-agnostic.

    `now` is the firmware's clock (wall time in real time, sim time in lockstep)."""

    def __init__(self, world: SimWorld, watchdog_s: float = 0.1, fault_action: str = "damping",
                 damping_kd: float = 0.1):
        if fault_action not in ("damping", "off"):
            raise ValueError(f"fault_action must be 'damping' or 'off', got {fault_action!r}")
        if not watchdog_s > 0:
            raise ValueError(f"watchdog_s must be > 0, got {watchdog_s}")
        self.world = world
        self.watchdog_s = float(watchdog_s)
        self.fault_action = fault_action
        self.damping_kd = float(damping_kd)
        self.sensors = SimDriver(world).open()
        self.armed = np.zeros(N_JOINTS, dtype=bool)
        self.watchdog_latched = np.zeros(N_JOINTS, dtype=bool)
        self.last_cmd_t = np.full(N_JOINTS, -np.inf)
        self.q_d = np.zeros(N_JOINTS)
        self.qd_d = np.zeros(N_JOINTS)
        self.kp = np.zeros(N_JOINTS)
        self.kd = np.zeros(N_JOINTS)
        self.tau_ff = np.zeros(N_JOINTS)
        self.commands = 0
        self.ignored_disarmed = 0
        self.clamped = 0
        self.events: list[EmuEvent] = []
        self.trips: list[dict] = []
        self._last_tick_t = -np.inf
        self._dirty = False
        self._apply()

    # -- inputs ---------------------------------------------------------------------------------
    def command(self, now: float, cmd: JointCommand, joints=slice(None)) -> bool:
        """A command frame: feeds the watchdog of its joints; applied only where armed."""
        self.last_cmd_t[joints] = now
        self.commands += 1
        lim = self.world.limits
        sel = np.zeros(N_JOINTS, dtype=bool)
        sel[joints] = True
        # Like a motor controller, saturate at the firmware's own limits rather than refuse:
        # fixed-point setpoints (MIT CAN) can land one quantum past a limit.
        q = np.clip(cmd.q, lim.q_min, lim.q_max)
        qd = np.clip(cmd.qd, -lim.qd_max, lim.qd_max)
        kp = np.clip(cmd.kp, 0.0, lim.kp_max)
        kd = np.clip(cmd.kd, 0.0, lim.kd_max)
        tau_ff = lim.clip_torque(cmd.tau_ff)[0]
        if ((q != cmd.q) | (qd != cmd.qd) | (kp != cmd.kp) | (kd != cmd.kd)
                | (tau_ff != cmd.tau_ff))[sel].any():
            self.clamped += 1
        use = sel & self.armed
        if not use.all() and (sel & ~self.armed).any():
            self.ignored_disarmed += 1
        self.q_d[use] = q[use]
        self.qd_d[use] = qd[use]
        self.kp[use] = kp[use]
        self.kd[use] = kd[use]
        self.tau_ff[use] = tau_ff[use]
        self._dirty = True            # reaches the servo before the next physics step
        return bool(use.any())

    def arm(self, now: float, joints=slice(None)) -> None:
        """Explicit re-arm: clears the latched faults and holds the current position until the
        first command (the watchdog counts from here)."""
        q, _ = self.world.joint_state()
        newly = ~self.armed.copy()
        sel = np.zeros(N_JOINTS, dtype=bool)
        sel[joints] = True
        newly &= sel
        self.armed[sel] = True
        self.watchdog_latched[sel] = False
        self.last_cmd_t[sel] = now
        self.q_d[newly] = q[newly]
        self.qd_d[newly] = 0.0
        self.kp[newly] = 0.0
        self.kd[newly] = self.damping_kd
        self.tau_ff[newly] = 0.0
        self._apply()
        self.events.append(EmuEvent(now, "arm", f"joints {np.flatnonzero(sel).tolist()}"))

    def disarm(self, now: float, reason: str, joints=slice(None)) -> None:
        sel = np.zeros(N_JOINTS, dtype=bool)
        sel[joints] = True
        if (self.armed & sel).any():
            self.events.append(EmuEvent(now, "disarm", reason))
        self.armed[sel] = False
        self._apply()

    def tick(self, now: float) -> list[int]:
        """Check the watchdog once per firmware cycle; returns the joints that just tripped."""
        expired = self.armed & (now - self.last_cmd_t >= self.watchdog_s)
        tripped = np.flatnonzero(expired).tolist()
        if tripped:
            gap = float(now - self.last_cmd_t[expired].max())
            self.trips.append({"t_s": now, "last_command_t_s": float(self.last_cmd_t[expired].max()),
                               "previous_cycle_t_s": self._last_tick_t, "joints": tripped,
                               "latency_s": gap})
            self.watchdog_latched[expired] = True
            self.armed[expired] = False
            self._apply()
            self.events.append(EmuEvent(now, "watchdog", f"no command for {gap * 1e3:.1f} ms, "
                                        f"joints {tripped} -> {self.fault_action}"))
            log.warning("watchdog: no command for %.1f ms; %s on joints %s", gap * 1e3,
                        self.fault_action, tripped)
        self._last_tick_t = now
        return tripped

    # -- outputs --------------------------------------------------------------------------------
    def flush(self) -> None:
        """Hand pending setpoints to the servo (once per cycle, however many frames came)."""
        if self._dirty:
            self._apply()

    def _apply(self) -> None:
        """Servo setpoints to the world: the last command where armed, the safe output elsewhere."""
        self._dirty = False
        on = self.armed
        kd_safe = self.damping_kd if self.fault_action == "damping" else 0.0
        q, _ = self.world.joint_state()
        self.world.set_servo(np.where(on, self.q_d, q), np.where(on, self.qd_d, 0.0),
                             np.where(on, self.kp, 0.0), np.where(on, self.kd, kd_safe),
                             np.where(on, self.tau_ff, 0.0))

    @property
    def faults(self) -> Fault:
        f = Fault.NONE
        if self.watchdog_latched.any():
            f |= Fault.WATCHDOG
        if not self.armed.all():
            f |= Fault.DISARMED
        return f

    def state(self) -> RobotState:
        s = self.sensors.read()
        s.faults = self.faults
        return s


# -- serial ---------------------------------------------------------------------------------------
def check_link_path(path: str, own: str | None = None) -> None:
    """Raise FileExistsError unless `path` may become the emulator's pty symlink: absent, our own
    link (to `own`), or a dangling link to a /dev/pts entry (left by an emulator that died).
    Anything else (a file, a directory, a link to a real serial port or to a live pty) belongs
    to someone else and is never replaced or deleted."""
    if not os.path.lexists(path):
        return
    if os.path.islink(path):
        target = os.readlink(path)
        if own is not None and target == own:
            return
        if target.startswith("/dev/pts/") and not os.path.exists(target):
            return
        raise FileExistsError(f"--link {path}: exists as a symlink to {target}, not one this "
                              f"emulator left; remove it or choose another path")
    kind = "directory" if os.path.isdir(path) else "file"
    raise FileExistsError(f"--link {path}: exists as a {kind}, not a symlink this emulator made; "
                          f"remove it or choose another path")


class PtyLink:
    """The hub end of a pseudo-terminal: the host opens `path` (or the stable `link` symlink,
    like a udev name) with pyserial. `unplug()` closes it; `replug()` makes a new one."""

    def __init__(self, link: str | None = None):
        if link:
            check_link_path(link)
        self.link = link
        self.master = -1
        self._slave = -1
        self.path = ""
        self.tx_dropped = 0
        self._own = None         # the pty our link points to
        self.replug()

    @property
    def connected(self) -> bool:
        return self.master >= 0

    def replug(self) -> None:
        if self.connected:
            return
        if self.link and self._own is not None:
            # Checked again: the path was free when the emulator started, but it is replaced
            # on every replug and something else may have taken it meanwhile. The bench then
            # goes on without its link rather than stop.
            try:
                check_link_path(self.link, own=self._own)
            except FileExistsError as e:
                log.error("%s; the pty goes on without it", e)
                self.link = None
        self.master, self._slave = os.openpty()
        # Raw before anyone looks: a cooked pty would echo, and rewrite \n and \r in binary frames.
        tty.setraw(self._slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self._slave)
        if self.link:
            tmp = f"{self.link}.tmp{os.getpid()}"
            os.symlink(self.path, tmp)
            os.replace(tmp, self.link)
            self._own = self.path
        log.info("pty %s%s", self.path, f" (link {self.link})" if self.link else "")

    def unplug(self) -> None:
        if not self.connected:
            return
        if self.link and self._own is not None:
            try:
                if os.readlink(self.link) == self._own:    # only the link we made
                    os.unlink(self.link)
            except OSError:      # gone, or no longer a symlink: not ours to remove
                pass
        os.close(self.master)
        os.close(self._slave)
        self.master = self._slave = -1
        log.info("pty unplugged")

    def fileno(self) -> int:
        return self.master

    def read(self) -> bytes:
        if not self.connected:
            return b""
        try:
            return os.read(self.master, 65536)
        except BlockingIOError:
            return b""
        except OSError as e:
            if e.errno == errno.EIO:
                return b""
            raise

    def write(self, data: bytes) -> None:
        if not self.connected:
            return
        try:
            n = os.write(self.master, data)
            if n < len(data):
                self.tx_dropped += 1
        except (BlockingIOError, OSError):
            # Nobody is reading (host gone): the firmware drops telemetry rather than block.
            self.tx_dropped += 1

    def close(self) -> None:
        self.unplug()


class SerialFirmware:
    """The motor hub's end of the serial protocol."""

    def __init__(self, core: FirmwareCore, link: PtyLink, telemetry_hz: float,
                 faults: FaultInjection | None = None, info: str = "rockstep firmware emulator"):
        self.core = core
        self.link = link
        self.telemetry_period_s = 1.0 / telemetry_hz
        self.faults = faults or FaultInjection()
        self.info = info
        self.decoder = P.FrameDecoder()
        self.saturate = Saturator.serial()
        self.tx_seq = 0
        self.rx_counts: collections.Counter = collections.Counter()
        self.stale_commands = 0
        self.rx_dropped = 0
        self._last_cmd_seq: int | None = None
        self._last_state_t = -np.inf
        self._delayed: collections.deque = collections.deque()
        self._rng = random.Random(self.faults.seed)

    def send(self, msg, now: float) -> None:
        f = self.faults
        data = P.encode(msg, self.tx_seq)
        self.tx_seq = (self.tx_seq + 1) % P.SEQ_MOD
        rng = self._rng
        if f.drop_p and rng.random() < f.drop_p:
            return
        if f.corrupt_p and rng.random() < f.corrupt_p:
            b = bytearray(data)
            for _ in range(rng.randint(1, 3)):
                b[rng.randrange(len(b) - 1)] ^= 1 << rng.randrange(8)
            data = bytes(b)
        if f.duplicate_p and rng.random() < f.duplicate_p:
            data = data + data
        if f.delay_s > 0:
            self._delayed.append((now + f.delay_s, data))
        else:
            self.link.write(data)

    def _flush_delayed(self, now: float) -> None:
        while self._delayed and self._delayed[0][0] <= now:
            self.link.write(self._delayed.popleft()[1])

    def poll(self, now: float) -> None:
        """Read and handle everything that arrived."""
        self._flush_delayed(now)
        data = self.link.read()
        if not data:
            return
        for seq, msg in self.decoder.feed(data):
            self._handle(seq, msg, now)

    def _handle(self, seq: int, msg, now: float) -> None:
        core = self.core
        self.rx_counts[type(msg).__name__] += 1
        if isinstance(msg, JointCommand):
            if self.faults.drop_p and self._rng.random() < self.faults.drop_p:
                self.rx_dropped += 1
                return
            if not P.seq_newer(seq, self._last_cmd_seq):
                self.stale_commands += 1       # a duplicate or reordered old setpoint
                return
            self._last_cmd_seq = seq
            core.command(now, msg)
            # Each command is answered with the newest state, so the host's next read finds
            # one waiting whatever the phase between the two clocks.
            self._send_state(now)
        elif isinstance(msg, P.Hello):
            # A (re)started host: its sequence restarts; nothing is armed by a Hello.
            self.decoder.reset_sequence()
            self._last_cmd_seq = None
            self.send(P.Hello(role="hub", watchdog_ms=int(round(core.watchdog_s * 1e3)),
                              info=self.info), now)
        elif isinstance(msg, P.Ping):
            self.send(P.Pong(msg.nonce), now)
        elif isinstance(msg, P.Arm):
            core.arm(now)
            self._send_state(now)
        elif isinstance(msg, P.Disarm):
            core.disarm(now, "Disarm frame")
            self._send_state(now)

    def cycle(self, now: float, tripped: list[int]) -> None:
        """After the core's tick: report a trip, and stream telemetry at its rate."""
        if tripped:
            self.send(P.FaultReport(self.core.faults, self.core.events[-1].detail), now)
        if now - self._last_state_t >= self.telemetry_period_s and self.link.connected:
            self._send_state(now)      # idle stream: nothing commanded us lately

    def _send_state(self, now: float) -> None:
        self._last_state_t = now
        self.send(self.saturate(self.core.state()), now)

    def stats(self) -> dict:
        return {"decoder": self.decoder.stats.as_dict(), "rx": dict(self.rx_counts),
                "stale_commands": self.stale_commands, "rx_dropped": self.rx_dropped,
                "tx_frames": self.tx_seq, "tx_dropped": self.link.tx_dropped,
                "saturated": self.saturate.stats()}


# -- CAN ------------------------------------------------------------------------------------------
class CanFirmware:
    """The actuator nodes, foot sensors and IMU on a python-can bus."""

    def __init__(self, core: FirmwareCore, bus, ids: cp.CanIds | None = None,
                 ranges: cp.MitRanges | None = None, faults: FaultInjection | None = None):
        self.core = core
        self.bus = bus
        self.ids = ids or cp.CanIds()
        self.ids.check()
        self.ranges = ranges or cp.MitRanges()
        self.saturate = Saturator.can(self.ranges)
        self.faults = faults or FaultInjection()
        self._joint_of = {nid: j for j, nid in enumerate(self.ids.joint_ids)}
        self._pending: list[int] = []
        self._counter = 0
        self.rx_frames = 0
        self.rx_malformed = 0
        self.tx_frames = 0
        self.silent = False          # fault injection: a node bus that stops answering
        self._rng = random.Random(self.faults.seed)

    def _send(self, arb_id: int, data: bytes) -> None:
        import can

        if self.silent or (self.faults.drop_p and self._rng.random() < self.faults.drop_p):
            return
        if self.faults.corrupt_p and self._rng.random() < self.faults.corrupt_p:
            b = bytearray(data)
            b[self._rng.randrange(len(b))] ^= 1 << self._rng.randrange(8)
            data = bytes(b)
        msg = can.Message(arbitration_id=arb_id, data=data, is_extended_id=False)
        self.bus.send(msg)
        self.tx_frames += 1
        if self.faults.duplicate_p and self._rng.random() < self.faults.duplicate_p:
            self.bus.send(msg)

    def poll(self, now: float) -> None:
        core = self.core
        # Command frames that arrive together reach the core as one command for their joints.
        setp = np.zeros((5, N_JOINTS))
        commanded: list[int] = []
        while True:
            msg = self.bus.recv(timeout=0.0)
            if msg is None:
                break
            self.rx_frames += 1
            j = self._joint_of.get(msg.arbitration_id)
            if j is None or msg.is_error_frame or msg.is_remote_frame:
                continue
            data = bytes(msg.data)
            if data == cp.ENTER_MOTOR_MODE:
                core.arm(now, joints=[j])
            elif data == cp.EXIT_MOTOR_MODE:
                core.disarm(now, "exit motor mode", joints=[j])
            elif data == cp.SET_ZERO:
                pass          # the simulated encoders are absolute
            elif len(data) == 8:
                setp[:, j] = cp.unpack_command(data, self.ranges)
                commanded.append(j)
            else:
                self.rx_malformed += 1
                continue
            # Every frame a node receives is answered with its state.
            self._pending.append(j)
        if commanded:
            core.command(now, JointCommand(*setp), joints=sorted(set(commanded)))

    def cycle(self, now: float) -> None:
        """End of a firmware cycle: node replies, then one foot and IMU sample."""
        s = self.saturate(self.core.state())
        r = self.ranges
        for j in self._pending:
            nid = self.ids.joint_ids[j]
            self._send(self.ids.host_id, cp.pack_reply(nid, s.q[j], s.qd[j], s.tau[j], r))
        self._pending.clear()
        self._counter = (self._counter + 1) & 0xFF
        for k, fid in enumerate(self.ids.foot_ids):
            self._send(fid, cp.pack_foot(s.foot_force[k], bool(s.foot_contact[k]), self._counter))
        qf, gf, af = cp.pack_imu(s.imu_quat_xyzw, s.imu_gyro, s.imu_accel)
        self._send(self.ids.imu_id, qf)
        self._send(self.ids.imu_id + 1, gf)
        self._send(self.ids.imu_id + 2, af)


# -- the emulator ---------------------------------------------------------------------------------
@dataclass
class Emulator:
    """One world, one core, any number of endpoints (serial and/or CAN)."""

    world: SimWorld
    core: FirmwareCore
    serial: SerialFirmware | None = None
    can: CanFirmware | None = None
    cycles: int = 0
    late_cycles: int = 0
    truth_every: int = 0     # evaluation only: record the true body height every N cycles
    truth: list = field(default_factory=list)
    _stop: threading.Event = field(default_factory=threading.Event)
    _unplug_window: tuple | None = None
    _reset_requested: bool = False
    resets: int = 0

    @property
    def cycle_s(self) -> float:
        return self.world.dt

    def _one_cycle(self, now: float) -> None:
        if self.serial is not None:
            self.serial.poll(now)
        if self.can is not None:
            self.can.poll(now)
        tripped = self.core.tick(now)
        self.core.flush()
        self.world.step(1)
        if self.serial is not None:
            self.serial.cycle(now, tripped)
        if self.can is not None:
            self.can.cycle(now)
        self.cycles += 1
        if self.truth_every and self.cycles % self.truth_every == 0:
            self.truth.append((self.world.t, float(self.world.base_pose().pos[2])))

    def advance(self, dt_s: float) -> None:
        """Lockstep hook (SimClock): run whole firmware cycles on the simulation clock."""
        for _ in range(int(round(dt_s / self.cycle_s))):
            self._one_cycle(self.world.t)

    def stop(self) -> None:
        self._stop.set()

    def reset_robot(self) -> None:
        """Put the robot back at rest on the terrain's origin before the next cycle (the bench
        picks up a robot that walked off the edge). Safe from any thread."""
        self._reset_requested = True

    def _reset_now(self) -> None:
        from control.standup import REST_Q

        self._reset_requested = False
        self.world.reset_robot(REST_Q, (0.0, 0.0, self.world.rest_height(REST_Q)))
        self.resets += 1

    def unplug(self, after_s: float = 0.0, for_s: float = 1.0) -> None:
        """Pull the serial cable after_s from now, for for_s seconds. Safe from any thread: the
        emulator's own loop does it between cycles."""
        t = time.perf_counter() + after_s
        self._unplug_window = (t, t + for_s)

    def run(self, duration_s: float | None = None, unplug_at: float | None = None,
            unplug_s: float = 1.0) -> None:
        """Real time until stop() (or duration_s): one cycle per physics step, frames answered
        as they arrive. `unplug_at` (s after start) closes the pty for unplug_s seconds."""
        period = self.cycle_s
        t0 = time.perf_counter()
        k = 0
        if unplug_at is not None:
            self._unplug_window = (t0 + unplug_at, t0 + unplug_at + unplug_s)
        while not self._stop.is_set():
            now = time.perf_counter()
            if duration_s is not None and now - t0 >= duration_s:
                break
            if self._reset_requested:
                self._reset_now()
            window = self._unplug_window
            if self.serial is not None and window is not None:
                link = self.serial.link
                if window[0] <= now < window[1] and link.connected:
                    link.unplug()
                elif now >= window[1]:
                    link.replug()
                    self.serial.decoder.reset()      # nothing of the old connection survives
                    self._unplug_window = None
            self._one_cycle(now)
            k += 1
            deadline = t0 + k * period
            behind = int((time.perf_counter() - deadline) / period)
            if behind > 0:
                # Too slow for real time: the physics skips ahead rather than running slow-motion.
                self.late_cycles += behind
                k += behind
                deadline = t0 + k * period
            self._wait(deadline)

    def _wait(self, deadline: float) -> None:
        """Sleep to the next cycle, but answer serial frames the moment they arrive."""
        link = self.serial.link if self.serial is not None else None
        while True:
            remaining = deadline - time.perf_counter()
            if remaining <= 0:
                return
            if link is None or not link.connected:
                time.sleep(remaining)
                return
            try:
                r, _, _ = select.select([link.fileno()], [], [], remaining)
            except (OSError, ValueError):      # the pty went away under us: next cycle
                return
            if r:
                self.serial.poll(time.perf_counter())

    def close(self) -> None:
        if self.serial is not None:
            self.serial.link.close()
        if self.can is not None:
            try:
                self.can.bus.shutdown()
            except Exception:  # shutting down a dead bus must not mask the real error
                log.debug("CAN bus shutdown failed", exc_info=True)
        self.world.close()

    def summary(self) -> dict:
        out = {"cycles": self.cycles, "late_cycles": self.late_cycles, "resets": self.resets,
               "commands": self.core.commands, "ignored_disarmed": self.core.ignored_disarmed,
               "clamped": self.core.clamped, "faults": int(self.core.faults),
               "watchdog_trips": self.core.trips,
               "events": [(e.t_s, e.what, e.detail) for e in self.core.events]}
        if self.truth:
            z = [h for _, h in self.truth]
            out["true_body_height_m"] = {"max": max(z), "last": z[-1], "samples": self.truth[::20]}
        if self.serial is not None:
            out["serial"] = self.serial.stats()
        if self.can is not None:
            out["can"] = {"rx_frames": self.can.rx_frames, "rx_malformed": self.can.rx_malformed,
                          "tx_frames": self.can.tx_frames,
                          "saturated": self.can.saturate.stats()}
        return out
