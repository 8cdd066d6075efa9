"""CanDriver: one MIT-mode actuator node per joint, foot sensors and an IMU on a CAN bus.

python-can is imported when the driver opens, so a machine without it (or without socketcan)
loses only this driver. Every node answers every frame it receives with its state, so `write()`
sends 12 command frames and the next `read()` collects the 12 replies (plus the newest foot and
IMU samples); a joint that did not answer within the timeout makes the read time out, naming it.

Bus errors are counted and surfaced: error frames, malformed or unexpected frames and failed
sends go into `bus` counters, and the next reading carries Fault.COMMS. Arming is explicit
(`arm()` sends enter-motor-mode to every node); after a bus failure the driver reopens the bus
but stays disarmed.

Sensors stream on their own: each foot and each of the IMU's three frames is stamped when it
arrives, and a reading whose IMU or foot sample is older than `imu_stale_s` / `foot_stale_s`
carries Fault.STALE (the values are still the last ones received). MIT replies carry no fault
bits, so a node's command timeout is inferred: with `node_watchdog_s` set, a gap between two
commands close to it (a stalled host) latches WATCHDOG | DISARMED, sends exit-motor-mode to
every node so that all of them agree, and keeps the driver disarmed until `arm()`.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from firmware_iface import can_protocol as cp
from firmware_iface.driver import Counters, RobotDriver
from firmware_iface.errors import DriverOpenError
from firmware_iface.messages import N_JOINTS, N_LEGS, Fault, JointCommand, JointLimits, RobotState

# A command gap this close to the nodes' timeout may already have tripped them: frames queue on
# the bus and a node's cycle is not the host's.
NODE_WATCHDOG_MARGIN = 0.8

log = logging.getLogger(__name__)


@dataclass
class BusStats(Counters):
    frames_in: int = 0
    replies: int = 0
    error_frames: int = 0
    malformed: int = 0          # right id, wrong length or content
    unexpected: int = 0         # an id nobody configured
    send_errors: int = 0
    recv_errors: int = 0
    missing_replies: int = 0    # joints that did not answer within a read timeout
    reopens: int = 0


def bus_options(interface: str | None, channel: str | None, ids: cp.CanIds,
                bitrate: int | None = None, receive_filters: str | None = None,
                config_context: str | None = None) -> dict:
    """The keyword arguments of can.Bus for this driver (pure: tested without a bus).

    interface / channel None: python-can's configuration (its config file, CAN_INTERFACE, ...)
    supplies them, from section `config_context` when given; bitrate None or 0 leaves the
    interface's own (socketcan: `ip link`) or the configuration's. receive_filters "auto" lets
    through only the ids the driver reads: the replies, the feet and the IMU's three frames."""
    kw: dict = {"receive_own_messages": False}
    if interface:
        kw["interface"] = interface
    if channel:
        kw["channel"] = channel
    if config_context:
        kw["config_context"] = config_context
    if bitrate:
        kw["bitrate"] = int(bitrate)
    if receive_filters == "auto":
        wanted = sorted({ids.host_id, *ids.foot_ids, ids.imu_id, ids.imu_id + 1, ids.imu_id + 2})
        kw["can_filters"] = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in wanted]
    elif receive_filters not in (None, "", "off"):
        raise ValueError(f"receive_filters: 'auto' or 'off', got {receive_filters!r}")
    return kw


