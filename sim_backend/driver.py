"""SimDriver: the RobotDriver transport for the pybullet world, with LittleDog's servo semantics.

Lockstep: the SimClock advances the world by exactly one control period per tick (`advance`).
Real time: `catch_up(deadline)` steps the world to the wall-clock deadline while the loop waits
for it (the WallClock's idle hook), as hardware moves on its own between ticks.

The simulated servos have no arming step: they follow commands from the open on. `disarm()`
makes them limp (no gains, no torque) until `arm()`, as a disarmed hub's are.
"""
from __future__ import annotations

import time

import numpy as np

from firmware_iface.driver import RobotDriver
from firmware_iface.messages import JointCommand, JointLimits, RobotState
from sim_backend.world import GRAVITY, SimWorld

ENCODER_RAD = 3.65e-5       # LittleDog encoder resolution
MAX_CATCHUP_STEPS = 50      # real-time mode: never step more than this per read (a stalled host)


class SimDriver(RobotDriver):
    link_name = "sim"
    TEXT = {**RobotDriver.TEXT, "armed": None}

    def __init__(self, world: SimWorld, read_timeout_s: float = 0.05,
                 limits: JointLimits | None = None):
        super().__init__(limits or world.limits, read_timeout_s)
        self.world = world
        self._t0_wall = 0.0
        self._t0_sim = 0.0

    def _connect(self) -> None:
        self._t0_wall = time.perf_counter()
        self._t0_sim = self.world.t

    def advance(self, dt_s: float) -> None:
        """Lockstep hook: advance the physics by dt_s (a whole number of physics steps)."""
        self.world.step(int(round(dt_s * self.world.physics_hz)))

    def catch_up(self, wall_deadline_s: float) -> None:
        """Real-time hook: step the world to the sim time matching a perf_counter deadline."""
        w = self.world
        if not self.is_open:
            return
        behind = (wall_deadline_s - self._t0_wall) - (w.t - self._t0_sim)
        n = int(round(behind * w.physics_hz))
        if n > 0:
            w.step(min(n, MAX_CATCHUP_STEPS))

    def _read(self, timeout_s: float) -> RobotState | None:
        w = self.world
        q, qd = w.joint_state()
        q = np.round(q / ENCODER_RAD) * ENCODER_RAD
        contact, force_world = w.foot_contacts()
        base = w.base_pose()
        R = base.matrix[:3, :3]
        return RobotState(
            t_s=w.t, q=q, qd=qd, tau=w.tau.copy(), foot_contact=contact,
            foot_force=force_world @ R,
            imu_quat_xyzw=base.quat_xyzw, imu_gyro=R.T @ base.ang_vel,
            imu_accel=R.T @ (w.lin_acc + np.array([0.0, 0.0, GRAVITY])))

    def _write(self, cmd: JointCommand) -> None:
        if not self.armed:
            zero = np.zeros(len(cmd.q))
            self.world.set_servo(np.array(cmd.q, float), zero, zero, zero, zero)
            return
        self.world.set_servo(np.array(cmd.q, float), np.array(cmd.qd, float),
                             np.array(cmd.kp, float), np.array(cmd.kd, float),
                             np.array(cmd.tau_ff, float))
