"""Receding-horizon footstep planner of the static crawl.

Given the four feet (world), the next leg to swing and a foothold cost grid, it plans the next N
footsteps in the crawl order along a straight body path toward the goal: for every step a set of
candidate footholds around the nominal one (search radius, map cells), scored by the grid cost plus
a kinematic term, filtered for reachability (from the body at touch-down and at the leg's next
lift-off) and for static stability of the next swing (its support triangle must hold the COG with
the margin). A small beam keeps the best partial plans, so step 0 is chosen with the whole horizon
in view. Pure function of arrays: it never touches the robot or the clock.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from control import candidates as kern
from control.body import (_BELLY_XY, BELLY_CLEARANCE_M, BELLY_HALF_M, HIP_ABOVE_HIGHEST_MIN_M,
                          HIP_ABOVE_LOWEST_MAX_M, HIP_X_M, ROLL_FRACTIONS, ROLL_SPAN_M,
                          belly_min_z, body_pose_from_feet_many, leveled_ground)
from control.footholds import FootholdGrid
from control.kinematics import LITTLEDOG, knee_positions


RELAXED_BELLY_CLEARANCE_M = 0.008


@dataclass(frozen=True)
class PlannerParams:
    stride_m: float = 0.15
    horizon_steps: int = 4
    search_radius_m: float = 0.04
    candidate_step_m: float = 0.005
    stability_margin_m: float = 0.02
    stability_slack_m: float = 0.008     # the next support triangle's inradius beyond the margin
    kinematic_weight: float = 0.3        # cost at the search radius from the nominal foothold
    beam_width: int = 6
    body_height_m: float = 0.14
    foot_radius_m: float = 0.01
    reach_m: float = 0.168               # hip-roll joint to foot centre, at most
    min_hip_drop_m: float = 0.065        # foot at least this far below its hip
    reach_x_m: float = 0.075             # foot at most this far fore/aft of its hip
    nominal_xy: tuple = ((0.10, 0.075), (0.10, -0.075), (-0.10, 0.075), (-0.10, -0.075))
    hips_xy: tuple = ((0.101, 0.036), (0.101, -0.036), (-0.101, 0.036), (-0.101, -0.036))
    goal_x_m: float = 1.6
    path_y_m: float = 0.0
    shank_clearance_m: float = 0.004     # leg segments must stay this far above the terrain
    sway_m: float = 0.025                # the legs are checked clear with the body this far aside
    max_pitch_rad: float = 0.3           # body attitude limits (the crawl's own, for its poses)
    max_roll_rad: float = math.radians(14.0)


@dataclass
class Step:
    leg: int
    target: np.ndarray            # (3,) foot centre, world
    nominal: np.ndarray           # (2,) nominal foothold
    cost: float


@dataclass
class Plan:
    ok: bool
    steps: list = field(default_factory=list)
    reason: str = ""
    compute_s: float = 0.0
    map_version: int = 0
    tier: int = 0                 # how many relaxations it took (0: none)
    rough_m: float = 0.0          # terrain height span the caller planned this step for


def _to_body(dx, dy, dz, cp, sp, cr, sr):
    """World offset → body frame of a body pitched then rolled (heading +x): Rx(r)ᵀ Ry(p)ᵀ d."""
    u = sp * dx + cp * dz
    return cp * dx - sp * dz, cr * dy + sr * u, -sr * dy + cr * u


def _to_world(bx, by, bz, cp, sp, cr, sr):
    """Body-frame offset → world: Ry(p) Rx(r) b."""
    y = cr * by - sr * bz
    z = sr * by + cr * bz
    return cp * bx + sp * z, y, -sp * bx + cp * z


def _offsets(radius_m: float, step_m: float) -> np.ndarray:
    n = int(math.floor(radius_m / step_m))
    g = np.arange(-n, n + 1) * step_m
    X, Y = np.meshgrid(g, g, indexing="ij")
    keep = X * X + Y * Y <= radius_m * radius_m + 1e-12
    return np.stack([X[keep], Y[keep]], axis=1)


def _inradius_many(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Inradius of triangles (a, b fixed (2,), c (N, 2))."""
    ab = math.dist(a, b)
    ac = np.hypot(c[:, 0] - a[0], c[:, 1] - a[1])
    bc = np.hypot(c[:, 0] - b[0], c[:, 1] - b[1])
    area = 0.5 * np.abs((b[0] - a[0]) * (c[:, 1] - a[1]) - (b[1] - a[1]) * (c[:, 0] - a[0]))
    return 2 * area / np.maximum(ab + ac + bc, 1e-12)


