"""The pybullet world: terrain heightfield, the LittleDog model and its simulated on-board servos.

The servo runs at the physics rate like LittleDog's firmware: before every physics step it
computes τ = kp (q_d − q) + kd (qd_d − qd) + τ_ff, clamps it to the motor limit and applies it
as a torque (pybullet clears applied torques after each step, so this happens every step).
"""
from __future__ import annotations

import logging
import os
import tempfile
from dataclasses import dataclass

import numpy as np
import pybullet as pb

from firmware_iface.messages import LEG_NAMES, N_JOINTS, N_LEGS, JointLimits
from sim_backend import littledog
from sim_backend.terrain import Terrain

log = logging.getLogger(__name__)
GRAVITY = 9.81


@dataclass
class BasePose:
    """True body state (ground truth): position, quaternion xyzw, velocities in the world frame."""

    pos: np.ndarray
    quat_xyzw: np.ndarray
    lin_vel: np.ndarray
    ang_vel: np.ndarray

    @property
    def matrix(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = np.array(pb.getMatrixFromQuaternion(self.quat_xyzw)).reshape(3, 3)
        T[:3, 3] = self.pos
        return T


class SimWorld:
    def __init__(self, terrain: Terrain, physics_hz: float = 1000.0, friction: float = 0.9,
                 rotor_inertia_kgm2: float = 1e-7, gui: bool = False,
                 limits: JointLimits | None = None, fixed_base: bool = False):
        self.terrain = terrain
        self.physics_hz = float(physics_hz)
        self.dt = 1.0 / self.physics_hz
        self.limits = limits or JointLimits.littledog()
        self.client = pb.connect(pb.GUI if gui else pb.DIRECT)
        if self.client < 0:
            raise RuntimeError("pybullet could not connect")
        c = self.client
        pb.setTimeStep(self.dt, physicsClientId=c)
        pb.setGravity(0, 0, -GRAVITY, physicsClientId=c)
        self.terrain_id = self._load_terrain(terrain, friction)
        self.robot = self._load_robot(friction, rotor_inertia_kgm2, fixed_base)
        self.t = 0.0
        self.steps = 0
        self._contacts_step = -1
        self._contacts_cache: tuple = ()
        self.q_d = np.zeros(N_JOINTS)
        self.qd_d = np.zeros(N_JOINTS)
        self.kp = np.zeros(N_JOINTS)
        self.kd = np.zeros(N_JOINTS)
        self.tau_ff = np.zeros(N_JOINTS)
        self.tau = np.zeros(N_JOINTS)
        self.saturated_steps = np.zeros(N_JOINTS, dtype=np.int64)
        self.saturated_now = np.zeros(N_JOINTS, dtype=bool)   # per joint, last physics step
        self._prev_lin_vel = np.zeros(3)
        self.lin_acc = np.zeros(3)

    def replace_terrain(self, terrain: Terrain) -> None:
        """Swap the ground for another height field mid-run (tests: a rock that gives way under
        a foot). Only the truth changes; a map built from the old terrain stays as it was."""
        friction = pb.getDynamicsInfo(self.terrain_id, -1, physicsClientId=self.client)[1]
        pb.removeBody(self.terrain_id, physicsClientId=self.client)
        self.terrain = terrain
        self.terrain_id = self._load_terrain(terrain, friction)
        self._contacts_step = -1

    # -- construction -------------------------------------------------------------------------
    def _load_terrain(self, terrain: Terrain, friction: float) -> int:
        c = self.client
        H = np.ascontiguousarray(terrain.heights, dtype=np.float64)
        nx, ny = H.shape
        hmin, hmax = float(H.min()), float(H.max())
        shape = pb.createCollisionShape(
            pb.GEOM_HEIGHTFIELD, meshScale=[terrain.cell_m, terrain.cell_m, 1.0],
            heightfieldData=H.T.reshape(-1).tolist(), numHeightfieldRows=nx,
            numHeightfieldColumns=ny, physicsClientId=c)
        # The shape is centred in x/y on its base and in z at (min + max) / 2.
        cx = terrain.origin_xy[0] + 0.5 * (nx - 1) * terrain.cell_m
        cy = terrain.origin_xy[1] + 0.5 * (ny - 1) * terrain.cell_m
        body = pb.createMultiBody(0, shape, basePosition=[cx, cy, 0.5 * (hmin + hmax)],
                                  physicsClientId=c)
        pb.changeDynamics(body, -1, lateralFriction=friction, physicsClientId=c)
        pb.changeVisualShape(body, -1, rgbaColor=[0.62, 0.55, 0.47, 1], physicsClientId=c)
        return body

    def _load_robot(self, friction: float, rotor_kgm2: float, fixed_base: bool) -> int:
        c = self.client
        fd, path = tempfile.mkstemp(prefix="littledog-", suffix=".urdf")
        try:
            with os.fdopen(fd, "w") as f:
                f.write(littledog.urdf(limits=self.limits))
            robot = pb.loadURDF(path, [0, 0, 0.3], flags=pb.URDF_USE_INERTIA_FROM_FILE,
                                useFixedBase=fixed_base,
                                physicsClientId=c)
        finally:
            os.unlink(path)
        names = {pb.getJointInfo(robot, j, physicsClientId=c)[1].decode(): j
                 for j in range(pb.getNumJoints(robot, physicsClientId=c))}
        self.joint_ids = [names[f"{leg}_{n}"] for leg in LEG_NAMES for n in ("hip_roll", "hip_pitch", "knee")]
        self.foot_links = [names[f"{leg}_foot_fixed"] for leg in LEG_NAMES]
        self._leg_of_link = {link: i for i, link in enumerate(self.foot_links)}
        # Let the servo own the joints: switch off pybullet's default velocity motors.
        pb.setJointMotorControlArray(robot, self.joint_ids, pb.VELOCITY_CONTROL,
                                     forces=[0.0] * N_JOINTS, physicsClientId=c)
        # Reflected rotor inertia on each joint axis (roll: x of the hip link; pitch, knee: y).
        added = littledog.rotor_inertia_per_joint(rotor_kgm2)
        for k, j in enumerate(self.joint_ids):
            inertia = list(pb.getDynamicsInfo(robot, j, physicsClientId=c)[2])
            axis = 0 if k % 3 == 0 else 1
            inertia[axis] += added[k % 3]
            pb.changeDynamics(robot, j, localInertiaDiagonal=inertia, physicsClientId=c)
            pb.changeDynamics(robot, j, jointDamping=0.0, linearDamping=0.0, angularDamping=0.0,
                              physicsClientId=c)
        for j in self.foot_links:
            pb.changeDynamics(robot, j, lateralFriction=friction, physicsClientId=c)
        return robot

    # -- state --------------------------------------------------------------------------------
    def reset_robot(self, q: np.ndarray, base_xyz, base_quat_xyzw=(0, 0, 0, 1)) -> None:
        c = self.client
        pb.resetBasePositionAndOrientation(self.robot, list(base_xyz), list(base_quat_xyzw),
                                           physicsClientId=c)
        pb.resetBaseVelocity(self.robot, [0, 0, 0], [0, 0, 0], physicsClientId=c)
        for k, j in enumerate(self.joint_ids):
            pb.resetJointState(self.robot, j, float(q[k]), 0.0, physicsClientId=c)
        self.q_d = np.array(q, dtype=float)
        self.qd_d[:] = 0.0
        self._prev_lin_vel = np.zeros(3)
        self.lin_acc = np.zeros(3)

    def park_robot_out_of_view(self) -> None:
        """Move the robot far below the terrain (camera-only runs carry the camera by pose)."""
        pb.resetBasePositionAndOrientation(self.robot, [0, 0, -5], [0, 0, 0, 1],
                                           physicsClientId=self.client)

    def rest_height(self, q: np.ndarray, x: float = 0.0, y: float = 0.0) -> float:
        """Body height at which the robot, in joint pose q, rests on the terrain at (x, y)."""
        c = self.client
        probe_z = 1.0
        self.reset_robot(q, (x, y, probe_z))
        lowest = min(pb.getAABB(self.robot, j, physicsClientId=c)[0][2]
                     for j in [-1] + list(range(pb.getNumJoints(self.robot, physicsClientId=c))))
        xs = np.linspace(x - 0.15, x + 0.15, 7)
        ys = np.linspace(y - 0.1, y + 0.1, 5)
        ground = float(self.terrain.height_at(*np.meshgrid(xs, ys)).max())
        return probe_z - lowest + ground + 1e-4

    def joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        st = pb.getJointStates(self.robot, self.joint_ids, physicsClientId=self.client)
        return (np.fromiter((s[0] for s in st), float, N_JOINTS),
                np.fromiter((s[1] for s in st), float, N_JOINTS))

    def base_pos_quat(self) -> tuple[tuple, tuple]:
        """True body position and quaternion xyzw as pybullet returns them (no velocities, no
        arrays): the per-tick ground truth of the evaluation."""
        return pb.getBasePositionAndOrientation(self.robot, physicsClientId=self.client)

    def base_pose(self) -> BasePose:
        c = self.client
        pos, quat = pb.getBasePositionAndOrientation(self.robot, physicsClientId=c)
        lin, ang = pb.getBaseVelocity(self.robot, physicsClientId=c)
        return BasePose(np.array(pos), np.array(quat), np.array(lin), np.array(ang))

    def _contacts(self) -> tuple:
        """The robot's contact points with the terrain at this physics step (one query a step,
        shared by foot_contacts and body_contact)."""
        if self._contacts_step != self.steps:
            self._contacts_cache = pb.getContactPoints(self.robot, self.terrain_id,
                                                       physicsClientId=self.client)
            self._contacts_step = self.steps
        return self._contacts_cache

    def foot_contacts(self) -> tuple[np.ndarray, np.ndarray]:
        """(4,) contact flags and (4, 3) ground reaction forces on the feet, world frame."""
        # per foot, in pybullet's contact order, the same float operations as numpy's
        # elementwise `f += fn * n; f += f1 * l1 + f2 * l2` (bit for bit), in plain floats
        acc = [[0.0, 0.0, 0.0] for _ in range(N_LEGS)]
        leg_of = self._leg_of_link
        for cp in self._contacts():
            i = leg_of.get(cp[3])
            if i is None:
                continue
            f = acc[i]
            fn, n, f1, l1, f2, l2 = cp[9], cp[7], cp[10], cp[11], cp[12], cp[13]
            for k in range(3):
                f[k] = f[k] + fn * n[k]
            for k in range(3):
                f[k] = f[k] + (f1 * l1[k] + f2 * l2[k])
        force = np.array(acc)
        return force[:, 2] > 0.05, force

    def body_contact(self) -> bool:
        """True when anything but a foot touches the terrain (a fall or a scrape)."""
        feet = self._leg_of_link
        return any(cp[3] not in feet for cp in self._contacts())

    # -- servo and stepping -------------------------------------------------------------------
    def set_servo(self, q_d, qd_d, kp, kd, tau_ff) -> None:
        self.q_d, self.qd_d, self.kp, self.kd, self.tau_ff = q_d, qd_d, kp, kd, tau_ff

    def step(self, n: int = 1) -> None:
        """Advance n physics steps with the servo applying its PD torque before each."""
        c = self.client
        for _ in range(n):
            q, qd = self.joint_state()
            tau, sat = self.limits.clip_torque_floats(
                (self.kp * (self.q_d - q) + self.kd * (self.qd_d - qd) + self.tau_ff).tolist())
            self.saturated_now = np.array(sat)
            if any(sat):
                self.saturated_steps += self.saturated_now
            self.tau = np.array(tau)
            pb.setJointMotorControlArray(self.robot, self.joint_ids, pb.TORQUE_CONTROL,
                                         forces=tau, physicsClientId=c)
            pb.stepSimulation(physicsClientId=c)
            self.steps += 1
        self.t = self.steps * self.dt
        lin = np.array(pb.getBaseVelocity(self.robot, physicsClientId=c)[0])
        self.lin_acc = (lin - self._prev_lin_vel) / (n * self.dt)
        self._prev_lin_vel = lin

    def close(self) -> None:
        if self.client is not None and self.client >= 0:
            try:
                pb.disconnect(physicsClientId=self.client)
            except pb.error:
                pass
            self.client = -1
