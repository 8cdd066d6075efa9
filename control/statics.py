"""Static joint torques: what each leg's motors must give to hold the leg's own links up.

Added to the stance torques (−Jᵀ f of the ground reaction), this makes the feed-forward carry the
whole robot, so the PD loop only corrects errors instead of holding weight with a steady offset.
This is the numpy reference; the tick runs control.kinematics.leg_gravity_kernel.
"""
from __future__ import annotations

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