@dataclass(frozen=True)
class RouteParams:
    """The lateral route of the body path: which corridor ahead has the most footholds."""
    max_offset_m: float = 0.15         # the body path stays this close to the course centre line
    offset_step_m: float = 0.025
    look_ahead_m: float = (0.05, 0.35)  # x range ahead of the body scored
    foot_band_y_m: float = 0.075       # feet ride this far either side of the path
    foot_band_half_m: float = 0.03
    belly_rise_m: float = 0.08         # rock under the trunk this much above the feet costs
    centre_weight: float = 0.1         # cost of the full offset from the centre line
    change_weight: float = 0.15        # cost per 10 cm of change from the current route


def choose_route_y(grid: FootholdGrid, body_xy, y_now: float, centre_y_m: float = 0.0,
                   p: RouteParams = RouteParams()) -> tuple[float, float]:
    """Lateral offset (world y) of the body path over the next stretch, and its cost.

    Each candidate corridor is scored by the share of cells in its two foot bands where no foot
    may stand (+inf foothold cost), plus rock under the trunk that rises well above the foot
    bands (the belly would have to ride high), plus small costs for leaving the centre line
    and for changing route (hysteresis)."""
    ys = centre_y_m + np.round(np.arange(-p.max_offset_m, p.max_offset_m + 1e-9, p.offset_step_m), 9)
    xs = body_xy[0] + np.arange(p.look_ahead_m[0], p.look_ahead_m[1], grid.cell_m * 2)
    band = np.arange(-p.foot_band_half_m, p.foot_band_half_m + 1e-9, grid.cell_m * 2)
    trunk = np.arange(-0.04, 0.0401, grid.cell_m * 2)
    X, B = np.meshgrid(xs, band, indexing="ij")
    Xt, T = np.meshgrid(xs, trunk, indexing="ij")
    best_y, best_c = y_now, np.inf
    for y in ys:
        blocked = 0.0
        feet_h = []
        for side in (-1.0, 1.0):
            yy = y + side * p.foot_band_y_m + B
            c = grid.cost_at(X.ravel(), yy.ravel())
            blocked += 0.5 * float(np.mean(~np.isfinite(c)))
            feet_h.append(grid.height_at(X.ravel(), yy.ravel()).reshape(X.shape))
        # per x: the lower foot band's median against the highest rock under the trunk
        low = np.minimum(*feet_h)
        seen = np.isfinite(low).any(axis=1)
        ground = np.full(len(xs), np.nan)
        if seen.any():
            ground[seen] = np.nanmedian(low[seen], axis=1)
        top = grid.clearance_height_at(Xt.ravel(), (y + T).ravel()).reshape(Xt.shape).max(axis=1)
        rise = np.nan_to_num(top - ground, nan=0.0)
        belly = float(np.mean(np.maximum(rise - p.belly_rise_m, 0.0))) / 0.02
        cost = (blocked + belly + p.centre_weight * abs(y - centre_y_m) / p.max_offset_m
                + p.change_weight * abs(y - y_now) / 0.1)
        if cost < best_c:
            best_y, best_c = float(y), cost
    return best_y, best_c


