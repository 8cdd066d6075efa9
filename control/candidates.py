"""Numba kernels of the footstep planner's per-candidate checks (FootstepPlanner._candidates_many).

Each kernel does, row by row, what a piece of the plain-numpy reference does on whole arrays
(body_pose_from_feet_many, leveled_ground and belly_min_z in control.body, knee_positions in
control.kinematics, the reach, leg-clearance and stability checks in control.planner), with the
same operations in the same order, so every comparison sees the reference's bits and the plans
stay the same. A beam asks for a few hundred to a few thousand rows per call, where numpy's
per-call overhead cost more than the arithmetic.

arctan2, arccos and tan are not computed here: numpy evaluates them with its own SIMD library,
which differs from libm (what numba calls) by an ulp on some inputs, so the planner computes them
with numpy between the kernels. sin, cos and hypot agree bit for bit and stay in the kernels.
Kernels release the GIL: on the wall clock the planner runs in a thread beside the 500 Hz tick.
"""
from __future__ import annotations

import numba as nb
import numpy as np

_KW = dict(cache=True, nogil=True)


@nb.njit(**_KW)
def _lookup(grid, x0, y0, cell_m, x, y, outside):
    """FootholdGrid.lookup for one point: the cell nearest (x, y), or `outside` off the map."""
    ix = int(np.rint((x - x0) / cell_m))
    iy = int(np.rint((y - y0) / cell_m))
    if ix < 0 or iy < 0 or ix >= grid.shape[0] or iy >= grid.shape[1]:
        return outside
    return grid[ix, iy]


@nb.njit(**_KW)
def _span4(a0, a1, a2, a3):
    return max(max(a0, a1), max(a2, a3)) - min(min(a0, a1), min(a2, a3))


@nb.njit(**_KW)
def pose_args_kernel(feet_b, leg, xy1, z1, foot_radius_m, feet4, yx):
    """The B·n stances (feet_b (B, 4, 3) with `leg` on each candidate xy1 (n, 2), z1 (n,)) into
    feet4 (B·n, 4, 3), and the arctan2 arguments of their pitch and roll: yx[0] the rises,
    yx[1] the runs, pitch in [:B·n], roll in [B·n:] (body_pose_from_feet_many)."""
    n1 = xy1.shape[0]
    n = feet_b.shape[0] * n1
    for b in range(feet_b.shape[0]):
        for i in range(n1):
            r = b * n1 + i
            for j in range(4):
                for k in range(3):
                    feet4[r, j, k] = feet_b[b, j, k]
            feet4[r, leg, 0] = xy1[i, 0]
            feet4[r, leg, 1] = xy1[i, 1]
            feet4[r, leg, 2] = z1[i]
            f = feet4[r]
            g0, g1 = f[0, 2] - foot_radius_m, f[1, 2] - foot_radius_m
            g2, g3 = f[2, 2] - foot_radius_m, f[3, 2] - foot_radius_m
            yx[0, r] = 0.5 * (g0 + g1) - 0.5 * (g2 + g3)
            yx[1, r] = max(0.5 * (f[0, 0] + f[1, 0]) - 0.5 * (f[2, 0] + f[3, 0]), 0.05)
            yx[0, n + r] = 0.5 * (g0 + g2) - 0.5 * (g1 + g3)
            yx[1, n + r] = max(0.5 * (f[0, 1] + f[2, 1]) - 0.5 * (f[1, 1] + f[3, 1]), 0.05)


@nb.njit(**_KW)
def level_kernel(feet4, atan, foot_radius_m, max_pitch_rad, max_roll_rad, hip_x, roll_span_m,
                 pitch, full, level):
    """Pitch and the full side-to-side roll from their arctan2 (atan (2·N,)), the ground under
    each foot as the pitched, level body's legs see it (level (N, 4)), and the rows whose feet
    span more than roll_span_m (returned: they roll; body_pose_from_feet_many's `need`)."""
    n = feet4.shape[0]
    need = np.empty(n, dtype=np.int64)
    k = 0
    for r in range(n):
        p = min(max(-atan[r], -max_pitch_rad), max_pitch_rad)
        pitch[r] = p
        sp = np.sin(p)
        f = feet4[r]
        mean_y = (((f[0, 1] + f[1, 1]) + f[2, 1]) + f[3, 1]) / 4
        for j in range(4):
            level[r, j] = (f[j, 2] - foot_radius_m + hip_x[j] * sp) - (f[j, 1] - mean_y) * 0.0
        if max_roll_rad > 0.0:
            fr = min(max(atan[n + r], -max_roll_rad), max_roll_rad)
            full[r] = fr
            if fr != 0.0 and _span4(level[r, 0], level[r, 1], level[r, 2], level[r, 3]) > roll_span_m:
                need[k] = r
                k += 1
        else:
            full[r] = 0.0
    return need[:k]


