"""Message types exchanged with the robot: RobotState (sensors) and JointCommand (servo setpoints).

Joint order everywhere is leg-major, legs FL, FR, HL, HR, joints hip roll, hip pitch, knee.
The servo model is LittleDog's: a PD loop on board toward (q, qd) with gains (kp, kd) plus a
feed-forward torque, setpoints streamed from the host.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np

LEG_NAMES = ("FL", "FR", "HL", "HR")
JOINTS_PER_LEG = 3
N_LEGS = 4
N_JOINTS = N_LEGS * JOINTS_PER_LEG
JOINT_NAMES = tuple(
    f"{leg}_{j}" for leg in LEG_NAMES for j in ("hip_roll", "hip_pitch", "knee")
)


class Fault(enum.IntFlag):
    """Fault bits carried in RobotState.faults; firmware and host both set them."""

    NONE = 0
    BAD_READING = 1 << 0        # NaN/inf or out-of-range sensor value seen by the host
    WATCHDOG = 1 << 1           # firmware watchdog expired: no command within its timeout
    HOST_SKIPPED = 1 << 2       # firmware saw a missed control cycle
    OVER_TORQUE = 1 << 3
    OVER_TEMPERATURE = 1 << 4
    ESTOP = 1 << 5
    DISARMED = 1 << 6           # torque off until an explicit arm
    COMMS = 1 << 7              # transport-level trouble (CRC storm, gaps)
    STALE = 1 << 8              # host: an IMU or foot sample older than its freshness limit


# Faults after which the motors are (or must be) in the firmware's safe output until an explicit
# arm: the supervisor stops the controller for good on any of them. BAD_READING, COMMS and STALE
# are the host's judgement of one reading and clear with the next good one.
# HOST_SKIPPED (the hub saw one late command) is information, like COMMS.
LATCHING_FAULTS = (Fault.WATCHDOG | Fault.OVER_TORQUE | Fault.OVER_TEMPERATURE | Fault.ESTOP
                   | Fault.DISARMED)
# Latched faults a restart must not clear unattended: someone has to look at the robot first.
OPERATOR_FAULTS = Fault.ESTOP | Fault.OVER_TEMPERATURE


def fault_names(faults: int) -> str:
    """'WATCHDOG|DISARMED' for a set of fault bits ('NONE' for none)."""
    names = [f.name for f in Fault if f and int(faults) & f]
    return "|".join(names) if names else "NONE"


def _vec(n: int):
    return field(default_factory=lambda: np.zeros(n))


@dataclass
class RobotState:
    """One sensor snapshot. Arrays are float64; `t_s` is the monotonic time of the reading."""

    t_s: float = 0.0
    q: np.ndarray = _vec(N_JOINTS)             # rad
    qd: np.ndarray = _vec(N_JOINTS)            # rad/s
    tau: np.ndarray = _vec(N_JOINTS)           # N·m, measured or estimated
    foot_contact: np.ndarray = field(default_factory=lambda: np.zeros(N_LEGS, dtype=bool))
    foot_force: np.ndarray = field(default_factory=lambda: np.zeros((N_LEGS, 3)))  # N, body frame
    imu_quat_xyzw: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0]))
    imu_gyro: np.ndarray = _vec(3)             # rad/s, body frame
    imu_accel: np.ndarray = _vec(3)            # m/s², body frame, specific force (+g up at rest)
    faults: Fault = Fault.NONE


@dataclass
class JointCommand:
    """Servo setpoints for all 12 joints: tau = kp (q - q_meas) + kd (qd - qd_meas) + tau_ff."""

    q: np.ndarray = _vec(N_JOINTS)
    qd: np.ndarray = _vec(N_JOINTS)
    kp: np.ndarray = _vec(N_JOINTS)
    kd: np.ndarray = _vec(N_JOINTS)
    tau_ff: np.ndarray = _vec(N_JOINTS)

    @classmethod
    def limp(cls, q_hold: np.ndarray, kd: float = 0.05) -> "JointCommand":
        """Zero stiffness with a little damping: what a robot does when the host gives up."""
        return cls(q=np.array(q_hold, dtype=float), qd=np.zeros(N_JOINTS), kp=np.zeros(N_JOINTS),
                   kd=np.full(N_JOINTS, kd), tau_ff=np.zeros(N_JOINTS))


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits used by the driver base to refuse commands before they reach a transport."""

    q_min: np.ndarray
    q_max: np.ndarray
    tau_max: np.ndarray
    qd_max: np.ndarray
    kp_max: np.ndarray
    kd_max: np.ndarray
    # LittleDog's hip roll and pitch share a differential pair of motors: roll = a − b and
    # pitch = a + b with each motor |a|, |b| ≤ hip_motor_tau_max (joint scale). Pitch alone can
    # draw on both motors; tau_max then bounds each joint on its own. 0: independent joints.
    hip_motor_tau_max: float = 0.0

    def clip_torque(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The torques the motors can give for `tau` (12,): (clipped copy, saturated mask).

        Each motor saturates on its own (current limits), so a saturated hip keeps the share
        of its roll/pitch that the unsaturated motor still carries."""
        out, sat = self.clip_torque_floats(np.asarray(tau, float).tolist())
        return np.array(out), np.array(sat)

    def clip_torque_floats(self, tau: list) -> tuple[list, list]:
        """clip_torque on a list of floats, giving lists: the simulated servo's form, twice a
        control tick (numpy's per-call overhead on 12 values was most of the servo's cost, and
        pybullet takes a list)."""
        hi = self.tau_max.tolist()
        out = [min(max(v, -h), h) for v, h in zip(tau, hi)]
        sat = [o != v for o, v in zip(out, tau)]
        m = self.hip_motor_tau_max
        if m > 0.0:
            ab = []
            for i in range(0, len(out), 3):
                r, p = out[i], out[i + 1]
                a, b = 0.5 * (p + r), 0.5 * (p - r)
                ac, bc = min(max(a, -m), m), min(max(b, -m), m)
                ab.append((ac, bc, ac != a or bc != b))
            if any(hit for _, _, hit in ab):
                # every roll and pitch is then rebuilt from its motors' shares
                for i, (ac, bc, hit) in zip(range(0, len(out), 3), ab):
                    out[i], out[i + 1] = ac - bc, ac + bc
                    sat[i] = sat[i] or hit
                    sat[i + 1] = sat[i + 1] or hit
        return out, sat

    @classmethod
    def littledog(cls) -> "JointLimits":
        """LittleDog joint ranges (front/hind mirrored) and the torques the motors can give."""
        roll = (-0.6, 0.6)
        front_pitch, hind_pitch = (-3.5, 2.4), (-2.4, 3.5)
        front_knee, hind_knee = (-3.1, 1.0), (-1.0, 3.1)
        lo, hi = [], []
        for leg in LEG_NAMES:
            front = leg[0] == "F"
            for r in (roll, front_pitch if front else hind_pitch, front_knee if front else hind_knee):
                lo.append(r[0])
                hi.append(r[1])
        # hip motors about 0.7 N·m each (joint scale) in a differential pair: roll or pitch alone
        # up to 1.4 N·m, |roll| + |pitch| ≤ 1.4 N·m; knee about 1 N·m
        tau = np.tile([1.4, 1.4, 1.0], N_LEGS)
        return cls(q_min=np.array(lo), q_max=np.array(hi), tau_max=tau,
                   qd_max=np.full(N_JOINTS, 20.0), kp_max=np.full(N_JOINTS, 50.0),
                   kd_max=np.full(N_JOINTS, 2.0), hip_motor_tau_max=0.7)
