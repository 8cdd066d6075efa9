"""Body and COG trajectory of the static crawl: support polygons, COG targets, body pose, load split.

All positions are world frame (x forward, y left, z up). The COG must sit inside the support
triangle of the three stance feet, a margin in from every edge, before a leg may lift; body height
and pitch follow the feet so the legs keep their working range over uneven ground.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from control.trajectory import min_jerk

GRAVITY = 9.81


def support_margin(p_xy, tri_xy: np.ndarray) -> float:
    """Signed distance (m) of point p from the edges of a triangle (3, 2): > 0 inside."""
    px, py = float(p_xy[0]), float(p_xy[1])
    t = tri_xy
    # orientation so that inside is to the left of every edge
    area2 = (t[1, 0] - t[0, 0]) * (t[2, 1] - t[0, 1]) - (t[1, 1] - t[0, 1]) * (t[2, 0] - t[0, 0])
    s = 1.0 if area2 >= 0 else -1.0
    best = math.inf
    for a in range(3):
        b = (a + 1) % 3
        ex, ey = t[b, 0] - t[a, 0], t[b, 1] - t[a, 1]
        n = math.hypot(ex, ey)
        if n < 1e-12:
            return -math.inf
        d = s * (ex * (py - t[a, 1]) - ey * (px - t[a, 0])) / n
        best = min(best, d)
    return best


def support_margins(p_xy: np.ndarray, tri_xy: np.ndarray) -> np.ndarray:
    """support_margin for many points (n, 2) at once: (n,)."""
    p = np.asarray(p_xy, float)
    t = np.asarray(tri_xy, float)
    area2 = (t[1, 0] - t[0, 0]) * (t[2, 1] - t[0, 1]) - (t[1, 1] - t[0, 1]) * (t[2, 0] - t[0, 0])
    s = 1.0 if area2 >= 0 else -1.0
    e = np.roll(t, -1, axis=0) - t                                   # (3, 2) edges a -> b
    n = np.hypot(e[:, 0], e[:, 1])
    if (n < 1e-12).any():
        return np.full(len(p), -math.inf)
    d = s * (e[None, :, 0] * (p[:, None, 1] - t[None, :, 1])
             - e[None, :, 1] * (p[:, None, 0] - t[None, :, 0])) / n[None, :]
    return d.min(axis=1)


def inradius(tri_xy: np.ndarray) -> float:
    """Radius of the largest circle inside the triangle (m)."""
    t = tri_xy
    a = math.dist(t[1], t[2])
    b = math.dist(t[0], t[2])
    c = math.dist(t[0], t[1])
    area = 0.5 * abs((t[1, 0] - t[0, 0]) * (t[2, 1] - t[0, 1]) - (t[1, 1] - t[0, 1]) * (t[2, 0] - t[0, 0]))
    per = a + b + c
    return 2 * area / per if per > 0 else 0.0


def incentre(tri_xy: np.ndarray) -> np.ndarray:
    t = tri_xy
    a = math.dist(t[1], t[2])
    b = math.dist(t[0], t[2])
    c = math.dist(t[0], t[1])
    w = np.array([a, b, c])
    return (w[:, None] * t).sum(axis=0) / w.sum()


def inset_triangle(tri_xy: np.ndarray, margin_m: float) -> np.ndarray | None:
    """The triangle shrunk by margin_m toward its incentre (each edge moves in by the margin).

    None when the triangle is too small to hold a point margin_m from every edge.
    """
    r = inradius(tri_xy)
    if r <= margin_m:
        return None
    ic = incentre(tri_xy)
    return ic + (tri_xy - ic) * ((r - margin_m) / r)


def project_to_triangle(p_xy, tri_xy: np.ndarray) -> np.ndarray:
    """Closest point of a triangle (3, 2) to p."""
    p = np.asarray(p_xy, float)
    if support_margin(p, tri_xy) >= 0:
        return p.copy()
    best, best_d = None, math.inf
    for a in range(3):
        u, v = tri_xy[a], tri_xy[(a + 1) % 3]
        e = v - u
        s = float(np.clip(np.dot(p - u, e) / max(np.dot(e, e), 1e-18), 0.0, 1.0))
        c = u + s * e
        d = float(np.dot(p - c, p - c))
        if d < best_d:
            best, best_d = c, d
    return best


def cog_target(stance_xy: np.ndarray, desired_xy, margin_m: float) -> np.ndarray | None:
    """The point nearest desired_xy that is margin_m inside the stance triangle (3, 2), or None."""
    inner = inset_triangle(stance_xy, margin_m)
    if inner is None:
        return None
    return project_to_triangle(desired_xy, inner)


def clip_convex(poly_xy: np.ndarray, clip_xy: np.ndarray) -> np.ndarray:
    """The part of convex polygon poly (n, 2) inside convex polygon clip (m, 2), either winding
    (Sutherland–Hodgman); (0, 2) when they do not overlap."""
    def area2(q):
        return float(np.sum(q[:, 0] * np.roll(q[:, 1], -1) - np.roll(q[:, 0], -1) * q[:, 1]))
    c = np.asarray(clip_xy, float)
    sign = 1.0 if area2(c) >= 0 else -1.0
    out = [tuple(v) for v in np.asarray(poly_xy, float)]
    for a in range(len(c)):
        ax, ay = c[a]
        bx, by = c[(a + 1) % len(c)]

        def side(v):
            return sign * ((bx - ax) * (v[1] - ay) - (by - ay) * (v[0] - ax))
        inp, out = out, []
        for i, v in enumerate(inp):
            w = inp[(i + 1) % len(inp)]
            sv, sw = side(v), side(w)
            if sv >= 0:
                out.append(v)
            if (sv >= 0) != (sw >= 0):
                f = sv / (sv - sw)
                out.append((v[0] + f * (w[0] - v[0]), v[1] + f * (w[1] - v[1])))
        if not out:
            return np.zeros((0, 2))
    return np.array(out)


def nearest_in_polygon(p_xy, poly_xy: np.ndarray) -> np.ndarray:
    """Closest point of a convex polygon (n ≥ 3, 2) to p (p itself when inside)."""
    p = np.asarray(p_xy, float)
    q = np.asarray(poly_xy, float)
    n = len(q)
    sign = 1.0 if np.sum(q[:, 0] * np.roll(q[:, 1], -1) - np.roll(q[:, 0], -1) * q[:, 1]) >= 0 else -1.0
    inside = True
    best, best_d = p, math.inf
    for a in range(n):
        u, v = q[a], q[(a + 1) % n]
        e = v - u
        if sign * (e[0] * (p[1] - u[1]) - e[1] * (p[0] - u[0])) < 0:
            inside = False
        s = float(np.clip(np.dot(p - u, e) / max(np.dot(e, e), 1e-18), 0.0, 1.0))
        c = u + s * e
        d = float(np.dot(p - c, p - c))
        if d < best_d:
            best, best_d = c, d
    return p.copy() if inside else best


HIP_X_M = np.array([0.101, 0.101, -0.101, -0.101])   # hip x in the body frame, leg order
HIP_ABOVE_LOWEST_MAX_M = 0.15   # the lowest foot must stay within the legs' reach
HIP_ABOVE_HIGHEST_MIN_M = 0.085  # the highest foot must leave the knee room to bend


def hip_height(ground_mean, ground_min, ground_max, body_height_m: float):
    """Body z over ground: body_height_m above the mean, kept within reach of the lowest foot
    and clear of the highest (works elementwise on arrays)."""
    z = np.minimum(ground_mean + body_height_m, ground_min + HIP_ABOVE_LOWEST_MAX_M)
    return np.maximum(z, ground_max + HIP_ABOVE_HIGHEST_MIN_M)


def leveled_ground(feet_world: np.ndarray, foot_radius_m: float, pitch, roll) -> np.ndarray:
    """Ground height under each foot (…, 4) as a pitched and rolled body's legs see it.

    A nose-down body carries its front hips lower (hip x · sin pitch); a rolled one sees the
    feet on its low side as if higher, by their lateral offset from the feet's middle ·
    tan roll. With the roll along the feet's side-to-side slope every leg reaches equally far
    down its body axis. feet (…, 4, 3); pitch and roll scalars or (…,) arrays.
    """
    f = np.asarray(feet_world, float)
    pitch = np.asarray(pitch, float)[..., None]
    roll = np.asarray(roll, float)[..., None]
    lateral = f[..., 1] - f[..., 1].mean(axis=-1, keepdims=True)
    return f[..., 2] - foot_radius_m + HIP_X_M * np.sin(pitch) - lateral * np.tan(roll)


def _span4(g: np.ndarray) -> np.ndarray:
    """max − min over the last axis of (N, 4), column by column (a reduction over an axis of 4
    is slow in numpy, and the beam asks for thousands)."""
    hi = np.maximum(np.maximum(g[:, 0], g[:, 1]), np.maximum(g[:, 2], g[:, 3]))
    lo = np.minimum(np.minimum(g[:, 0], g[:, 1]), np.minimum(g[:, 2], g[:, 3]))
    return hi - lo


# the body rolls once the feet's heights span more than this (the legs' comfortable range,
# short of the 6.5 cm between HIP_ABOVE_HIGHEST_MIN_M and HIP_ABOVE_LOWEST_MAX_M)
ROLL_SPAN_M = 0.05
ROLL_FRACTIONS = np.linspace(0.0, 1.0, 9)


def body_pose_from_feet(feet_world: np.ndarray, body_height_m: float, foot_radius_m: float,
                        max_pitch_rad: float = 0.3, max_roll_rad: float = 0.0
                        ) -> tuple[float, float, float]:
    """Body height z (m), pitch (rad, + is nose down) and roll (rad, + is left side up) that
    follow the ground under the feet.

    The hips ride body_height_m above the mean contact height (within reach of the lowest foot);
    pitch matches the front-to-hind slope of the feet and roll the left-to-right slope, each
    limited so the legs keep their range. A level body over feet at very different heights
    side to side cannot reach the low foot without jamming the knee of the high one.
    """
    z, pitch, roll = body_pose_from_feet_many(np.asarray(feet_world, float)[None], body_height_m,
                                              foot_radius_m, max_pitch_rad, max_roll_rad)
    return float(z[0]), float(pitch[0]), float(roll[0])


def body_pose_from_feet_many(feet_world: np.ndarray, body_height_m: float, foot_radius_m: float,
                             max_pitch_rad: float = 0.3, max_roll_rad: float = 0.0
                             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """body_pose_from_feet for N stances at once: feet (N, 4, 3) -> z, pitch, roll (N,)."""
    ground = feet_world[..., 2] - foot_radius_m
    front = 0.5 * (ground[:, 0] + ground[:, 1])
    hind = 0.5 * (ground[:, 2] + ground[:, 3])
    dx = 0.5 * (feet_world[:, 0, 0] + feet_world[:, 1, 0]) - 0.5 * (feet_world[:, 2, 0] + feet_world[:, 3, 0])
    pitch = np.clip(-np.arctan2(front - hind, np.maximum(dx, 0.05)), -max_pitch_rad, max_pitch_rad)
    if max_roll_rad > 0.0:
        left = 0.5 * (ground[:, 0] + ground[:, 2])
        right = 0.5 * (ground[:, 1] + ground[:, 3])
        dy = 0.5 * (feet_world[:, 0, 1] + feet_world[:, 2, 1]) - 0.5 * (feet_world[:, 1, 1] + feet_world[:, 3, 1])
        full = np.clip(np.arctan2(left - right, np.maximum(dy, 0.05)), -max_roll_rad, max_roll_rad)
        # Roll only as far as the legs need: the least fraction of the side-to-side slope that
        # brings the feet's height span (as the legs see it) within ROLL_SPAN_M. A rolled
        # body on ground the legs can span level only moves its COM about for nothing.
        level = leveled_ground(feet_world, foot_radius_m, pitch, 0.0)
        roll = np.zeros_like(full)
        need = np.flatnonzero((_span4(level) > ROLL_SPAN_M) & (full != 0.0))
        if need.size:
            base, full_need = level[need], full[need]
            y = feet_world[need, :, 1]
            lateral = y - y.mean(axis=-1, keepdims=True)
            r_need = full_need.copy()
            todo = np.ones(need.size, dtype=bool)
            for f in ROLL_FRACTIONS[1:]:
                fits = todo & (_span4(base - lateral * np.tan(f * full_need)[:, None]) <= ROLL_SPAN_M)
                r_need[fits] = f * full_need[fits]
                todo &= ~fits
                if not todo.any():
                    break
            roll[need] = r_need
    else:
        roll = np.zeros_like(pitch)
    # each hip's own height over its foot is what the leg sees
    g = leveled_ground(feet_world, foot_radius_m, pitch, roll)
    z = hip_height(g.mean(axis=1), g.min(axis=1), g.max(axis=1), body_height_m)
    return z, pitch, roll


BELLY_HALF_M = (0.12, 0.04, 0.025)   # half length, half width, half height of the trunk box
BELLY_CLEARANCE_M = 0.02
_BX, _BY = np.meshgrid(np.linspace(-BELLY_HALF_M[0], BELLY_HALF_M[0], 13),
                       np.linspace(-BELLY_HALF_M[1], BELLY_HALF_M[1], 5), indexing="ij")
_BELLY_XY = np.column_stack([_BX.ravel(), _BY.ravel()])


def reach_max_z(feet_world: np.ndarray, pitch: float, foot_radius_m: float, roll: float = 0.0) -> float:
    """Highest body z at which the lowest hip (pitched, rolled) still reaches its foot."""
    g = leveled_ground(feet_world, foot_radius_m, pitch, roll)
    return float(g.min() + HIP_ABOVE_LOWEST_MAX_M)


def belly_min_z(grid, body_xy, yaw: float, pitch, clearance_m: float = BELLY_CLEARANCE_M,
                roll=0.0) -> np.ndarray:
    """Lowest body z (m) at which the trunk's underside clears the terrain, per pose (N,).

    grid: anything with clearance_height_at(x, y) (the foothold grid's dilated heights).
    A point x along the body sits x·sin(pitch) lower in the world, so a nose-down body needs
    more height over rocks ahead; a point y to the side sits y·sin(roll) higher.
    pitch and roll: scalars or (N,) arrays.
    """
    c, s_ = math.cos(yaw), math.sin(yaw)
    wx = body_xy[0] + c * _BELLY_XY[:, 0] - s_ * _BELLY_XY[:, 1]
    wy = body_xy[1] + s_ * _BELLY_XY[:, 0] + c * _BELLY_XY[:, 1]
    h = grid.clearance_height_at(wx, wy)                          # (M,)
    pitch = np.atleast_1d(np.asarray(pitch, float))
    roll = np.broadcast_to(np.atleast_1d(np.asarray(roll, float)), pitch.shape)
    sp = np.sin(pitch)
    cpsr = np.cos(pitch) * np.sin(roll)
    keep = _undominated(h, float(np.abs(sp).max(initial=0.0)), float(np.abs(cpsr).max(initial=0.0)))
    bx, by, h = _BELLY_XY[keep, 0], _BELLY_XY[keep, 1], h[keep]
    need = h[None, :] + bx[None, :] * sp[:, None] - by[None, :] * cpsr[:, None]
    return need.max(axis=1) + BELLY_HALF_M[2] + clearance_m


def _undominated(h: np.ndarray, a_max: float, b_max: float) -> np.ndarray:
    """Trunk points that can be the highest need h + x a − y b for some |a| ≤ a_max, |b| ≤ b_max.

    A point another one beats (by more than rounding) at all four corners of that box is beaten
    everywhere in it (the need is linear in a and b), so leaving it out cannot change the
    maximum. On rocks most of the 65 points go, which matters when a beam asks for thousands of
    attitudes at once."""
    x, y = _BELLY_XY[:, 0], _BELLY_XY[:, 1]
    worst = np.full((len(h), len(h)), np.inf)
    for a in (-a_max, a_max):
        for b in (-b_max, b_max):
            v = h + x * a - y * b
            np.minimum(worst, v[:, None] - v[None, :], out=worst)   # [m, k]: m over k
    return ~(worst > 1e-9).any(axis=0)


def vertical_load_split(com_xy, feet_xy: np.ndarray, weight: np.ndarray, total_n: float) -> np.ndarray:
    """Vertical foot forces (4,) summing to total_n whose moments balance the COG at com_xy.

    weight (4,) in [0, 1] says how much each foot may carry (0 = swing leg): the least-squares
    split minimising Σ f²/w subject to force and moment balance, then clipped to f ≥ 0.
    """
    w = np.maximum(np.asarray(weight, float), 1e-6)
    A = np.vstack([np.ones(4), feet_xy[:, 0], feet_xy[:, 1]])           # (3, 4)
    b = np.array([total_n, total_n * com_xy[0], total_n * com_xy[1]])
    AW = A * w                                                         # A W
    M = AW @ A.T
    M += np.eye(3) * 1e-12
    lam = _solve3(M, b)
    f = w * (A.T @ lam)
    f = np.maximum(f, 0.0)
    s = f.sum()
    return f * (total_n / s) if s > 0 else np.full(4, total_n / 4)


def balance_point(com_planned_xy, com_measured_xy, gain: float) -> tuple[float, float]:
    """Where the stance feet's vertical forces should balance the body weight (world xy): the
    planned COM moved `gain` times the measured COM's error (0: at the planned COM, 1: at the
    measured one, 2: as far again beyond it).

    Balanced at the planned COM, a body that has sagged toward an edge of its support keeps its
    weight's moment about that edge unbalanced; the soft servos give way further and it rolls
    on its stance feet like an inverted pendulum. Balanced at the measured COM the weight is
    carried where it is; beyond it, the feet push the body back toward the plan with a moment of
    (gain − 1) · m g · error."""
    cx, cy = float(com_planned_xy[0]), float(com_planned_xy[1])
    return (cx + gain * (float(com_measured_xy[0]) - cx), cy + gain * (float(com_measured_xy[1]) - cy))


@nb.njit(cache=True)
def load_split_kernel(cx, cy, feet_xy, weight, total_n, out):
    """vertical_load_split for the tick (same maths, scalar code); fills out (4,)."""
    m00 = m01 = m02 = m11 = m12 = m22 = 0.0
    for i in range(4):
        w = max(weight[i], 1e-6)
        x, y = feet_xy[i, 0], feet_xy[i, 1]
        m00 += w
        m01 += w * x
        m02 += w * y
        m11 += w * x * x
        m12 += w * x * y
        m22 += w * y * y
    m00 += 1e-12
    m11 += 1e-12
    m22 += 1e-12
    b0, b1, b2 = total_n, total_n * cx, total_n * cy
    det = m00 * (m11 * m22 - m12 * m12) - m01 * (m01 * m22 - m12 * m02) + m02 * (m01 * m12 - m11 * m02)
    l0 = (b0 * (m11 * m22 - m12 * m12) - m01 * (b1 * m22 - m12 * b2) + m02 * (b1 * m12 - m11 * b2)) / det
    l1 = (m00 * (b1 * m22 - m12 * b2) - b0 * (m01 * m22 - m12 * m02) + m02 * (m01 * b2 - b1 * m02)) / det
    l2 = (m00 * (m11 * b2 - b1 * m12) - m01 * (m01 * b2 - b1 * m02) + b0 * (m01 * m12 - m11 * m02)) / det
    s = 0.0
    for i in range(4):
        w = max(weight[i], 1e-6)
        f = w * (l0 + l1 * feet_xy[i, 0] + l2 * feet_xy[i, 1])
        f = max(f, 0.0)
        out[i] = f
        s += f
    for i in range(4):
        out[i] = out[i] * (total_n / s) if s > 0 else total_n / 4


def _det3(M: np.ndarray) -> float:
    return float(M[0, 0] * (M[1, 1] * M[2, 2] - M[1, 2] * M[2, 1])
                 - M[0, 1] * (M[1, 0] * M[2, 2] - M[1, 2] * M[2, 0])
                 + M[0, 2] * (M[1, 0] * M[2, 1] - M[1, 1] * M[2, 0]))


def _solve3(M: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3×3 solve by Cramer's rule: small, exact, and free of LAPACK call overhead."""
    det = _det3(M)
    out = np.empty(3)
    for k in range(3):
        Mk = M.copy()
        Mk[:, k] = b
        out[k] = _det3(Mk) / det
    return out


