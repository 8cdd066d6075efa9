"""LittleDog leg kinematics: forward, analytic inverse and foot Jacobians, vectorised over legs.

Chain per leg: hip roll about body x at the hip, then a lateral offset to the hip pitch joint
(about y), an upper leg straight down, a knee (about y) and a lower leg slanted toward the body
centre (front feet −x, hind feet +x from the knee). All positions are in the body frame, metres.
"""
from __future__ import annotations

import numba as nb
import numpy as np

from firmware_iface.messages import N_LEGS
from firmware_iface.robot import BODY, LITTLEDOG, BodyParams, LegGeometry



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


def knee_positions(leg: int, foot_body: np.ndarray, geo: LegGeometry = LITTLEDOG) -> tuple[np.ndarray, np.ndarray]:
    """Knee positions (N, 3) of one leg for N body-frame foot positions (N, 3), and a reachable mask.

    Same solution branch as `inverse`; the planner uses it to check that the shank (knee to
    foot) clears the terrain.
    """
    p = np.asarray(foot_body, float).reshape(-1, 3) - geo.hips[leg]
    sx, sy = geo.sx[leg], geo.sy[leg]
    px, py, pz = p[:, 0], p[:, 1], p[:, 2]
    d = sy * geo.pitch_offset_y_m
    r = np.hypot(py, pz)
    ok = r > abs(d)
    q0 = np.arctan2(pz, py) + np.arccos(np.clip(d / np.maximum(r, 1e-12), -1.0, 1.0))
    zr = -np.sqrt(np.maximum(r * r - d * d, 0.0))
    L1, L2 = geo.upper_m, geo.lower_m
    cc = (px * px + zr * zr - L1 * L1 - L2 * L2) / (2 * L1 * L2)
    ok &= np.abs(cc) <= 1.0
    c = -sx * np.arccos(np.clip(cc, -1.0, 1.0))
    q1 = np.arctan2(-px, -zr) - np.arctan2(L2 * np.sin(c), L1 + L2 * np.cos(c))
    kx, kz = -L1 * np.sin(q1), -L1 * np.cos(q1)
    c0, s0 = np.cos(q0), np.sin(q0)
    knee = np.stack([kx, c0 * d - s0 * kz, s0 * d + c0 * kz], axis=1) + geo.hips[leg]
    return knee, ok


def com_body(feet_body: np.ndarray, geo: LegGeometry = LITTLEDOG, body: BodyParams = BODY) -> np.ndarray:
    """Whole-robot centre of mass (3,) in the body frame, from the feet (4, 3).

    Each leg's links are lumped on the hip-to-foot line at the mass-weighted fraction of their
    centres (hip at 0, upper leg at about 1/4, shank at about 3/4); the body's own COM is its origin.
    """
    leg_m = body.hip_mass_kg + body.upper_mass_kg + body.lower_mass_kg + body.foot_mass_kg
    frac = (0.25 * body.upper_mass_kg + 0.75 * body.lower_mass_kg + body.foot_mass_kg) / leg_m
    rel = np.asarray(feet_body, float).reshape(N_LEGS, 3) - geo.hips
    return leg_m * frac * rel.sum(axis=0) / body.total_mass_kg


def com_feet_gain(body: BodyParams = BODY) -> float:
    """d COM / d body position with the feet fixed in the world: 1 − (this) of the body's motion
    reaches the COM, because the legs' mass trails behind (from com_body's lumped legs)."""
    leg_m = body.hip_mass_kg + body.upper_mass_kg + body.lower_mass_kg + body.foot_mass_kg
    frac = (0.25 * body.upper_mass_kg + 0.75 * body.lower_mass_kg + body.foot_mass_kg) / leg_m
    return N_LEGS * leg_m * frac / body.total_mass_kg


def stance_torques(q: np.ndarray, foot_force_body: np.ndarray,
                   geo: LegGeometry = LITTLEDOG) -> np.ndarray:
    """Joint torques (12,) that make each foot push on the ground with −foot_force_body (4, 3).

    foot_force_body is the ground reaction on each foot (up is +z when level); the legs must
    produce τ = −Jᵀ f for the body to be carried.
    """
    J = jacobian(q, geo)
    f = np.asarray(foot_force_body, dtype=float).reshape(N_LEGS, 3)
    return -np.einsum("lij,li->lj", J, f).reshape(-1)


# -- per-tick kernels ----------------------------------------------------------------------------
# The functions above are the vectorised numpy reference; the 500 Hz tick uses these scalar numba
# kernels instead, because numpy's per-call overhead on (4, 3) arrays costs more than the maths.

