"""Foothold cost: the terrain cost map plus the terms that matter for a ball foot.

Grid terms (one pass per map): slope within the foot radius (rims are rejected outright), local
roughness, and distance to edges and cracks (the largest drop within a few centimetres). The
kinematic term (distance from the nominal foothold, reachability) is per candidate, in the planner.
Height maps are H[ix, iy] with cell_m and origin_xy (world xy of cell (0, 0)), NaN unknown.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FootholdWeights:
    terrain: float = 1.0          # the perception cost map, [0, 1]
    slope: float = 1.0            # per unit slope (rise over run) within the foot radius
    roughness: float = 60.0       # per metre of height standard deviation in the patch
    edge: float = 12.0            # per metre of drop within the edge radius
    max_slope: float = 0.3        # slope above this within the foot radius is a rim: rejected
    max_drop_m: float = 0.035     # a drop larger than this next to the foot: rejected
    max_rise_m: float = 0.05      # a wall this much higher right next to the foot: rejected
    foot_radius_m: float = 0.01
    edge_radius_m: float = 0.02
    rough_radius_m: float = 0.015
    leg_radius_m: float = 0.008   # shank radius plus a little, for shank clearance
    relaxed_penalty: float = 1.0  # added cost of a rim/drop foothold in the last-resort grid
    # slope is measured where the ball foot rests (the terrain dilated by the ball): the height it
    # can lose by sliding up to slide_m, over slide_m. A pocket between rocks holds the ball (0);
    # a rim or the flank of a rock does not. (The steepest cell within the foot radius, the
    # earlier measure, also rejected every pocket: on 12 cm jagged rock almost no cell passed.)
    ball_slope: bool = True
    slide_m: float = 0.015
    # The no-fill ablation: unknown cells are left out of every feature (slope, drops, walls,
    # roughness, clearance) instead of counting as obstacles; they are still never footholds.
    ignore_missing: bool = False


@dataclass
class MapSnapshot:
    """One version of the terrain map as the planner sees it."""

    heights: np.ndarray                  # (nx, ny) m, NaN unknown
    cell_m: float
    origin_xy: tuple
    cost: np.ndarray | None = None       # terrain cost in [0, 1], same shape, or None
    upper_bound: np.ndarray | None = None  # line-of-sight bound, +inf unconstrained, or None
    version: int = 0

    def index(self, x, y):
        ix = np.rint((np.asarray(x, float) - self.origin_xy[0]) / self.cell_m).astype(np.int64)
        iy = np.rint((np.asarray(y, float) - self.origin_xy[1]) / self.cell_m).astype(np.int64)
        return ix, iy

    def inside(self, ix, iy):
        nx, ny = self.heights.shape
        return (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)

    def height_at(self, x, y, default: float = np.nan):
        ix, iy = self.index(x, y)
        ins = self.inside(ix, iy)
        out = np.full(np.shape(ix), default, dtype=float)
        out[ins] = self.heights[ix[ins], iy[ins]]
        return out


class StaticMapSource:
    """A map provider that always returns the same snapshot (the oracle's true map)."""

    def __init__(self, snapshot: MapSnapshot):
        self.snapshot = snapshot

    def latest(self) -> MapSnapshot:
        return self.snapshot


def _shifts(r_cells: int):
    return [(dx, dy) for dx in range(-r_cells, r_cells + 1) for dy in range(-r_cells, r_cells + 1)
            if dx * dx + dy * dy <= r_cells * r_cells]


def _disc_reduce(H: np.ndarray, r_cells: int, op) -> np.ndarray:
    """max or min of H over a disc of r_cells around each cell (edge cells padded by replication)."""
    p = np.pad(H, r_cells, mode="edge")
    nx, ny = H.shape
    out = None
    for dx, dy in _shifts(r_cells):
        v = p[r_cells + dx:r_cells + dx + nx, r_cells + dy:r_cells + dy + ny]
        out = v.copy() if out is None else op(out, v, out=out)
    return out


def ball_surface(H: np.ndarray, cell_m: float, radius_m: float, fmax=np.maximum) -> np.ndarray:
    """Lowest point of a ball of radius_m resting on H centred over each cell (m): the terrain
    dilated by the ball's underside (a pocket narrower than the ball holds it up)."""
    r = max(1, int(math.floor(radius_m / cell_m + 1e-9)))
    p = np.pad(H, r, mode="edge")
    nx, ny = H.shape
    out = H.copy()
    for dx, dy in _shifts(r):
        d2 = (dx * dx + dy * dy) * cell_m * cell_m
        if d2 == 0.0 or d2 > radius_m * radius_m:
            continue
        bump = math.sqrt(radius_m * radius_m - d2) - radius_m        # <= 0: the ball's curve
        out = fmax(out, p[r + dx:r + dx + nx, r + dy:r + dy + ny] + bump)
    return out


def slide_slope(B: np.ndarray, cell_m: float, slide_m: float, fmin=np.minimum) -> np.ndarray:
    """Height the resting ball (surface B) can lose by sliding up to slide_m, over slide_m."""
    r = max(1, int(round(slide_m / cell_m)))
    low = _disc_reduce(B, r, fmin)
    return np.maximum(B - low, 0.0) / (r * cell_m)


def _box_mean(H: np.ndarray, r_cells: int) -> np.ndarray:
    k = 2 * r_cells + 1
    p = np.pad(H, r_cells, mode="edge")
    c = np.cumsum(np.cumsum(p, axis=0), axis=1)
    c = np.pad(c, ((1, 0), (1, 0)))
    nx, ny = H.shape
    s = c[k:k + nx, k:k + ny] - c[:nx, k:k + ny] - c[k:k + nx, :ny] + c[:nx, :ny]
    return s / (k * k)


@dataclass
class FootholdGrid:
    """The combined foothold cost of one map version; +inf where a foot must not go."""

    cost: np.ndarray
    heights: np.ndarray                  # NaN filled with the local maximum, for clearance
    cell_m: float
    origin_xy: tuple
    version: int = 0
    terms: dict = field(default_factory=dict)
    heights_dilated: np.ndarray | None = None   # max height within a leg's radius, for clearance
    cost_relaxed: np.ndarray | None = None      # rims and drops allowed up to ~2× the limits
    foot_heights: np.ndarray | None = None      # where the ball foot's bottom rests over each cell

    def index(self, x, y):
        ix = np.rint((np.asarray(x, float) - self.origin_xy[0]) / self.cell_m).astype(np.int64)
        iy = np.rint((np.asarray(y, float) - self.origin_xy[1]) / self.cell_m).astype(np.int64)
        return ix, iy

    def lookup(self, grid: np.ndarray, x, y, outside: float):
        ix, iy = self.index(x, y)
        nx, ny = grid.shape
        ins = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        out = np.full(np.shape(ix), outside, dtype=float)
        out[ins] = grid[ix[ins], iy[ins]]
        return out

    def cost_at(self, x, y, relaxed: bool = False):
        grid = self.cost_relaxed if relaxed and self.cost_relaxed is not None else self.cost
        return self.lookup(grid, x, y, np.inf)

    def height_at(self, x, y):
        return self.lookup(self.heights, x, y, np.nan)

    def foot_height_at(self, x, y):
        """Height of the ball foot's lowest point when it rests centred over (x, y): above the
        terrain there when a neighbouring rock holds it up (a pocket)."""
        return self.lookup(self.heights if self.foot_heights is None else self.foot_heights,
                           x, y, np.nan)

    def clearance_height_at(self, x, y):
        """Highest terrain within a leg's radius of (x, y); outside the map counts as flat 0."""
        return self.lookup(self.heights_dilated, x, y, 0.0)

    def max_height_along(self, a_xy, b_xy, radius_m: float) -> float:
        """Highest terrain within radius_m of the segment a→b (m); unknown cells count as high."""
        L = float(np.hypot(b_xy[0] - a_xy[0], b_xy[1] - a_xy[1]))
        n = max(2, int(np.ceil(L / self.cell_m)) + 1)
        s = np.linspace(0.0, 1.0, n)
        xs = a_xy[0] + s * (b_xy[0] - a_xy[0])
        ys = a_xy[1] + s * (b_xy[1] - a_xy[1])
        r = int(np.ceil(radius_m / self.cell_m))
        ix, iy = self.index(xs, ys)
        nx, ny = self.heights.shape
        best = -np.inf
        for dx, dy in _shifts(r):
            jx, jy = np.clip(ix + dx, 0, nx - 1), np.clip(iy + dy, 0, ny - 1)
            best = max(best, float(self.heights[jx, jy].max()))
        return best


def foothold_grid(snap: MapSnapshot, w: FootholdWeights = FootholdWeights()) -> FootholdGrid:
    """Combine the terrain cost with slope, roughness and edge terms into one foothold cost grid."""
    H = np.asarray(snap.heights, float)
    c = snap.cell_m
    unknown = ~np.isfinite(H)
    r_edge = max(1, int(round(w.edge_radius_m / c)))
    r_foot = max(1, int(round(w.foot_radius_m / c)))
    r_rough = max(1, int(round(w.rough_radius_m / c)))
    # Unknown cells: forbidden as footholds; for clearance as high as they may be, the
    # line-of-sight upper bound where there is one, else the highest known height.
    Hf = np.where(unknown, np.nan, H)
    fill_hi = np.nanmax(Hf) if np.isfinite(Hf).any() else 0.0
    if w.ignore_missing:
        return _foothold_grid_ignoring_missing(snap, H, unknown, w)
    else:
        hi = np.full_like(H, fill_hi)
        if snap.upper_bound is not None:
            ub = np.asarray(snap.upper_bound, float)
            hi = np.where(np.isfinite(ub), np.minimum(ub, fill_hi), fill_hi)
        Hc = np.where(unknown, hi, H)
    if w.ball_slope:
        feet_h = ball_surface(Hc, c, w.foot_radius_m)
        slope_foot = slide_slope(feet_h, c, w.slide_m)
    else:
        feet_h = None
        gx, gy = np.gradient(Hc, c)
        slope_foot = _disc_reduce(np.hypot(gx, gy), r_foot, np.maximum)
    hmin = _disc_reduce(Hc, r_edge, np.minimum)
    hmax = _disc_reduce(Hc, r_edge, np.maximum)
    drop = np.maximum(Hc - hmin, 0.0)
    rise = np.maximum(hmax - Hc, 0.0)
    mean = _box_mean(Hc, r_rough)
    var = np.maximum(_box_mean(Hc * Hc, r_rough) - mean * mean, 0.0)
    rough = np.sqrt(var)
    terrain = np.zeros_like(H) if snap.cost is None else np.nan_to_num(snap.cost, nan=1.0)
    cost = (w.terrain * terrain + w.slope * slope_foot + w.roughness * rough
            + w.edge * np.maximum(drop, 0.5 * rise))
    bad = (slope_foot > w.max_slope) | (drop > w.max_drop_m) | (rise > w.max_rise_m) | _disc_reduce(
        unknown.astype(float), r_foot, np.maximum).astype(bool)
    # Last resort when nothing passes: rims and drops up to about twice the limits, at a price.
    worse = (slope_foot > 2 * w.max_slope) | (drop > 1.7 * w.max_drop_m) | (
        rise > 1.5 * w.max_rise_m) | _disc_reduce(unknown.astype(float), r_foot, np.maximum).astype(bool)
    cost_relaxed = np.where(worse, np.inf, cost + np.where(bad, w.relaxed_penalty, 0.0))
    cost = np.where(bad, np.inf, cost)
    dil = _disc_reduce(Hc, max(1, int(round(w.leg_radius_m / c))), np.maximum)
    return FootholdGrid(cost=cost, heights=Hc, cell_m=c, origin_xy=tuple(snap.origin_xy),
                        version=snap.version, heights_dilated=dil, cost_relaxed=cost_relaxed,
                        foot_heights=feet_h,
                        terms={"slope": slope_foot, "rough": rough, "drop": drop, "rise": rise})


def _foothold_grid_ignoring_missing(snap: MapSnapshot, H: np.ndarray, unknown: np.ndarray,
                                    w: FootholdWeights) -> FootholdGrid:
    """foothold_grid for the no-fill ablation: every feature over the known cells only (NaN-
    ignoring reductions), as if the unknown ones were not there; they stay non-footholds, and
    for clearance they count as high as their known neighbours."""
    c = snap.cell_m
    r_edge = max(1, int(round(w.edge_radius_m / c)))
    r_foot = max(1, int(round(w.foot_radius_m / c)))
    r_rough = max(1, int(round(w.rough_radius_m / c)))
    Hn = np.where(unknown, np.nan, H)
    if w.ball_slope:
        # where the ball rests over known cells; unknown cells take no part in its slide either
        feet_n = np.where(unknown, np.nan, ball_surface(Hn, c, w.foot_radius_m, np.fmax))
        with np.errstate(invalid="ignore"):
            slope_foot = np.nan_to_num(slide_slope(feet_n, c, w.slide_m, np.fmin), nan=0.0)
    else:
        feet_n = None
        with np.errstate(invalid="ignore"):
            gx, gy = np.gradient(Hn, c)
            slope = np.nan_to_num(np.hypot(gx, gy), nan=0.0)
        slope_foot = _disc_reduce(slope, r_foot, np.maximum)
    hmin = _disc_reduce(Hn, r_edge, np.fmin)
    hmax = _disc_reduce(Hn, r_edge, np.fmax)
    drop = np.nan_to_num(np.maximum(Hn - hmin, 0.0), nan=0.0)
    rise = np.nan_to_num(np.maximum(hmax - Hn, 0.0), nan=0.0)
    known = (~unknown).astype(float)
    Hz = np.where(unknown, 0.0, H)
    n = np.maximum(_box_mean(known, r_rough), 1e-9)
    mean = _box_mean(Hz, r_rough) / n
    rough = np.sqrt(np.maximum(_box_mean(Hz * Hz, r_rough) / n - mean * mean, 0.0))
    terrain = np.zeros_like(H) if snap.cost is None else np.nan_to_num(snap.cost, nan=0.0)
    cost = (w.terrain * terrain + w.slope * slope_foot + w.roughness * rough
            + w.edge * np.maximum(drop, 0.5 * rise))
    bad = (slope_foot > w.max_slope) | (drop > w.max_drop_m) | (rise > w.max_rise_m) | unknown
    worse = (slope_foot > 2 * w.max_slope) | (drop > 1.7 * w.max_drop_m) | (
        rise > 1.5 * w.max_rise_m) | unknown
    cost_relaxed = np.where(worse, np.inf, cost + np.where(bad, w.relaxed_penalty, 0.0))
    cost = np.where(bad, np.inf, cost)
    near = _disc_reduce(Hn, 2 * r_edge, np.fmax)
    lowest = float(np.nanmin(Hn)) if (~unknown).any() else 0.0
    Hc = np.where(unknown, np.where(np.isfinite(near), near, lowest), H)
    dil = _disc_reduce(Hc, max(1, int(round(w.leg_radius_m / c))), np.maximum)
    feet_h = None if feet_n is None else np.where(np.isfinite(feet_n), feet_n, Hc)
    return FootholdGrid(cost=cost, heights=Hc, cell_m=c, origin_xy=tuple(snap.origin_xy),
                        version=snap.version, heights_dilated=dil, cost_relaxed=cost_relaxed,
                        foot_heights=feet_h,
                        terms={"slope": slope_foot, "rough": rough, "drop": drop, "rise": rise})