@nb.njit(**_KW)
def pose_kernel(feet4, level, pitch, full, need, tan_f, fractions, foot_radius_m, body_height_m,
                hip_x, roll_span_m, above_lowest_max_m, above_highest_min_m, roll, ground_min,
                body_z):
    """The roll (the least fraction of `full` that brings the span within roll_span_m;
    tan_f[k, q] = tan(fractions[k + 1] · full[need[q]]), need ascending), the ground under each
    foot as the rolled body sees it (its minimum into ground_min) and the hip height over it
    (body_z): the rest of body_pose_from_feet_many, and leveled_ground with the roll."""
    n = feet4.shape[0]
    q = 0
    for r in range(n):
        f = feet4[r]
        mean_y = (((f[0, 1] + f[1, 1]) + f[2, 1]) + f[3, 1]) / 4
        l0, l1 = f[0, 1] - mean_y, f[1, 1] - mean_y
        l2, l3 = f[2, 1] - mean_y, f[3, 1] - mean_y
        ro, t = 0.0, 0.0
        if q < need.shape[0] and need[q] == r:
            ro, t = full[r], tan_f[tan_f.shape[0] - 1, q]      # nothing fits: the full roll
            for kf in range(tan_f.shape[0]):
                tk = tan_f[kf, q]
                if _span4(level[r, 0] - l0 * tk, level[r, 1] - l1 * tk, level[r, 2] - l2 * tk,
                          level[r, 3] - l3 * tk) <= roll_span_m:
                    ro, t = fractions[kf + 1] * full[r], tk
                    break
            q += 1
        roll[r] = ro
        sp = np.sin(pitch[r])
        g0 = f[0, 2] - foot_radius_m + hip_x[0] * sp - l0 * t
        g1 = f[1, 2] - foot_radius_m + hip_x[1] * sp - l1 * t
        g2 = f[2, 2] - foot_radius_m + hip_x[2] * sp - l2 * t
        g3 = f[3, 2] - foot_radius_m + hip_x[3] * sp - l3 * t
        lo = min(min(g0, g1), min(g2, g3))
        hi = max(max(g0, g1), max(g2, g3))
        ground_min[r] = lo
        z = min((((g0 + g1) + g2) + g3) / 4 + body_height_m, lo + above_lowest_max_m)
        body_z[r] = max(z, hi + above_highest_min_m)


@nb.njit(**_KW)
def belly_kernel(dil, x0, y0, cell_m, body_x, body_y, cos_yaw, sin_yaw, belly_xy, pitch, roll,
                 half_z_m, clearance_m, out):
    """belly_min_z: the lowest body z at which the trunk's underside (points belly_xy (M, 2))
    clears the dilated heights, per attitude (out (N,)); the points no attitude in the call can
    make the highest are left out, as _undominated does (the maximum is the same)."""
    m = belly_xy.shape[0]
    h = np.empty(m)
    for k in range(m):
        bx, by = belly_xy[k, 0], belly_xy[k, 1]
        h[k] = _lookup(dil, x0, y0, cell_m, body_x + cos_yaw * bx - sin_yaw * by,
                       body_y + sin_yaw * bx + cos_yaw * by, 0.0)
    n = pitch.shape[0]
    sp = np.empty(n)
    cpsr = np.empty(n)
    a_max, b_max = 0.0, 0.0
    for r in range(n):
        sp[r] = np.sin(pitch[r])
        cpsr[r] = np.cos(pitch[r]) * np.sin(roll[r])
        a_max = max(a_max, abs(sp[r]))
        b_max = max(b_max, abs(cpsr[r]))
    # worst[i, k]: by how little point i beats point k over the four corners of the box
    worst = np.full((m, m), np.inf)
    for a in (-a_max, a_max):
        for b in (-b_max, b_max):
            v = np.empty(m)
            for k in range(m):
                v[k] = h[k] + belly_xy[k, 0] * a - belly_xy[k, 1] * b
            for i in range(m):
                for k in range(m):
                    worst[i, k] = min(worst[i, k], v[i] - v[k])
    keep = np.empty(m, dtype=np.int64)
    nk = 0
    for k in range(m):
        beaten = False
        for i in range(m):
            if worst[i, k] > 1e-9:
                beaten = True
                break
        if not beaten:
            keep[nk] = k
            nk += 1
    for r in range(n):
        best = -np.inf
        for t in range(nk):
            k = keep[t]
            best = max(best, h[k] + belly_xy[k, 0] * sp[r] - belly_xy[k, 1] * cpsr[r])
        out[r] = best + half_z_m + clearance_m