def geometry_array(geo: LegGeometry = LITTLEDOG) -> np.ndarray:
    """Leg geometry as the flat float array the kernels take."""
    return np.array([geo.hip_x_m, geo.hip_y_m, geo.pitch_offset_y_m, geo.upper_m, geo.lower_m,
                     float(np.arctan2(geo.lower_dx_m, geo.lower_dz_m))])


@nb.njit(cache=True)
def _leg_plane(q, g, i):
    """Leg i's chain in its rolled plane: (pitch offset d, cos and sin of roll, knee x, z,
    foot x, z), x forward and z down the leg from the hip pitch joint."""
    sx = 1.0 if i < 2 else -1.0
    sy = 1.0 if i % 2 == 0 else -1.0
    d, L1, L2, beta = sy * g[2], g[3], g[4], sx * g[5]
    q0, q1, q2 = q[3 * i], q[3 * i + 1], q[3 * i + 2]
    b = q1 + q2 + beta
    kx, kz = -L1 * np.sin(q1), -L1 * np.cos(q1)
    return d, np.cos(q0), np.sin(q0), kx, kz, kx - L2 * np.sin(b), kz - L2 * np.cos(b)


@nb.njit(cache=True)
def fk_jac_kernel(q, g, feet, J):
    """Feet (4, 3) and Jacobians (4, 3, 3) in the body frame for q (12,); fills the outputs."""
    for i in range(4):
        hx = (1.0 if i < 2 else -1.0) * g[0]
        hy = (1.0 if i % 2 == 0 else -1.0) * g[1]
        d, c0, s0, kx, kz, fx, fz = _leg_plane(q, g, i)
        # foot relative to the hip roll joint, rolled
        vx, vy, vz = fx, c0 * d - s0 * fz, s0 * d + c0 * fz
        feet[i, 0], feet[i, 1], feet[i, 2] = hx + vx, hy + vy, vz
        # roll axis x × (foot − hip)
        J[i, 0, 0], J[i, 1, 0], J[i, 2, 0] = 0.0, -vz, vy
        # pitch axis a = (0, c0, s0); foot − pitch origin = v − (0, c0 d, s0 d)
        wx, wy, wz = vx, vy - c0 * d, vz - s0 * d
        J[i, 0, 1], J[i, 1, 1], J[i, 2, 1] = c0 * wz - s0 * wy, s0 * wx, -c0 * wx
        # knee: foot − knee = rolled (fx − kx, 0, fz − kz)
        ux, uz = fx - kx, fz - kz
        ex, ey, ez = ux, -s0 * uz, c0 * uz
        J[i, 0, 2], J[i, 1, 2], J[i, 2, 2] = c0 * ez - s0 * ey, s0 * ex, -c0 * ex


@nb.njit(cache=True)
def ik_kernel(feet, g, q, ok):
    """Joint angles q (12,) for body-frame feet (4, 3), knees bent like HOME_Q; ok (4,) reachable."""
    for i in range(4):
        sx = 1.0 if i < 2 else -1.0
        sy = 1.0 if i % 2 == 0 else -1.0
        px, py, pz = feet[i, 0] - sx * g[0], feet[i, 1] - sy * g[1], feet[i, 2]
        d, L1, L2, beta = sy * g[2], g[3], g[4], sx * g[5]
        r = np.sqrt(py * py + pz * pz)
        good = r > abs(d)
        ca = d / max(r, 1e-12)
        ca = min(max(ca, -1.0), 1.0)
        q0 = np.arctan2(pz, py) + np.arccos(ca)
        q0 = (q0 + np.pi) % (2 * np.pi) - np.pi
        zr = -np.sqrt(max(r * r - d * d, 0.0))
        cc = (px * px + zr * zr - L1 * L1 - L2 * L2) / (2 * L1 * L2)
        if abs(cc) > 1.0:
            good = False
        c = -sx * np.arccos(min(max(cc, -1.0), 1.0))
        A, B = L1 + L2 * np.cos(c), L2 * np.sin(c)
        q[3 * i] = q0
        q[3 * i + 1] = np.arctan2(-px, -zr) - np.arctan2(B, A)
        q[3 * i + 2] = c - beta
        ok[i] = good


