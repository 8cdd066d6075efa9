"""Stand-up behaviour: from the crouched rest pose to standing, hold, and back down.

Feet move vertically in the body frame along minimum-jerk profiles; joint targets come from IK,
joint velocity feed-forward from the Jacobian, and stance legs carry the body weight as
feed-forward torque (τ = −Jᵀ f with f = m g / 4 per foot, plus the torque that holds each leg's
own links up), within the motors' limits. Per tick this runs on the crawl's numba kernels
(control.kinematics), whose numpy references the tests hold them to.
"""
from __future__ import annotations

import numpy as np

from control.kinematics import (LITTLEDOG, LegGeometry, forward, geometry_array, leg_command_kernel,
                                leg_gravity_kernel, link_masses)
from control.trajectory import blend
from firmware_iface.messages import N_LEGS, JointCommand, JointLimits

GRAVITY = 9.81

# Crouched rest pose: legs folded, body low, weight on the feet. Front/hind mirrored.
REST_Q = np.array([0.1, 2.3, -3.0, -0.1, 2.3, -3.0, 0.1, -2.3, 3.0, -0.1, -2.3, 3.0])


def gains(kp3, kd3) -> tuple[np.ndarray, np.ndarray]:
    return np.tile(np.asarray(kp3, float), N_LEGS), np.tile(np.asarray(kd3, float), N_LEGS)


class StandUp:
    """rest → rise → hold → sit → done. `phase` names the current one.

    hold_s may be math.inf (a service): it then holds until `request_sit()`.
    """

    SETTLE_S = 0.3

    def __init__(self, body_height_m: float, stand_s: float, hold_s: float, sit_s: float,
                 kp3, kd3, mass_kg: float, gravity_comp: bool = True,
                 geo: LegGeometry = LITTLEDOG, limits: JointLimits | None = None):
        self.geo = geo
        self.g = geometry_array(geo)
        self.limits = JointLimits.littledog() if limits is None else limits
        self._m = link_masses()
        self._force = np.zeros((N_LEGS, 3))
        self._J, self._tmp = np.zeros((N_LEGS, 3, 3)), np.zeros((N_LEGS, 3))
        self._ok = np.zeros(N_LEGS, dtype=np.bool_)
        self.clamped = 0
        self.rest_feet = forward(REST_Q, geo)
        # Rise straight up: feet keep the rest pose's footprint, so nothing slides under friction.
        self.stand_feet = self.rest_feet.copy()
        self.stand_feet[:, 2] = -(body_height_m - geo.foot_radius_m)
        self.stand_s, self.hold_s, self.sit_s = stand_s, hold_s, sit_s
        self.kp, self.kd = gains(kp3, kd3)
        self.weight_per_foot_n = mass_kg * GRAVITY / N_LEGS if gravity_comp else 0.0
        self.t_start: float | None = None
        self.phase = "rest"
        self.done = False
        self.unreachable = 0
        self._sit_requested = False
        self._sit_t: float | None = None
        self._sit_from: np.ndarray | None = None

    def request_sit(self) -> None:
        """End the hold (or the rise, from wherever the feet are) now: sit down, then done.
        Safe from a signal handler: it only sets a flag that the next step() acts on."""
        self._sit_requested = True

    def sit_from(self, feet_body: np.ndarray, to_body: np.ndarray | None = None) -> None:
        """Sit down at the next step from feet_body (body frame: where another behaviour left the
        feet) to to_body (default: the rest pose), then done."""
        self._sit_requested = True
        self._sit_from = np.array(feet_body, float)
        if to_body is not None:
            self.rest_feet = np.array(to_body, float)

    def _feet(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        if self._sit_requested and self._sit_t is None and self._sit_from is not None:
            self._sit_t = t                  # sit_from: from where another behaviour left them
        if self._sit_requested and self._sit_t is None and not self.done:
            feet, _ = self._scheduled_feet(t)
            if self.phase in ("rest", "rise", "hold"):
                # lying still already: nothing to sit down from
                self._sit_t = t - self.sit_s if self.phase == "rest" else t
                self._sit_from = feet.copy()
        if self._sit_t is not None:
            u = t - self._sit_t
            if u < self.sit_s:
                self.phase = "sit"
                return blend(self._sit_from, self.rest_feet, u / self.sit_s, self.sit_s)
            self.phase = "done"
            self.done = True
            return self.rest_feet, np.zeros((N_LEGS, 3))
        return self._scheduled_feet(t)

    def _scheduled_feet(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        a, b, c = self.SETTLE_S, self.SETTLE_S + self.stand_s, self.SETTLE_S + self.stand_s + self.hold_s
        zero = np.zeros((N_LEGS, 3))
        if t < a:
            self.phase = "rest"
            return self.rest_feet, zero
        if t < b:
            self.phase = "rise"
            return blend(self.rest_feet, self.stand_feet, (t - a) / self.stand_s, self.stand_s)
        if t < c:
            self.phase = "hold"
            return self.stand_feet, zero
        if t < c + self.sit_s:
            self.phase = "sit"
            return blend(self.stand_feet, self.rest_feet, (t - c) / self.sit_s, self.sit_s)
        self.phase = "done"
        self.done = True
        return self.rest_feet, zero

    def step(self, state, t_s: float) -> JointCommand:
        if self.t_start is None:
            self.t_start = t_s
        t = t_s - self.t_start
        feet, feet_vel = self._feet(t)
        lim = self.limits
        q, qd, tau = np.empty(12), np.empty(12), np.empty(12)
        self._force[:, 2] = self.weight_per_foot_n
        self.clamped += leg_command_kernel(np.ascontiguousarray(feet, dtype=np.float64),
                                           np.ascontiguousarray(feet_vel, dtype=np.float64),
                                           self._force, self.g, lim.q_min, lim.q_max, lim.tau_max,
                                           lim.hip_motor_tau_max, q, qd, tau, self._J, self._tmp,
                                           self._ok)
        self.unreachable += int(N_LEGS - self._ok.sum())
        if self.weight_per_foot_n:
            leg_gravity_kernel(q, self.g, self._m, tau)
            np.clip(tau, -lim.tau_max, lim.tau_max, out=tau)
        return JointCommand(q=q, qd=qd, kp=self.kp.copy(), kd=self.kd.copy(), tau_ff=tau)

    @property
    def duration_s(self) -> float:
        return self.SETTLE_S + self.stand_s + self.hold_s + self.sit_s