@nb.njit(**_KW)
def _to_world(bx, by, bz, cp, sp, cr, sr):
    """planner._to_world: body-frame offset → world for a body pitched then rolled."""
    y = cr * by - sr * bz
    z = sr * by + cr * bz
    return cp * bx + sp * z, y, -sp * bx + cp * z


@nb.njit(**_KW)
def _to_body(dx, dy, dz, cp, sp, cr, sr):
    """planner._to_body: world offset → body frame."""
    u = sp * dx + cp * dz
    return cp * dx - sp * dz, cr * dy + sr * u, -sr * dy + cr * u


@nb.njit(**_KW)
def reach_kernel(feet4, leg, body_z, pitch, roll, hips, td, td_next, min_hip_drop_m, reach2,
                 reach_x_m, ok):
    """Every leg reaches its foot from the body at touch-down (td, body_z, attitude), and `leg`
    again from the body at its next lift-off (td_next): the planner's reach checks (ok (N,))."""
    for r in range(feet4.shape[0]):
        cp, sp = np.cos(pitch[r]), np.sin(pitch[r])
        cr, sr = np.cos(roll[r]), np.sin(roll[r])
        bz = body_z[r]
        good = True
        for j in range(4):
            ox, oy, oz = _to_world(hips[j, 0], hips[j, 1], 0.0, cp, sp, cr, sr)
            dxb, dyb, dzb = _to_body(feet4[r, j, 0] - (td[0] + ox), feet4[r, j, 1] - (td[1] + oy),
                                     feet4[r, j, 2] - (bz + oz), cp, sp, cr, sr)
            drop = -dzb
            good = good and drop >= min_hip_drop_m and dxb * dxb + dyb * dyb + drop * drop <= reach2
            if j == leg:
                good = good and abs(dxb) <= reach_x_m
        ox, oy, oz = _to_world(hips[leg, 0], hips[leg, 1], 0.0, cp, sp, cr, sr)
        x, y, z = feet4[r, leg, 0], feet4[r, leg, 1], feet4[r, leg, 2]
        for bxy in (td, td_next):
            dx = x - (bxy[0] + ox)
            dy = y - (bxy[1] + oy)
            drop = bz + oz - z
            good = good and dx * dx + dy * dy + drop * drop <= reach2
        ok[r] = good


@nb.njit(**_KW)
def stability_kernel(feet_b, fixed0, fixed1, side_m, xy1, min_inradius_m, ok):
    """The next swing's support triangle (fixed0, fixed1 of each stance and the candidate) has an
    inradius of at least min_inradius_m (ok (B·n,)); side_m (B,) the fixed side's length, as
    math.dist gives it (planner._inradius_many)."""
    n1 = xy1.shape[0]
    for b in range(feet_b.shape[0]):
        ax, ay = feet_b[b, fixed0, 0], feet_b[b, fixed0, 1]
        bx, by = feet_b[b, fixed1, 0], feet_b[b, fixed1, 1]
        for i in range(n1):
            cx, cy = xy1[i, 0], xy1[i, 1]
            ac = np.hypot(cx - ax, cy - ay)
            bc = np.hypot(cx - bx, cy - by)
            area = 0.5 * abs((bx - ax) * (cy - ay) - (by - ay) * (cx - ax))
            ok[b * n1 + i] = 2 * area / max(side_m[b] + ac + bc, 1e-12) >= min_inradius_m