class CanDriver(RobotDriver):
    """MIT-mode nodes, feet and IMU on one bus: RobotDriver's link and arming hooks over CAN."""

    needs_arm = True
    TEXT = {**RobotDriver.TEXT,
            "retrying": "CAN {name}: bus down, retrying",
            "reconnect_failed": "{error}",
            "reconnected": "CAN {name} reopened; disarmed until arm()",
            "lost": None,                # counted in BusStats by what failed
            "lost_error": "CAN {name}: {why}",
            "latched": "CAN {name}: {why}: treated as tripped; exit motor mode, disarmed until arm()",
            "armed": f"CAN {{name}}: all {N_JOINTS} nodes in motor mode"}

    def __init__(self, interface: str | None = "socketcan", channel: str | None = "can0",
                 ids: cp.CanIds | None = None, ranges: cp.MitRanges | None = None,
                 read_timeout_s: float = 0.05, limits: JointLimits | None = None,
                 reconnect_s: float = 0.2, clock=None, imu_stale_s: float = 0.03,
                 foot_stale_s: float = 0.03, node_watchdog_s: float | None = None,
                 bitrate: int | None = None, receive_filters: str | None = None,
                 config_context: str | None = None):
        super().__init__(limits, read_timeout_s, reconnect_s)
        if not (imu_stale_s > 0 and foot_stale_s > 0):
            raise ValueError("imu_stale_s and foot_stale_s must be > 0")
        self.imu_stale_s = float(imu_stale_s)
        self.foot_stale_s = float(foot_stale_s)
        self.node_watchdog_s = node_watchdog_s or None
        # MIT replies carry no time: readings are stamped with the host's clock when read.
        self._now = clock.now if clock is not None else time.perf_counter
        self.interface = interface or None      # None: from python-can's configuration
        self.channel = channel or None
        self.ids = ids or cp.CanIds()
        self.ids.check()
        self.bus_options = bus_options(self.interface, self.channel, self.ids, bitrate,
                                       receive_filters, config_context)
        self.ranges = ranges or cp.MitRanges()
        self.bus_stats = BusStats()
        self._bus = None
        self._joint_of = {nid: j for j, nid in enumerate(self.ids.joint_ids)}
        self._foot_of = {fid: k for k, fid in enumerate(self.ids.foot_ids)}
        self.q = np.zeros(N_JOINTS)
        self.qd = np.zeros(N_JOINTS)
        self.tau = np.zeros(N_JOINTS)
        self.fresh = np.zeros(N_JOINTS, dtype=bool)
        self.foot_force = np.zeros((N_LEGS, 3))
        self.foot_contact = np.zeros(N_LEGS, dtype=bool)
        self.quat = np.array([0.0, 0.0, 0.0, 1.0])
        self.gyro = np.zeros(3)
        self.accel = np.zeros(3)
        self._errors_seen = 0
        self.foot_t = np.full(N_LEGS, -np.inf)     # host time each foot's newest frame arrived
        self.imu_t = np.full(3, -np.inf)           # ... and the IMU's quaternion, gyro, accel
        self._last_cmd_t: float | None = None

    # -- bus (RobotDriver's link hooks) ---------------------------------------------------------
    @property
    def link_name(self) -> str:
        return self.channel or "(python-can configuration)"

    def _connect(self) -> None:
        try:
            import can
        except ImportError as e:
            raise DriverOpenError(f"python-can is not available: {e}") from None
        try:
            self._bus = can.Bus(**self.bus_options)
        except (can.CanError, OSError, ValueError, ImportError, TypeError) as e:
            # an interface python-can knows but whose hardware or vendor library is absent, or a
            # configuration that names none, ends here: one line, the driver does not start
            where = f"{self.interface or '(python-can configuration)'}:{self.channel or '-'}"
            raise DriverOpenError(f"cannot open CAN {where}: {e}") from None
        self.fresh[:] = False
        # Exit motor mode on every node: a safe start, and each node answers with its state.
        self._broadcast(cp.EXIT_MOTOR_MODE)

    def _drop(self) -> None:
        bus, self._bus = self._bus, None
        if bus is not None:
            try:
                bus.shutdown()
            except Exception:  # a dead bus can fail to shut down in backend-specific ways
                log.debug("CAN shutdown failed", exc_info=True)

    def _link_up(self) -> bool:
        return self._bus is not None

    def _count(self, event: str) -> None:
        if event == "reconnects":
            self.bus_stats.reopens += 1

    def _send(self, arb_id: int, data: bytes) -> None:
        import can

        try:
            self._bus.send(can.Message(arbitration_id=arb_id, data=data, is_extended_id=False))
        except can.CanError as e:
            self.bus_stats.send_errors += 1
            raise self._lost(f"send failed: {e}") from None

    def _broadcast(self, data: bytes) -> None:
        self.fresh[:] = False
        for nid in self.ids.joint_ids:
            self._send(nid, data)

    def _take(self, msg) -> None:
        st = self.bus_stats
        st.frames_in += 1
        if msg.is_error_frame:
            st.error_frames += 1
            return
        aid = msg.arbitration_id
        data = bytes(msg.data)
        ids = self.ids
        try:
            if aid == ids.host_id:
                nid, p, v, t = cp.unpack_reply(data, self.ranges)
                j = self._joint_of.get(nid)
                if j is None:
                    st.unexpected += 1
                    return
                self.q[j], self.qd[j], self.tau[j] = p, v, t
                self.fresh[j] = True
                st.replies += 1
            elif aid in self._foot_of:
                k = self._foot_of[aid]
                self.foot_force[k], self.foot_contact[k], _ = cp.unpack_foot(data)
                self.foot_t[k] = self._now()
            elif aid == ids.imu_id:
                self.quat = cp.unpack_quat(data)
                self.imu_t[0] = self._now()
            elif aid == ids.imu_id + 1:
                self.gyro = cp.unpack_vec3(data, cp.GYRO_RADS)
                self.imu_t[1] = self._now()
            elif aid == ids.imu_id + 2:
                self.accel = cp.unpack_vec3(data, cp.ACCEL_MS2)
                self.imu_t[2] = self._now()
            elif aid in self._joint_of:
                pass     # another host's command to a node (or our own echo): not a reading
            else:
                st.unexpected += 1
        except cp.CanFrameError as e:
            st.malformed += 1
            log.debug("malformed frame on id %#x: %s", aid, e)

    def _drain(self, wait_s: float) -> None:
        import can

        bus = self._bus
        try:
            msg = bus.recv(timeout=wait_s)
            while msg is not None:
                self._take(msg)
                msg = bus.recv(timeout=0.0)
        except can.CanError as e:
            self.bus_stats.recv_errors += 1
            raise self._lost(f"receive failed: {e}") from None

    @property
    def _errors(self) -> int:
        s = self.bus_stats
        return s.error_frames + s.malformed + s.unexpected + s.send_errors + s.recv_errors

    # -- RobotDriver hooks ----------------------------------------------------------------------
    def _read(self, timeout_s: float) -> RobotState | None:
        deadline = time.perf_counter() + timeout_s
        self._drain(0.0)
        while not self.fresh.all():
            left = deadline - time.perf_counter()
            if left <= 0:
                missing = np.flatnonzero(~self.fresh).tolist()
                self.bus_stats.missing_replies += len(missing)
                log.debug("CAN: joints %s did not answer", missing)
                return None
            self._drain(left)
        self.fresh[:] = False
        faults = Fault.NONE
        if self._errors != self._errors_seen:
            faults |= Fault.COMMS
            self._errors_seen = self._errors
        now = self._now()
        if (now - self.imu_t).max() > self.imu_stale_s or (now - self.foot_t).max() > self.foot_stale_s:
            faults |= Fault.STALE
            self.health.stale_readings += 1
        return RobotState(t_s=now, q=self.q.copy(), qd=self.qd.copy(),
                          tau=self.tau.copy(), foot_contact=self.foot_contact.copy(),
                          foot_force=self.foot_force.copy(), imu_quat_xyzw=self.quat.copy(),
                          imu_gyro=self.gyro.copy(), imu_accel=self.accel.copy(), faults=faults)

    def _write(self, cmd: JointCommand) -> None:
        r = self.ranges
        self.fresh[:] = False
        if self.armed and self.node_watchdog_s is not None:
            now = self._now()
            gap = now - self._last_cmd_t
            if gap >= NODE_WATCHDOG_MARGIN * self.node_watchdog_s:
                self._latch(Fault.WATCHDOG | Fault.DISARMED,
                            f"{gap * 1e3:.0f} ms since the last command, the nodes' watchdog is "
                            f"{self.node_watchdog_s * 1e3:.0f} ms")
            self._last_cmd_t = now
        if not self.armed:
            # Nodes out of motor mode ignore commands but still answer: poll them with a
            # frame that cannot move anything.
            self._broadcast(cp.EXIT_MOTOR_MODE)
            return
        for j, nid in enumerate(self.ids.joint_ids):
            self._send(nid, cp.pack_command(cmd.q[j], cmd.qd[j], cmd.kp[j], cmd.kd[j],
                                            cmd.tau_ff[j], r))

    def _arm(self, timeout_s: float) -> None:
        """Enter motor mode on every node (each answers; the next read collects it)."""
        self._broadcast(cp.ENTER_MOTOR_MODE)
        self._last_cmd_t = self._now()           # the nodes' watchdog counts from the arm

    def _disarm(self) -> None:
        self._broadcast(cp.EXIT_MOTOR_MODE)

    def _stats(self) -> dict:
        return {"bus": self.bus_stats.as_dict()}