class FootstepPlanner:
    def __init__(self, params: PlannerParams, order: tuple):
        self.p = params
        self.order = tuple(order)                 # leg indices in swing order
        self.offsets = _offsets(params.search_radius_m, params.candidate_step_m)
        self.offsets_wide = _offsets(1.5 * params.search_radius_m, params.candidate_step_m)
        self.nominal = np.asarray(params.nominal_xy, float)
        self.hips = np.asarray(params.hips_xy, float)
        # score the whole beam in one vectorised pass (False: one partial plan at a time, the
        # same plans more slowly; the planner benchmark's reference)
        self.batch_beam = True
        # the candidates' checks in numba kernels (False: the plain-numpy reference, the same
        # plans more slowly)
        self.kernels = True
        # within one plan(), a stance's candidates for the same leg, tier, stride and body are
        # scored once (the 4× beam re-expands the stances of the normal one); batched beam only
        self.memo = True
        self._memo: dict | None = None
        self._lower_m = LITTLEDOG.lower_m

    # Relaxations tried in turn when no plan is found:
    # (wide search, stride factor, leg-clearance check, rims and drops allowed at a price).
    # (A last tier with a stride of 0, the body held over the feet, was tried: it rescued no
    # oracle run on 12 cm boards and made two onboard runs step in place until the time limit;
    # a stop that says why is the better answer.)
    TIERS = ((False, 1.0, True, False), (True, 1.0, True, False), (True, 0.5, True, False),
             (True, 1.0, True, True), (True, 0.5, True, True), (True, 0.5, False, True))

    def _candidates_many(self, grid: FootholdGrid, feet_b: np.ndarray, leg: int,
                         body_td: np.ndarray, next_leg: int, tier=TIERS[0],
                         stride: float | None = None) -> tuple[list, np.ndarray]:
        """Scored candidates for `leg` from B stances at once (feet (B, 4, 3), the beam's partial
        plans): a list of (xyz (N, 3), cost (N,)) per stance, infeasible dropped, and the nominal
        foothold (2,). The candidate points are the same for every stance; only what the other
        feet make of them differs, so one pass serves the whole beam (each row's arithmetic is
        the single stance's, bit for bit). With `kernels` the checks run in the numba kernels of
        control.candidates, else in the plain-numpy reference; the same results either way.
        """
        p = self.p
        stride = p.stride_m * tier[1] if stride is None else stride
        if self.kernels:
            return self._candidates_kernels(grid, feet_b, leg, body_td, next_leg, tier, stride)
        return self._candidates_numpy(grid, feet_b, leg, body_td, next_leg, tier, stride)

    def _points(self, grid: FootholdGrid, leg: int, body_td: np.ndarray, wide: bool,
                relaxed: bool, stride: float):
        """The nominal foothold (2,) and the candidates around it: xy (N, 2), cost with the
        kinematic term (N,), and the foot centre's height (N,)."""
        p = self.p
        nominal = body_td + self.nominal[leg] + np.array([3 * stride / 8, 0.0])
        xy1 = nominal + (self.offsets_wide if wide else self.offsets)
        cost1 = grid.cost_at(xy1[:, 0], xy1[:, 1], relaxed)
        z1 = grid.foot_height_at(xy1[:, 0], xy1[:, 1]) + p.foot_radius_m
        d2 = ((xy1 - nominal) ** 2).sum(axis=1) / (p.search_radius_m ** 2)
        cost1 = cost1 + p.kinematic_weight * d2
        return nominal, xy1, cost1, z1

    def _candidates_numpy(self, grid: FootholdGrid, feet_b: np.ndarray, leg: int,
                          body_td: np.ndarray, next_leg: int, tier, stride: float
                          ) -> tuple[list, np.ndarray]:
        """_candidates_many in plain numpy, whole arrays at a time: the kernels' reference."""
        p = self.p
        wide, _, shank, relaxed = tier
        nominal, xy1, cost1, z1 = self._points(grid, leg, body_td, wide, relaxed, stride)
        B, n1 = len(feet_b), len(xy1)
        xy, cost, z = np.tile(xy1, (B, 1)), np.tile(cost1, B), np.tile(z1, B)
        # Reachability: every leg from the body pose the four feet call for at touch-down (height
        # and pitch follow the feet), and this leg again from its next lift-off.
        n = B * n1
        feet4 = np.repeat(feet_b, n1, axis=0)
        feet4[:, leg, :2] = xy
        feet4[:, leg, 2] = z
        body_z, pitch, roll = body_pose_from_feet_many(feet4, p.body_height_m, p.foot_radius_m,
                                                       p.max_pitch_rad, p.max_roll_rad)
        # the trunk must clear the rocks under it: lift the body if the legs allow, else reject
        # the last-resort tiers accept a trunk closer to the rocks (the crawl then keeps the
        # body within the legs' reach rather than at the full clearance)
        belly = belly_min_z(grid, body_td, 0.0, pitch,
                            RELAXED_BELLY_CLEARANCE_M if relaxed else BELLY_CLEARANCE_M, roll)
        g4 = leveled_ground(feet4, p.foot_radius_m, pitch, roll)
        body_z = np.maximum(body_z, belly)
        att = (np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll))
        affordable = np.isfinite(cost) & (belly <= g4.min(axis=1) + HIP_ABOVE_LOWEST_MAX_M)
        feas = np.ones(n, dtype=bool)
        for j in range(4):
            hx, hy = self.hips[j]
            ox, oy, oz = _to_world(hx, hy, 0.0, *att)
            dxb, dyb, dzb = _to_body(feet4[:, j, 0] - (body_td[0] + ox),
                                     feet4[:, j, 1] - (body_td[1] + oy),
                                     feet4[:, j, 2] - (body_z + oz), *att)
            drop = -dzb
            feas &= (drop >= p.min_hip_drop_m) & (dxb * dxb + dyb * dyb + drop * drop <= p.reach_m ** 2)
            if j == leg:
                feas &= np.abs(dxb) <= p.reach_x_m
        # the hip rides lower nose-down (front) and on the low side of a rolled body
        ox, oy, oz = _to_world(self.hips[leg, 0], self.hips[leg, 1], 0.0, *att)
        for body_xy in (body_td, body_td + np.array([3 * stride / 4, 0.0])):
            dx = xy[:, 0] - (body_xy[0] + ox)
            dy = xy[:, 1] - (body_xy[1] + oy)
            drop = body_z + oz - z
            feas &= dx * dx + dy * dy + drop * drop <= p.reach_m ** 2
        reachable = feas.copy()
        feas &= affordable
        # the leg-clearance check is the costly one: only on candidates that passed the rest
        clear = np.zeros(n, dtype=bool)
        idx = np.flatnonzero(feas)
        if shank and idx.size:
            ok = np.ones(idx.size, dtype=bool)
            # the body sways sideways by about the COG shift while this foot stands: the knee
            # sways with it (a shank on a rock beside the foot drags the foot off its hold)
            sway = p.sway_m
            for body_xy in (body_td + np.array([0.0, -sway]), body_td + np.array([0.0, sway]),
                            body_td + np.array([3 * stride / 4, -sway]),
                            body_td + np.array([3 * stride / 4, sway])):
                ok &= self._legs_clear(grid, leg, xy[idx], z[idx], body_xy, body_z[idx], pitch[idx],
                                       roll[idx])
            clear[idx] = ok
            feas &= clear
        else:
            clear[:] = True
        # Static stability of the next swing: its support triangle holds the COG with the margin.
        if next_leg != leg:
            fixed = [j for j in range(4) if j not in (leg, next_leg)]
            stable = np.concatenate([
                _inradius_many(f[fixed[0], :2], f[fixed[1], :2], xy1) >= p.stability_margin_m + p.stability_slack_m
                for f in feet_b])
            feas &= stable
        else:
            stable = np.ones(n, dtype=bool)
        counts = (affordable, reachable, clear, stable)
        return self._per_stance(counts, feas, xy1, z1, cost1, B), nominal

    def _candidates_kernels(self, grid: FootholdGrid, feet_b: np.ndarray, leg: int,
                            body_td: np.ndarray, next_leg: int, tier, stride: float
                            ) -> tuple[list, np.ndarray]:
        """_candidates_many with the per-row checks in numba kernels, row by row in the
        reference's order of operations; numpy computes the arctan2, arccos and tan between
        them (its SIMD library's bits, which libm's can miss by an ulp)."""
        p = self.p
        wide, _, shank, relaxed = tier
        nominal, xy1, cost1, z1 = self._points(grid, leg, body_td, wide, relaxed, stride)
        feet_b = np.ascontiguousarray(feet_b, dtype=float)
        xy1 = np.ascontiguousarray(xy1)
        body_td = np.ascontiguousarray(body_td, dtype=float)
        dil = np.ascontiguousarray(grid.heights_dilated, dtype=float)
        x0, y0, cell = float(grid.origin_xy[0]), float(grid.origin_xy[1]), float(grid.cell_m)
        B, n1 = len(feet_b), len(xy1)
        n = B * n1
        # body pose the four feet call for (body_pose_from_feet_many)
        feet4, yx = np.empty((n, 4, 3)), np.empty((2, 2 * n))
        kern.pose_args_kernel(feet_b, leg, xy1, z1, p.foot_radius_m, feet4, yx)
        atan = np.arctan2(yx[0], yx[1])
        pitch, full, level = np.empty(n), np.empty(n), np.empty((n, 4))
        need = kern.level_kernel(feet4, atan, p.foot_radius_m, p.max_pitch_rad, p.max_roll_rad,
                                 HIP_X_M, ROLL_SPAN_M, pitch, full, level)
        tan_f = np.tan(ROLL_FRACTIONS[1:, None] * full[need][None, :])
        roll, ground_min, body_z = np.empty(n), np.empty(n), np.empty(n)
        kern.pose_kernel(feet4, level, pitch, full, need, tan_f, ROLL_FRACTIONS, p.foot_radius_m,
                         p.body_height_m, HIP_X_M, ROLL_SPAN_M, HIP_ABOVE_LOWEST_MAX_M,
                         HIP_ABOVE_HIGHEST_MIN_M, roll, ground_min, body_z)
        belly = np.empty(n)
        kern.belly_kernel(dil, x0, y0, cell, float(body_td[0]), float(body_td[1]), math.cos(0.0),
                          math.sin(0.0), _BELLY_XY, pitch, roll, BELLY_HALF_M[2],
                          RELAXED_BELLY_CLEARANCE_M if relaxed else BELLY_CLEARANCE_M, belly)
        body_z = np.maximum(body_z, belly)
        cost = np.tile(cost1, B)
        affordable = np.isfinite(cost) & (belly <= ground_min + HIP_ABOVE_LOWEST_MAX_M)
        feas = np.empty(n, dtype=bool)
        kern.reach_kernel(feet4, leg, body_z, pitch, roll, self.hips, body_td,
                          body_td + np.array([3 * stride / 4, 0.0]), p.min_hip_drop_m,
                          p.reach_m ** 2, p.reach_x_m, feas)
        reachable = feas.copy()
        feas &= affordable
        rows = np.flatnonzero(feas)
        if shank and rows.size:
            sway = p.sway_m
            at = np.stack([body_td + np.array([0.0, -sway]), body_td + np.array([0.0, sway]),
                           body_td + np.array([3 * stride / 4, -sway]),
                           body_td + np.array([3 * stride / 4, sway])])
            m = len(at) * rows.size
            geo = LITTLEDOG
            hip_geo = np.ascontiguousarray(geo.hips[leg], dtype=float)
            offset_y = geo.sy[leg] * geo.pitch_offset_y_m
            foot_b, yx2 = np.empty((m, 3)), np.empty((2, 2 * m))
            cos_args, reach_ok = np.empty(2 * m), np.empty(m, dtype=bool)
            kern.knee_args_kernel(feet4, leg, rows, at, body_z, pitch, roll, hip_geo, offset_y,
                                  geo.upper_m, self._lower_m, foot_b, yx2,
                                  cos_args, reach_ok)
            # knee_positions' angles, as it computes them
            a2 = np.arctan2(yx2[0], yx2[1])
            ac = np.arccos(cos_args)
            c = -geo.sx[leg] * ac[m:]
            q0 = a2[:m] + ac[:m]
            q1 = a2[m:] - np.arctan2(self._lower_m * np.sin(c), geo.upper_m + self._lower_m * np.cos(c))
            ok = np.empty(rows.size, dtype=bool)
            kern.legs_clear_kernel(dil, x0, y0, cell, rows, at, body_z, pitch, roll, foot_b,
                                   q0, q1, hip_geo, np.ascontiguousarray(self.hips[leg]),
                                   offset_y, geo.upper_m, p.shank_clearance_m,
                                   reach_ok, ok)
            clear = np.zeros(n, dtype=bool)
            clear[rows] = ok
            feas &= clear
        else:
            clear = np.ones(n, dtype=bool)
        if next_leg != leg:
            fixed = [j for j in range(4) if j not in (leg, next_leg)]
            side = np.array([math.dist(f[fixed[0], :2], f[fixed[1], :2]) for f in feet_b])
            stable = np.empty(n, dtype=bool)
            kern.stability_kernel(feet_b, fixed[0], fixed[1], side, xy1,
                                  p.stability_margin_m + p.stability_slack_m, stable)
            feas &= stable
        else:
            stable = np.ones(n, dtype=bool)
        counts = (affordable, reachable, clear, stable)
        return self._per_stance(counts, feas, xy1, z1, cost1, B), nominal

    def _per_stance(self, counts, feas, xy1, z1, cost1, B: int) -> list:
        """Split the beam's feasible candidates per stance [(xyz (N, 3), cost (N,))], and keep
        the counts (candidates, affordable, reachable, leg-clear, stable) that explain a
        failed first step."""
        n1 = len(xy1)
        self.last_counts = (B * n1, *(int(c.sum()) for c in counts))
        pts = np.column_stack([xy1, z1])
        return [(pts[keep], cost1[keep]) for keep in feas.reshape(B, n1)]

    def _legs_clear(self, grid: FootholdGrid, leg: int, xy: np.ndarray, z: np.ndarray,
                    body_xy: np.ndarray, body_z: np.ndarray, pitch: np.ndarray,
                    roll: np.ndarray | float = 0.0) -> np.ndarray:
        """Shank and upper leg above the terrain for each candidate (body pitched and rolled,
        heading +x).

        The attitude matters: at 0.2 rad a knee sits centimetres from where a level body puts
        it, and a stance shank resting on a rock holds the body up off its foot."""
        roll = np.broadcast_to(np.asarray(roll, float), np.shape(pitch))
        att = (np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll))
        foot_b = np.column_stack(_to_body(xy[:, 0] - body_xy[0], xy[:, 1] - body_xy[1],
                                          z - body_z, *att))
        knee_b, ok = knee_positions(leg, foot_b)
        hip = np.array([self.hips[leg, 0], self.hips[leg, 1], 0.0])
        clear = ok.copy()
        for a, b, fr in ((knee_b, foot_b, (0.1, 0.35, 0.6)), (hip, knee_b, (0.5, 1.0))):
            for f in fr:
                pb = a + (b - a) * f
                ox, oy, oz = _to_world(pb[:, 0], pb[:, 1], pb[:, 2], *att)
                clear &= (grid.clearance_height_at(body_xy[0] + ox, body_xy[1] + oy)
                          <= body_z + oz - self.p.shank_clearance_m - 0.005)
        return clear

    def clear_legs_z(self, grid: FootholdGrid, feet_world: np.ndarray, body_xy, pitch: float,
                     z0: float, z_max: float, step_m: float = 0.005, rise_m: float = 0.03,
                     roll: float = 0.0) -> float:
        """Lowest body height from z0 up (at most z_max, rise_m) at which every leg's shank and
        upper leg clear the terrain with the feet where they are (4, 3); z0 when none does.

        A body lowered onto a stance shank rests on the rock, not on the foot: that foot then
        carries nothing and the support polygon is not the one the COG was placed in."""
        # _legs_clear's checks leg by leg on the heights still clear, in the candidate kernels
        # (the crawl calls this in the tick that starts a step, where numpy's per-call cost
        # came to about a millisecond a call); the reference loop is in the tests
        hi = max(z0, min(z_max, z0 + rise_m))
        zs = z0 + np.arange(0.0, hi - z0 + 1e-9, step_m)
        n = len(zs)
        ok = np.ones(n, dtype=bool)
        at = np.asarray(body_xy, float)[None, :2].copy()
        pitch_a, roll_a = np.full(n, float(pitch)), np.full(n, float(roll))
        feet4 = np.empty((n, 4, 3))        # writable and C-contiguous: the kernels' warm-up type
        feet4[:] = feet_world
        dil = np.ascontiguousarray(grid.heights_dilated, dtype=float)
        x0, y0, cell = float(grid.origin_xy[0]), float(grid.origin_xy[1]), float(grid.cell_m)
        geo = LITTLEDOG
        for leg in range(len(feet_world)):
            rows = np.flatnonzero(ok)
            m = rows.size
            hip_geo = np.ascontiguousarray(geo.hips[leg], dtype=float)
            offset_y = geo.sy[leg] * geo.pitch_offset_y_m
            foot_b, yx2 = np.empty((m, 3)), np.empty((2, 2 * m))
            cos_args, reach_ok = np.empty(2 * m), np.empty(m, dtype=bool)
            kern.knee_args_kernel(feet4, leg, rows, at, zs, pitch_a, roll_a, hip_geo, offset_y,
                                  geo.upper_m, self._lower_m, foot_b, yx2, cos_args, reach_ok)
            a2 = np.arctan2(yx2[0], yx2[1])
            ac = np.arccos(cos_args)
            c = -geo.sx[leg] * ac[m:]
            q0 = a2[:m] + ac[:m]
            q1 = a2[m:] - np.arctan2(self._lower_m * np.sin(c), geo.upper_m + self._lower_m * np.cos(c))
            clear = np.empty(m, dtype=bool)
            kern.legs_clear_kernel(dil, x0, y0, cell, rows, at, zs, pitch_a, roll_a, foot_b, q0, q1,
                                   hip_geo, np.ascontiguousarray(self.hips[leg]), offset_y,
                                   geo.upper_m, self.p.shank_clearance_m, reach_ok, clear)
            ok[rows] = clear
            if not ok.any():
                return z0
        return float(zs[np.argmax(ok)])

    def plan(self, grid: FootholdGrid, feet_world: np.ndarray, next_index: int,
             stride_m: float | None = None, path_y_m: float | None = None) -> Plan:
        """Plan horizon_steps footsteps starting with order[next_index] from the feet (4, 3).

        When nothing is found, the search widens, the stride shortens, rims and drops up to about
        twice the limits are allowed at a price, and last the leg-clearance check is dropped; if
        still nothing, the plan says why (the robot then stops, stable).
        """
        t0 = time.perf_counter()
        stride = self.p.stride_m if stride_m is None else stride_m
        path_y = self.p.path_y_m if path_y_m is None else path_y_m
        # A plan whose second step is already blocked walks into a dead end (a front foot up on
        # a tall rock leaves its partner out of reach): a wider beam, then the next tiers, get
        # a chance to see further before such a plan is taken.
        deep = min(2, self.p.horizon_steps)
        first = None
        self._memo = {} if self.memo else None
        try:
            for k, tier in enumerate(self.TIERS):
                plan = self._plan_tier(grid, feet_world, next_index, tier, stride, path_y)
                if plan.ok and len(plan.steps) < deep:
                    wide = self._plan_tier(grid, feet_world, next_index, tier, stride, path_y,
                                           4 * self.p.beam_width)
                    if len(wide.steps) > len(plan.steps):
                        plan = wide
                if plan.ok:
                    plan.tier = k
                    if len(plan.steps) >= deep:
                        break
                    if first is None:
                        first = plan      # the shallow plan of the strictest tier that has one
        finally:
            self._memo = None
        if (not plan.ok or len(plan.steps) < deep) and first is not None:
            plan = first
        plan.compute_s = time.perf_counter() - t0
        return plan

    def _scored(self, grid: FootholdGrid, stances: np.ndarray, leg: int, body_td: np.ndarray,
                next_leg: int, tier, stride: float) -> tuple[list, np.ndarray]:
        """_candidates_many for the beam's stances, each stance scored once per plan() for the
        same leg, tier, stride and body (the memo; its entries are the batched call's rows)."""
        memo = self._memo
        if memo is None:
            return self._candidates_many(grid, stances, leg, body_td, next_leg, tier, stride)
        base = (leg, next_leg, tier, stride, body_td.tobytes())
        keys = [base + (f.tobytes(),) for f in stances]
        todo = [b for b, k in enumerate(keys) if k not in memo]
        if todo:
            out, nominal = self._candidates_many(grid, stances[todo], leg, body_td, next_leg,
                                                 tier, stride)
            # the counts say why a first step failed (one stance): keep them for that case
            counts = self.last_counts if len(todo) == 1 else None
            for b, o in zip(todo, out):
                memo[keys[b]] = (o, nominal, counts)
        entries = [memo[k] for k in keys]
        if len(keys) == 1 and not todo:
            if entries[0][2] is None:
                return self._candidates_many(grid, stances, leg, body_td, next_leg, tier, stride)
            self.last_counts = entries[0][2]
        return [e[0] for e in entries], entries[0][1]

    def _plan_tier(self, grid: FootholdGrid, feet_world: np.ndarray, next_index: int, tier,
                   stride_m: float, path_y_m: float, beam_width: int | None = None) -> Plan:
        t0 = time.perf_counter()
        p = self.p
        width = p.beam_width if beam_width is None else beam_width
        stride = stride_m * tier[1]
        feet0 = np.asarray(feet_world, float).copy()
        centre = feet0[:, :2].mean(axis=0)
        # Beam of (total cost, feet, steps).
        beam = [(0.0, feet0, [])]
        for i in range(p.horizon_steps):
            k = (next_index + i) % 4
            leg = self.order[k]
            next_leg = self.order[(k + 1) % 4]
            body_td = np.array([centre[0] + (i + 1) * stride / 4,
                                centre[1] + (path_y_m - centre[1]) * min(1.0, 0.25 * (i + 1))])
            expanded = []
            stances = np.stack([e[1] for e in beam])
            if self.batch_beam:
                scored, nominal = self._scored(grid, stances, leg, body_td, next_leg, tier, stride)
            else:
                scored = []
                for f in stances:
                    one, nominal = self._candidates_many(grid, f[None], leg, body_td, next_leg,
                                                         tier, stride)
                    scored += one
            for (total, feet, steps), (pts, cost) in zip(beam, scored):
                if cost.size == 0:
                    continue
                best = np.argsort(cost, kind="stable")[:width]
                for b in best:
                    f2 = feet.copy()
                    f2[leg] = pts[b]
                    expanded.append((total + float(cost[b]), f2,
                                     steps + [Step(leg, pts[b].copy(), nominal, float(cost[b]))]))
            if not expanded:
                if i == 0:
                    n, a, r, c, st = self.last_counts
                    return Plan(False, [], f"no reachable, stable, affordable foothold for "
                                f"leg {leg} near {np.round(body_td, 3).tolist()} (of {n} "
                                f"candidates {a} affordable, {r} reachable, {c} leg-clear, "
                                f"{st} stable)", time.perf_counter() - t0, grid.version)
                break          # the far end of the horizon may be blocked; step 0 still stands
            expanded.sort(key=lambda e: e[0])
            beam = expanded[:width]
        steps = beam[0][2]
        return Plan(True, steps, "", time.perf_counter() - t0, grid.version)


def warmup() -> None:
    """Compile (or load from the numba cache) control.candidates' kernels for the dtypes the
    planner passes them: one small plan with the kernels on."""
    from control.footholds import MapSnapshot, foothold_grid

    H = np.zeros((60, 50))
    H[30:33, 20:24] = 0.03
    grid = foothold_grid(MapSnapshot(H, 0.005, (-0.15, -0.125)))
    feet = np.array([[0.1, 0.075, 0.01], [0.1, -0.075, 0.01], [-0.1, 0.075, 0.01],
                     [-0.1, -0.075, 0.01]])
    planner = FootstepPlanner(PlannerParams(horizon_steps=2), (3, 1, 2, 0))
    planner.kernels = True
    planner.plan(grid, feet, 0)