@nb.njit(cache=True)
def leg_command_kernel(feet, feet_vel, force, g, q_min, q_max, tau_max, hip_motor_max, q, qd, tau,
                       J, tmp_feet, ok):
    """IK, joint velocity from the Jacobian and τ = −Jᵀ f, clamped to limits.

    feet, feet_vel, force: (4, 3) body frame (force = ground reaction on the foot). Torques are
    clamped per joint to tau_max and, when hip_motor_max > 0, to the hip's differential motor
    pair (roll = a − b, pitch = a + b, |a|, |b| ≤ hip_motor_max). Fills q, qd, tau (12,) and
    ok (4,); returns how many joint values were clamped (limits or torque).
    """
    ik_kernel(feet, g, q, ok)
    clamped = 0
    for k in range(12):
        if q[k] < q_min[k]:
            q[k] = q_min[k]
            clamped += 1
        elif q[k] > q_max[k]:
            q[k] = q_max[k]
            clamped += 1
    fk_jac_kernel(q, g, tmp_feet, J)
    for i in range(4):
        a, b, c = J[i, 0, 0], J[i, 0, 1], J[i, 0, 2]
        d, e, f = J[i, 1, 0], J[i, 1, 1], J[i, 1, 2]
        gg, h, k = J[i, 2, 0], J[i, 2, 1], J[i, 2, 2]
        det = a * (e * k - f * h) - b * (d * k - f * gg) + c * (d * h - e * gg)
        vx, vy, vz = feet_vel[i, 0], feet_vel[i, 1], feet_vel[i, 2]
        if abs(det) > 1e-9:
            # Cramer's rule for J qd = v
            qd[3 * i] = (vx * (e * k - f * h) - b * (vy * k - f * vz) + c * (vy * h - e * vz)) / det
            qd[3 * i + 1] = (a * (vy * k - f * vz) - vx * (d * k - f * gg) + c * (d * vz - vy * gg)) / det
            qd[3 * i + 2] = (a * (e * vz - vy * h) - b * (d * vz - vy * gg) + vx * (d * h - e * gg)) / det
        else:
            qd[3 * i] = 0.0
            qd[3 * i + 1] = 0.0
            qd[3 * i + 2] = 0.0
        fx, fy, fz = force[i, 0], force[i, 1], force[i, 2]
        for j in range(3):
            t = -(J[i, 0, j] * fx + J[i, 1, j] * fy + J[i, 2, j] * fz)
            lim = tau_max[3 * i + j]
            if t > lim:
                t = lim
                clamped += 1
            elif t < -lim:
                t = -lim
                clamped += 1
            tau[3 * i + j] = t
        if hip_motor_max > 0.0:
            r, p = tau[3 * i], tau[3 * i + 1]
            a, b = 0.5 * (p + r), 0.5 * (p - r)
            ac = min(max(a, -hip_motor_max), hip_motor_max)
            bc = min(max(b, -hip_motor_max), hip_motor_max)
            if ac != a or bc != b:
                tau[3 * i] = ac - bc
                tau[3 * i + 1] = ac + bc
                clamped += 1
    return clamped


def link_masses(body: BodyParams = BODY) -> np.ndarray:
    """(hip, upper, lower + foot) masses (kg), as leg_gravity_kernel takes them."""
    return np.array([body.hip_mass_kg, body.upper_mass_kg, body.lower_mass_kg + body.foot_mass_kg])


@nb.njit(cache=True)
def leg_gravity_kernel(q, g, m, tau):
    """Adds to tau (12,) the torques holding each leg's links up, body level (the per-tick form
    of control.statics.leg_gravity_torques; m from link_masses)."""
    G = 9.81
    for i in range(4):
        d, c0, s0, kx, kz, fx, fz = _leg_plane(q, g, i)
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


def warm_kernels() -> None:
    """Compile (or load from cache) this module's per-tick kernels before a control loop starts
    (registered in runtime.warmup with control.body's, control.estimator's and the planner's)."""
    g = geometry_array()
    feet = forward(HOME_Q)
    q, qd, tau = np.zeros(12), np.zeros(12), np.zeros(12)
    J, tmp = np.zeros((4, 3, 3)), np.zeros((4, 3))
    ok = np.zeros(4, dtype=np.bool_)
    lim = np.full(12, 10.0)
    leg_command_kernel(feet, np.zeros((4, 3)), np.zeros((4, 3)), g, -lim, lim, lim, 0.7, q, qd, tau,
                       J, tmp, ok)
    leg_gravity_kernel(q, g, link_masses(), tau)
    fk_jac_kernel(q, g, tmp, J)        # the crawl's measured feet; inside the leg command it is inlined
