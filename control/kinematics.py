"""LittleDog leg kinematics: forward, analytic inverse and foot Jacobians, vectorised over legs.

Chain per leg: hip roll about body x at the hip, then a lateral offset to the hip pitch joint
(about y), an upper leg straight down, a knee (about y) and a lower leg slanted toward the body
centre (front feet −x, hind feet +x from the knee). All positions are in the body frame, metres.
"""
from __future__ import annotations

import numpy as np

from firmware_iface.messages import N_LEGS
from firmware_iface.robot import LITTLEDOG, LegGeometry



# Home pose: roll out, front knees back, hind knees forward (mirrored).
HOME_Q = np.array([0.1, 1.0, -1.55, -0.1, 1.0, -1.55, 0.1, -1.0, 1.55, -0.1, -1.0, 1.55])


def _legs(q: np.ndarray) -> np.ndarray:
    return np.asarray(q, dtype=float).reshape(N_LEGS, 3)


def forward(q: np.ndarray, geo: LegGeometry = LITTLEDOG) -> np.ndarray:
    """Foot centres (4, 3) in the body frame for joint angles q (12,)."""
    return _chain(q, geo)[0]


def _chain(q: np.ndarray, geo: LegGeometry):
    ql = _legs(q)
    q0, q1, q2 = ql[:, 0], ql[:, 1], ql[:, 2]
    c0, s0 = np.cos(q0), np.sin(q0)
    d = geo.sy * geo.pitch_offset_y_m
    # planar chain in the rolled leg plane: x forward, z down the leg
    a = q1
    b = q1 + q2 + geo.beta
    knee_x = -geo.upper_m * np.sin(a)
    knee_z = -geo.upper_m * np.cos(a)
    foot_x = knee_x - geo.lower_m * np.sin(b)
    foot_z = knee_z - geo.lower_m * np.cos(b)

    def roll(x, y, z):  # R_x(q0) applied to rolled-frame points
        return np.stack([x, c0 * y - s0 * z, s0 * y + c0 * z], axis=1)

    hips = geo.hips
    o_pitch = hips + roll(np.zeros(N_LEGS), d, np.zeros(N_LEGS))
    o_knee = hips + roll(knee_x, d, knee_z)
    foot = hips + roll(foot_x, d, foot_z)
    return foot, hips, o_pitch, o_knee, c0, s0


def jacobian(q: np.ndarray, geo: LegGeometry = LITTLEDOG) -> np.ndarray:
    """(4, 3, 3) d foot_body / d (roll, pitch, knee) per leg."""
    foot, hips, o_pitch, o_knee, c0, s0 = _chain(q, geo)
    ax_roll = np.tile([1.0, 0.0, 0.0], (N_LEGS, 1))
    ax_pitch = np.stack([np.zeros(N_LEGS), c0, s0], axis=1)   # R_x(q0) · ŷ
    J = np.empty((N_LEGS, 3, 3))
    J[:, :, 0] = np.cross(ax_roll, foot - hips)
    J[:, :, 1] = np.cross(ax_pitch, foot - o_pitch)
    J[:, :, 2] = np.cross(ax_pitch, foot - o_knee)
    return J


def inverse(foot_body: np.ndarray, geo: LegGeometry = LITTLEDOG) -> tuple[np.ndarray, np.ndarray]:
    """Joint angles (12,) placing the feet at foot_body (4, 3); also a (4,) reachable mask.

    Knees bend like the home pose (front knees negative, hind positive). Unreachable targets get
    the nearest configuration on the workspace boundary and reachable=False.
    """
    p = np.asarray(foot_body, dtype=float).reshape(N_LEGS, 3) - geo.hips
    px, py, pz = p[:, 0], p[:, 1], p[:, 2]
    d = geo.sy * geo.pitch_offset_y_m
    r = np.hypot(py, pz)
    ok = r > np.abs(d)
    cos_arg = np.clip(d / np.maximum(r, 1e-12), -1.0, 1.0)
    q0 = np.arctan2(pz, py) + np.arccos(cos_arg)
    q0 = (q0 + np.pi) % (2 * np.pi) - np.pi
    zr = -np.sqrt(np.maximum(r * r - d * d, 0.0))
    L1, L2 = geo.upper_m, geo.lower_m
    D2 = px * px + zr * zr
    cc = (D2 - L1 * L1 - L2 * L2) / (2 * L1 * L2)
    ok &= np.abs(cc) <= 1.0
    c = -geo.sx * np.arccos(np.clip(cc, -1.0, 1.0))
    q2 = c - geo.beta
    A = L1 + L2 * np.cos(c)
    B = L2 * np.sin(c)
    q1 = np.arctan2(-px, -zr) - np.arctan2(B, A)
    q = np.stack([q0, q1, q2], axis=1).reshape(-1)
    return q, ok


def stance_torques(q: np.ndarray, foot_force_body: np.ndarray,
                   geo: LegGeometry = LITTLEDOG) -> np.ndarray:
    """Joint torques (12,) that make each foot push on the ground with −foot_force_body (4, 3).

    foot_force_body is the ground reaction on each foot (up is +z when level); the legs must
    produce τ = −Jᵀ f for the body to be carried.
    """
    J = jacobian(q, geo)
    f = np.asarray(foot_force_body, dtype=float).reshape(N_LEGS, 3)
    return -np.einsum("lij,li->lj", J, f).reshape(-1)