@nb.njit(**_KW)
def knee_args_kernel(feet4, leg, rows, body_xy, body_z, pitch, roll, hip_geo, offset_y_m,
                     upper_m, lower_m, foot_b, yx, cos_args, ok):
    """For each candidate row and body position (body_xy (P, 2); output row p·R + t for rows[t])
    the body-frame foot (foot_b) and the arctan2 and arccos arguments of knee_positions:
    yx[:, :M] the hip roll's (pz, py), yx[:, M:] the pitch's (−px, −zr); cos_args[:M] the roll
    offset's cosine, cos_args[M:] the knee's, both clipped. ok: the leg can reach the foot.
    offset_y_m: the hip pitch joint's signed lateral offset (sy · pitch_offset_y_m)."""
    R = rows.shape[0]
    M = body_xy.shape[0] * R
    d = offset_y_m
    L1, L2 = upper_m, lower_m
    for p in range(body_xy.shape[0]):
        for t in range(R):
            s = p * R + t
            r = rows[t]
            cp, sp = np.cos(pitch[r]), np.sin(pitch[r])
            cr, sr = np.cos(roll[r]), np.sin(roll[r])
            fx, fy, fz = _to_body(feet4[r, leg, 0] - body_xy[p, 0], feet4[r, leg, 1] - body_xy[p, 1],
                                  feet4[r, leg, 2] - body_z[r], cp, sp, cr, sr)
            foot_b[s, 0], foot_b[s, 1], foot_b[s, 2] = fx, fy, fz
            px, py, pz = fx - hip_geo[0], fy - hip_geo[1], fz - hip_geo[2]
            rr = np.hypot(py, pz)
            good = rr > abs(d)
            cos_args[s] = min(max(d / max(rr, 1e-12), -1.0), 1.0)
            zr = -np.sqrt(max(rr * rr - d * d, 0.0))
            cc = (px * px + zr * zr - L1 * L1 - L2 * L2) / (2 * L1 * L2)
            good = good and abs(cc) <= 1.0
            cos_args[M + s] = min(max(cc, -1.0), 1.0)
            yx[0, s], yx[1, s] = pz, py
            yx[0, M + s], yx[1, M + s] = -px, -zr
            ok[s] = good


@nb.njit(**_KW)
def legs_clear_kernel(dil, x0, y0, cell_m, rows, body_xy, body_z, pitch, roll, foot_b, q0,
                      q1, hip_geo, hip_xy, offset_y_m, upper_m, clearance_m, ok, clear):
    """Knee (from q0, q1 of knee_positions), shank and upper leg above the dilated heights by
    clearance_m at every body position (planner._legs_clear); clear[t] for rows[t], ANDed over
    the positions (ok: reachable, from knee_args_kernel)."""
    R = rows.shape[0]
    d = offset_y_m
    L1 = upper_m
    for t in range(R):
        clear[t] = True
    for p in range(body_xy.shape[0]):
        bx, by = body_xy[p, 0], body_xy[p, 1]
        for t in range(R):
            s = p * R + t
            if not (clear[t] and ok[s]):
                clear[t] = False       # failed at an earlier position (or out of reach)
                continue
            r = rows[t]
            cp, sp = np.cos(pitch[r]), np.sin(pitch[r])
            cr, sr = np.cos(roll[r]), np.sin(roll[r])
            kx, kz = -L1 * np.sin(q1[s]), -L1 * np.cos(q1[s])
            c0, s0 = np.cos(q0[s]), np.sin(q0[s])
            k0 = kx + hip_geo[0]
            k1 = c0 * d - s0 * kz + hip_geo[1]
            k2 = s0 * d + c0 * kz + hip_geo[2]
            f0, f1, f2 = foot_b[s, 0], foot_b[s, 1], foot_b[s, 2]
            top = body_z[r]
            for seg in range(5):
                if seg < 3:
                    fr = 0.1 if seg == 0 else (0.35 if seg == 1 else 0.6)
                    a0, a1, a2, e0, e1, e2 = k0, k1, k2, f0, f1, f2
                else:
                    fr = 0.5 if seg == 3 else 1.0
                    a0, a1, a2, e0, e1, e2 = hip_xy[0], hip_xy[1], 0.0, k0, k1, k2
                ox, oy, oz = _to_world(a0 + (e0 - a0) * fr, a1 + (e1 - a1) * fr,
                                       a2 + (e2 - a2) * fr, cp, sp, cr, sr)
                if not (_lookup(dil, x0, y0, cell_m, bx + ox, by + oy, 0.0)
                        <= top + oz - clearance_m - 0.005):
                    clear[t] = False
                    break
