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

from control.footholds import FootholdGrid


@dataclass(frozen=True)
class PlannerParams:
    stride_m: float = 0.08
    horizon_steps: int = 4
    search_radius_m: float = 0.04
    candidate_step_m: float = 0.005
    margin_m: float = 0.02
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


class FootstepPlanner:
    def __init__(self, params: PlannerParams, order: tuple):
        self.p = params
        self.order = tuple(order)                 # leg indices in swing order
        self.offsets = _offsets(params.search_radius_m, params.candidate_step_m)
        self.nominal = np.asarray(params.nominal_xy, float)
        self.hips = np.asarray(params.hips_xy, float)

    def body_xy_after(self, centre_x: float, n_quarters: float) -> float:
        return centre_x + n_quarters * self.p.stride_m / 4

    def _candidates(self, grid: FootholdGrid, feet: np.ndarray, leg: int, body_td: np.ndarray,
                    next_leg: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Scored candidates for `leg`: (xyz (N, 3), cost (N,), nominal (2,)); infeasible dropped."""
        p = self.p
        lead = 3 * p.stride_m / 8
        nominal = body_td + self.nominal[leg] + np.array([lead, 0.0])
        xy = nominal + self.offsets
        cost = grid.cost_at(xy[:, 0], xy[:, 1])
        z = grid.height_at(xy[:, 0], xy[:, 1]) + p.foot_radius_m
        d2 = ((xy - nominal) ** 2).sum(axis=1) / (p.search_radius_m ** 2)
        cost = cost + p.kinematic_weight * d2
        # Reachability from the body at touch-down and at this leg's next lift-off.
        others = [j for j in range(4) if j != leg]
        ground = np.mean(feet[others, 2])
        feas = np.isfinite(cost)
        for body_xy in (body_td, body_td + np.array([3 * p.stride_m / 4, 0.0])):
            hip = body_xy + self.hips[leg]
            dx = xy[:, 0] - hip[0]
            dy = xy[:, 1] - hip[1]
            body_z = 0.25 * (3 * ground + z) + p.body_height_m - p.foot_radius_m
            drop = body_z - z
            feas &= (np.abs(dx) <= p.reach_x_m) & (drop >= p.min_hip_drop_m)
            feas &= dx * dx + dy * dy + drop * drop <= p.reach_m ** 2
        # Static stability of the next swing: its support triangle holds the COG with the margin.
        if next_leg != leg:
            fixed = [j for j in range(4) if j not in (leg, next_leg)]
            r = _inradius_many(feet[fixed[0], :2], feet[fixed[1], :2], xy)
            feas &= r >= p.margin_m + p.stability_slack_m
        pts = np.column_stack([xy, z])
        return pts[feas], cost[feas], nominal

    def plan(self, grid: FootholdGrid, feet_world: np.ndarray, next_index: int) -> Plan:
        """Plan horizon_steps footsteps starting with order[next_index] from the feet (4, 3)."""
        t0 = time.perf_counter()
        p = self.p
        feet0 = np.asarray(feet_world, float).copy()
        centre = feet0[:, :2].mean(axis=0)
        # Beam of (total cost, feet, steps).
        beam = [(0.0, feet0, [])]
        for i in range(p.horizon_steps):
            k = (next_index + i) % 4
            leg = self.order[k]
            next_leg = self.order[(k + 1) % 4]
            body_td = np.array([self.body_xy_after(centre[0], i + 1),
                                centre[1] + (p.path_y_m - centre[1]) * min(1.0, 0.25 * (i + 1))])
            expanded = []
            for total, feet, steps in beam:
                pts, cost, nominal = self._candidates(grid, feet, leg, body_td, next_leg)
                if cost.size == 0:
                    continue
                best = np.argsort(cost, kind="stable")[:p.beam_width]
                for b in best:
                    f2 = feet.copy()
                    f2[leg] = pts[b]
                    expanded.append((total + float(cost[b]), f2,
                                     steps + [Step(leg, pts[b].copy(), nominal, float(cost[b]))]))
            if not expanded:
                if i == 0:
                    return Plan(False, [], f"no reachable, stable, affordable foothold for "
                                f"leg {leg} near {np.round(body_td, 3).tolist()}",
                                time.perf_counter() - t0, grid.version)
                break          # the far end of the horizon may be blocked; step 0 still stands
            expanded.sort(key=lambda e: e[0])
            beam = expanded[:p.beam_width]
        steps = beam[0][2]
        return Plan(True, steps, "", time.perf_counter() - t0, grid.version)
