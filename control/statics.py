"""Static joint torques: what each leg's motors must give to hold the leg's own links up.

Added to the stance torques (−Jᵀ f of the ground reaction), this makes the feed-forward carry the
whole robot, so the PD loop only corrects errors instead of holding weight with a steady offset.
"""
from __future__ import annotations

import numba as nb
import numpy as np

from control.kinematics import _chain
from firmware_iface.robot import BODY, LITTLEDOG, BodyParams, LegGeometry

GRAVITY = 9.81


def leg_gravity_torques(q: np.ndarray, geo: LegGeometry = LITTLEDOG, body: BodyParams = BODY,
                        up_body: np.ndarray | None = None) -> np.ndarray:
    """(12,) torques holding the hip, upper, lower and foot masses against gravity.

    `up_body` is the world up direction in the body frame (default: body level).
    """
    foot, hips, o_pitch, o_knee, c0, s0 = _chain(q, geo)
    up = np.array([0.0, 0.0, 1.0]) if up_body is None else np.asarray(up_body, float)
    weight_dir = -up * GRAVITY
    ax_roll = np.array([1.0, 0.0, 0.0])
    ax_pitch = np.stack([np.zeros(4), c0, s0], axis=1)
    hip_com = 0.5 * (hips + o_pitch)
    upper_com = 0.5 * (o_pitch + o_knee)
    lower_com = 0.5 * (o_knee + foot)
    m_hip, m_up, m_low = body.hip_mass_kg, body.upper_mass_kg, body.lower_mass_kg + body.foot_mass_kg
    # gravity moment of everything below each joint, about that joint's axis
    below_knee = m_low * (lower_com - o_knee)
    below_pitch = m_up * (upper_com - o_pitch) + m_low * (lower_com - o_pitch)
    below_roll = (m_hip * (hip_com - hips) + m_up * (upper_com - hips) + m_low * (lower_com - hips))
    tau = np.empty((4, 3))
    tau[:, 0] = -np.cross(ax_roll, below_roll) @ weight_dir
    tau[:, 1] = -np.einsum("li,li->l", np.cross(ax_pitch, below_pitch), np.broadcast_to(weight_dir, (4, 3)))
    tau[:, 2] = -np.einsum("li,li->l", np.cross(ax_pitch, below_knee), np.broadcast_to(weight_dir, (4, 3)))
    return tau.reshape(-1)


def link_masses(body: BodyParams = BODY) -> np.ndarray:
    """(hip, upper, lower + foot) masses (kg), as leg_gravity_kernel takes them."""
    return np.array([body.hip_mass_kg, body.upper_mass_kg, body.lower_mass_kg + body.foot_mass_kg])


@nb.njit(cache=True)
def leg_gravity_kernel(q, g, m, tau):
    """Adds to tau (12,) the torques holding each leg's links up, body level (the per-tick form
    of leg_gravity_torques; g from kinematics.geometry_array, m from link_masses)."""
    G = 9.81
    for i in range(4):
        sx = 1.0 if i < 2 else -1.0
        sy = 1.0 if i % 2 == 0 else -1.0
        d, L1, L2, beta = sy * g[2], g[3], g[4], sx * g[5]
        q0, q1, q2 = q[3 * i], q[3 * i + 1], q[3 * i + 2]
        c0, s0 = np.cos(q0), np.sin(q0)
        b = q1 + q2 + beta
        kx, kz = -L1 * np.sin(q1), -L1 * np.cos(q1)
        fx, fz = kx - L2 * np.sin(b), kz - L2 * np.cos(b)
        # joint origins relative to the hip roll joint (x and y are what the moments need)
        py = c0 * d
        ky = c0 * d - s0 * kz
        fy = c0 * d - s0 * fz
        hip_cy, up_cx, up_cy = 0.5 * py, 0.5 * kx, 0.5 * (py + ky)
        lo_cx, lo_cy = 0.5 * (kx + fx), 0.5 * (ky + fy)
        # moments of the masses below each joint: roll needs y about the hip, pitch and knee x
        by_roll = m[0] * hip_cy + m[1] * up_cy + m[2] * lo_cy
        bx_pitch = m[1] * up_cx + m[2] * lo_cx
        bx_knee = m[2] * (lo_cx - kx)
        tau[3 * i] += G * by_roll
        tau[3 * i + 1] += -G * c0 * bx_pitch
        tau[3 * i + 2] += -G * c0 * bx_knee


def warmup() -> None:
    from control.kinematics import HOME_Q, geometry_array
    leg_gravity_kernel(HOME_Q.copy(), geometry_array(), link_masses(), np.zeros(12))