class BodyMove:
    """Move between two body poses: eval(t) -> (pose vector (6,), rate (6,)).

    From rest to rest it is the minimum-jerk blend. With v_start / v_end (rates at the ends) it
    is the quintic with those rates and no acceleration at either end, so a move can begin at
    the rate the last one ended with: the COM path runs on through a COG shift into the swing
    instead of stopping between them. After its end the pose stays at `end` (v_end is for the
    move that follows; the caller starts it)."""

    def __init__(self, start: np.ndarray, end: np.ndarray, t0_s: float, duration_s: float,
                 v_start: np.ndarray | None = None, v_end: np.ndarray | None = None):
        self.start = np.asarray(start, float).copy()
        self.end = np.asarray(end, float).copy()
        self.delta = self.end - self.start
        self.t0 = t0_s
        self.duration = max(duration_s, 1e-6)
        T = self.duration
        self.m0 = None if v_start is None else np.asarray(v_start, float) * T
        self.m1 = None if v_end is None else np.asarray(v_end, float) * T

    def eval(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        s = (t_s - self.t0) / self.duration
        f, df = min_jerk(s)
        if s >= 1.0 or s <= 0.0:
            df = 0.0
        pos, rate = self.start + self.delta * f, self.delta * (df / self.duration)
        if (self.m0 is None and self.m1 is None) or s >= 1.0:
            return pos, rate
        s = max(s, 0.0)
        s2, s3 = s * s, s * s * s
        if self.m0 is not None:
            pos += self.m0 * (s - 6 * s3 + 8 * s3 * s - 3 * s3 * s2)
            rate += self.m0 * ((1 - 18 * s2 + 32 * s3 - 15 * s2 * s2) / self.duration)
        if self.m1 is not None:
            pos += self.m1 * (-4 * s3 + 7 * s3 * s - 3 * s3 * s2)
            rate += self.m1 * ((-12 * s2 + 28 * s3 - 15 * s2 * s2) / self.duration)
        return pos, rate

    def samples(self, n: int = 11) -> np.ndarray:
        """Poses (n, 6) at evenly spaced phases from start to end."""
        s = np.linspace(0.0, 1.0, n)[:, None]
        s3 = s ** 3
        out = self.start + self.delta * (10 * s3 - 15 * s3 * s + 6 * s3 * s * s)
        if self.m0 is not None:
            out = out + self.m0 * (s - 6 * s3 + 8 * s3 * s - 3 * s3 * s * s)
        if self.m1 is not None:
            out = out + self.m1 * (-4 * s3 + 7 * s3 * s - 3 * s3 * s * s)
        return out

    def peak_accel_xy(self) -> float:
        """Largest horizontal acceleration (m/s²) along the move (sampled at 21 phases)."""
        # a kernel: this runs in the tick, a few dozen times when a step begins
        return peak_accel_kernel(float(self.delta[0]), float(self.delta[1]),
                                 0.0 if self.m0 is None else float(self.m0[0]),
                                 0.0 if self.m0 is None else float(self.m0[1]),
                                 0.0 if self.m1 is None else float(self.m1[0]),
                                 0.0 if self.m1 is None else float(self.m1[1]),
                                 self.duration ** 2)

    def finished(self, t_s: float) -> bool:
        return t_s - self.t0 >= self.duration


@nb.njit(cache=True)
def peak_accel_kernel(dx, dy, ux, uy, wx, wy, duration2_s2):
    """BodyMove.peak_accel_xy from the move's xy change (dx, dy), its start and end rates times
    its duration (u, w) and the duration squared: per axis the acceleration is c1 s + c2 s² +
    c3 s³, sampled at 21 phases (the tests hold it to the plain-Python reference, bit for bit)."""
    x1, x2, x3 = 60 * dx - 36 * ux - 24 * wx, -180 * dx + 96 * ux + 84 * wx, 120 * dx - 60 * ux - 60 * wx
    y1, y2, y3 = 60 * dy - 36 * uy - 24 * wy, -180 * dy + 96 * uy + 84 * wy, 120 * dy - 60 * uy - 60 * wy
    best = 0.0
    for i in range(21):
        s = i / 20
        ax = s * (x1 + s * (x2 + s * x3))
        ay = s * (y1 + s * (y2 + s * y3))
        a2 = ax * ax + ay * ay
        if a2 > best:
            best = a2
    return math.sqrt(best) / duration2_s2


MIN_JERK_PEAK_ACC = 5.7735   # peak |d²f/ds²| of the minimum-jerk blend (10√3/3)


def shift_duration(start: np.ndarray, end: np.ndarray, base_s: float, speed_m_s: float,
                   climb_speed_m_s: float, accel_m_s2: float = math.inf,
                   hips_xy: np.ndarray | None = None) -> float:
    """Time for a body move: at least base_s, slower for long moves and large height changes.

    The acceleration limit matters most: the legs must push the body's whole mass to move it,
    and that push is friction at the feet. With hips_xy (4, 2, body frame) the climb is the
    largest hip's height change, pitch and roll included: a body that pitches 0.3 rad lifts a
    hip 3 cm, as much as a 3 cm climb, and the feet under it must hold on just the same.
    """
    d_xy = math.hypot(end[0] - start[0], end[1] - start[1])
    d_z = abs(end[2] - start[2])
    if hips_xy is not None:
        h = np.asarray(hips_xy, float)

        def hip_z(v):
            return v[2] - math.sin(v[3]) * h[:, 0] + math.cos(v[3]) * math.sin(v[5]) * h[:, 1]

        d_z = max(d_z, float(np.abs(hip_z(end) - hip_z(start)).max()))
    t_acc = math.sqrt(MIN_JERK_PEAK_ACC * d_xy / accel_m_s2) if accel_m_s2 < math.inf else 0.0
    return max(base_s, d_xy / speed_m_s, d_z / climb_speed_m_s, t_acc)


def moving_duration(start: np.ndarray, end: np.ndarray, v_start, v_end, base_s: float,
                    speed_m_s: float, climb_speed_m_s: float, accel_m_s2: float,
                    hips_xy: np.ndarray | None = None) -> float:
    """shift_duration for a move that begins at rate v_start and ends at v_end: the shortest
    time (of the rest-to-rest one's fractions 0.4, 0.5, … 2) whose peak horizontal acceleration
    is within accel_m_s2; the speed, climb and base limits as shift_duration's."""
    rest = shift_duration(start, end, base_s, speed_m_s, climb_speed_m_s, math.inf, hips_xy)
    t_acc = shift_duration(start, end, base_s, speed_m_s, climb_speed_m_s, accel_m_s2, hips_xy)
    # BodyMove(start, end, 0, T, v_start, v_end).peak_accel_xy() for each T, without building
    # the moves (a step's first tick calls this once per candidate swing move)
    dx, dy = float(end[0] - start[0]), float(end[1] - start[1])
    v0 = (0.0, 0.0) if v_start is None else (float(v_start[0]), float(v_start[1]))
    v1 = (0.0, 0.0) if v_end is None else (float(v_end[0]), float(v_end[1]))
    for f in (0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.2, 1.4, 1.7, 2.0):
        T = max(rest, f * t_acc)
        d = max(T, 1e-6)
        if peak_accel_kernel(dx, dy, v0[0] * d, v0[1] * d, v1[0] * d, v1[1] * d,
                             d ** 2) <= accel_m_s2 * 1.001:
            return T
    return max(rest, 2.0 * t_acc)


def rotation(pitch: float, yaw: float, roll: float = 0.0) -> np.ndarray:
    """World-from-body rotation: yaw about z, then pitch about the body y, then roll about the
    body x (R = Rz(yaw) Ry(pitch) Rx(roll))."""
    cp, sp, cy, sy = math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
    cr, sr = math.cos(roll), math.sin(roll)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def warmup() -> None:
    """Compile (or load from cache) the tick's load split (registered in runtime.warmup)."""
    feet = np.array([[0.1, 0.07, 0.0], [0.1, -0.07, 0.0], [-0.1, 0.07, 0.0], [-0.1, -0.07, 0.0]])
    load_split_kernel(0.0, 0.0, feet, np.ones(4), 27.0, np.zeros(4))
    peak_accel_kernel(0.01, 0.0, 0.0, 0.0, 0.0, 0.0, 0.25)
