"""Foothold cost: the terrain cost map plus the terms that matter for a ball foot.

Grid terms (one pass per map): slope where the ball foot rests (what it can lose by sliding;
rims are rejected outright), local roughness, and distance to edges and cracks (the largest drop
within a few centimetres). The kinematic term (distance from the nominal foothold, reachability)
is per candidate, in the planner.
Height maps are H[ix, iy] with cell_m and origin_xy (world xy of cell (0, 0)), NaN unknown.
"""
from __future__ import annotations

import dataclasses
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
    # A foot rests only on a firm cell (MapSnapshot.measured) with at least firm_share of the
    # square within the foot radius firm: a filled or single-view cell can be centimetres off (a
    # filled rock top 45 mm too low), and the ball slides off the rock it was not aimed at. The
    # last-resort grid allows them at relaxed_penalty.
    firm_footholds: bool = True
    firm_share: float = 0.5


@dataclass
class MapSnapshot:
    """One version of the terrain map as the planner sees it."""

    heights: np.ndarray                  # (nx, ny) m, NaN unknown
    cell_m: float
    origin_xy: tuple
    cost: np.ndarray | None = None       # terrain cost in [0, 1], same shape, or None
    upper_bound: np.ndarray | None = None  # line-of-sight bound, +inf unconstrained, or None
    version: int = 0
    # heights of the cells measured and confirmed (onboard: firm, seen from two viewpoints),
    # NaN elsewhere, or None: every known cell. The others (filled, single-view) shape clearance
    # and features but bear a foot only as a last resort (FootholdWeights.firm_footholds).
    measured: np.ndarray | None = None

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


_SHIFT_ARRAYS: dict[int, np.ndarray] = {}


def _shift_array(r_cells: int) -> np.ndarray:
    """_shifts(r_cells) as an (S, 2) int64 array (made once per radius)."""
    a = _SHIFT_ARRAYS.get(r_cells)
    if a is None:
        a = _SHIFT_ARRAYS[r_cells] = np.array(_shifts(r_cells), dtype=np.int64).reshape(-1, 2)
    return a


def _disc_reduce(H: np.ndarray, r_cells: int, op) -> np.ndarray:
    """max or min of H over a disc of r_cells around each cell (edge cells padded by replication).

    Row by row: the disc's row at offset dx is a run of 2 h + 1 cells, h = ⌊√(r² − dx²)⌋; the
    runs along y are widened one cell a side at a time, then combined over the rows (about 4 r
    passes instead of one per disc cell). A max or a min does not depend on the order, so the
    result is the plain reduction's exactly."""
    p = np.pad(H, r_cells, mode="edge")
    nx, ny = H.shape
    r = r_cells
    half = [math.isqrt(r * r - dx * dx) for dx in range(-r, r + 1)]
    runs = [p[:, r:r + ny].copy()]
    for h in range(1, max(half) + 1):
        w = op(p[:, r - h:r - h + ny], p[:, r + h:r + h + ny])
        runs.append(op(runs[-1], w, out=w))
    out = None
    for dx, h in zip(range(-r, r + 1), half):
        v = runs[h][r + dx:r + dx + nx]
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
    """Mean of H over the (2 r + 1)² square around each cell (edges padded by replication).
    Summed shift by shift, rows then columns, rather than by cumulative sums: each cell's sum
    then depends on its own square only, in the same order wherever the array starts, so a
    window of the map gives the same bits as the whole map (incremental grids rely on it)."""
    k = 2 * r_cells + 1
    p = np.pad(H, r_cells, mode="edge")
    nx, ny = H.shape
    rows = p[0:nx].copy()
    for d in range(1, k):
        rows += p[d:d + nx]
    s = rows[:, 0:ny].copy()
    for d in range(1, k):
        s += rows[:, d:d + ny]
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
    basis: dict | None = field(default=None, repr=False)   # the inputs, for an incremental update

    def index(self, x, y):
        ix = np.rint((np.asarray(x, float) - self.origin_xy[0]) / self.cell_m).astype(np.int64)
        iy = np.rint((np.asarray(y, float) - self.origin_xy[1]) / self.cell_m).astype(np.int64)
        return ix, iy

    def lookup(self, grid: np.ndarray, x, y, outside: float):
        ix, iy = self.index(x, y)
        nx, ny = grid.shape
        ins = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        inside = grid[np.clip(ix, 0, nx - 1), np.clip(iy, 0, ny - 1)]
        return np.where(ins, inside, outside).astype(float, copy=False)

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
        # every shift of the disc at once (this runs in the tick that starts a swing): per shift
        # the highest cell along the path, a shift with an unknown (NaN) cell left out, as the
        # running max(best, ·) over the shifts did
        sh = _shift_array(r)
        jx = np.clip(ix[:, None] + sh[:, 0], 0, nx - 1)
        jy = np.clip(iy[:, None] + sh[:, 1], 0, ny - 1)
        per_shift = self.heights[jx, jy].max(axis=0)
        per_shift = per_shift[~np.isnan(per_shift)]
        return float(per_shift.max()) if per_shift.size else -np.inf


def foothold_grid(snap: MapSnapshot, w: FootholdWeights = FootholdWeights(),
                  previous: FootholdGrid | None = None) -> FootholdGrid:
    """Combine the terrain cost with slope, roughness and edge terms into one foothold cost grid.

    With `previous`, the grid of an earlier version of the same map (same shape, cell, origin and
    weights), only the cells whose inputs changed and the features' support around them are
    recomputed; the rest is taken from `previous`. The result is the full build's, bit for bit.
    `previous` is never written to (the tick may still be reading it)."""
    basis = _basis(snap, w)
    if previous is None or not _compatible(previous.basis, basis):
        out = _features(basis, w, (slice(None), slice(None)))
    else:
        out = _update(previous, basis, w)
    if "far" in out:
        basis["far"] = out.pop("far")     # no-fill: where the lowest known height stands in
    return FootholdGrid(cost=out["cost"], heights=out["heights"], cell_m=snap.cell_m,
                        origin_xy=tuple(snap.origin_xy), version=snap.version,
                        heights_dilated=out["dil"], cost_relaxed=out["cost_relaxed"],
                        foot_heights=out["foot"], terms={k: out[k] for k in ("slope", "rough", "drop", "rise")}, basis=basis)


def _radii(w: FootholdWeights, cell_m: float) -> dict:
    r = lambda m: max(1, int(round(m / cell_m)))  # noqa: E731
    return {"edge": r(w.edge_radius_m), "foot": r(w.foot_radius_m), "rough": r(w.rough_radius_m),
            "leg": r(w.leg_radius_m), "slide": r(w.slide_m)}


def _support_cells(w: FootholdWeights, cell_m: float) -> int:
    """How far (cells) a change of the grid's inputs reaches into its outputs."""
    r = _radii(w, cell_m)
    # slope: a central difference, then the foot disc; no-fill clearance heights: the nearest
    # known height within two edge radii, then the leg disc
    reach = max(1 + r["foot"], r["edge"], r["rough"], r["leg"])
    if w.ball_slope:         # the ball's rest, then its slide
        reach = max(reach, int(math.floor(w.foot_radius_m / cell_m + 1e-9)) + r["slide"])
    return max(reach, 2 * r["edge"] + r["leg"]) if w.ignore_missing else reach


def _basis(snap: MapSnapshot, w: FootholdWeights) -> dict:
    """The grid's inputs after its only global steps (elementwise, and the highest or lowest known
    height): every output cell is a local function of these within _support_cells."""
    H = np.asarray(snap.heights, float)
    unknown = ~np.isfinite(H)
    any_known = not unknown.all()
    out = {"shape": H.shape, "cell_m": snap.cell_m, "origin_xy": tuple(snap.origin_xy),
           "weights": w, "unknown": unknown}
    meas = getattr(snap, "measured", None)
    # cells that bear no foot of the strict grid (unknown, or known but not firm); None: unknown
    out["loose"] = (unknown | ~np.isfinite(meas)) if (w.firm_footholds and meas is not None) else None
    if w.ignore_missing:
        out["field"] = np.where(unknown, np.nan, H)
        out["terrain"] = np.zeros_like(H) if snap.cost is None else np.nan_to_num(snap.cost, nan=0.0)
        out["lowest"] = float(np.min(H[~unknown])) if any_known else 0.0
        return out
    # Unknown cells: forbidden as footholds; for clearance as high as they may be, the
    # line-of-sight upper bound where there is one, else the highest known height.
    fill_hi = float(np.max(H[~unknown])) if any_known else 0.0
    hi = np.full_like(H, fill_hi)
    if snap.upper_bound is not None:
        ub = np.asarray(snap.upper_bound, float)
        hi = np.where(np.isfinite(ub), np.minimum(ub, fill_hi), fill_hi)
    out["field"] = np.where(unknown, hi, H)
    out["terrain"] = np.zeros_like(H) if snap.cost is None else np.nan_to_num(snap.cost, nan=1.0)
    out["fill_hi"] = fill_hi
    # cells whose whole support is unknown at that height: their outputs are constants
    out["deep"] = _shrink(unknown & (out["field"] == fill_hi), _support_cells(w, snap.cell_m))
    return out


def _compatible(a: dict | None, b: dict) -> bool:
    return a is not None and all(a[k] == b[k] for k in ("shape", "cell_m", "origin_xy", "weights"))


def _differs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        return (a != b) & ~(np.isnan(a) & np.isnan(b))


def _update(previous: FootholdGrid, basis: dict, w: FootholdWeights) -> dict:
    """The previous grid's outputs with the window around the changed inputs recomputed.

    The one global input (the highest known height, which unknown cells out of every line of
    sight take; the lowest known one in no-fill) changes with most frames and reaches every
    unknown cell. Where a cell's whole support is such cells, its outputs are that height's
    constants, set without a window; only the band around them is recomputed."""
    pb = previous.basis
    R = _support_cells(w, basis["cell_m"])
    changed = (_differs(basis["field"], pb["field"]) | (basis["unknown"] != pb["unknown"])
               | _differs(basis["terrain"], pb["terrain"]))
    if basis["loose"] is not None or pb["loose"] is not None:
        changed |= _or_unknown(basis) != _or_unknown(pb)
    old = {"cost": previous.cost, "cost_relaxed": previous.cost_relaxed, "heights": previous.heights,
           "dil": previous.heights_dilated, "foot": previous.foot_heights, **previous.terms}
    if w.ignore_missing:
        old["far"] = pb["far"]
        moved = basis["lowest"] != pb["lowest"]
        need = _grow(changed, R)
    else:
        moved = basis["fill_hi"] != pb["fill_hi"]
        need = _grow(changed, R) & ~basis["deep"]
    rows = np.flatnonzero(need.any(axis=1))
    if rows.size == 0 and not moved:
        if not w.ignore_missing and (basis["deep"] & ~pb["deep"]).any():
            rows = None          # newly uniform cells only: handled below
        else:
            return old           # nothing changed: share the arrays (never written)
    out = {k: a.copy() for k, a in old.items() if k != "heights" or w.ignore_missing}
    if not w.ignore_missing:
        out["heights"] = basis["field"]          # the clearance heights are the basis itself
    if w.ignore_missing:
        if moved:
            # clearance heights of unknown cells far from any known one are the lowest known
            # height, and so is their leg-disc maximum where the whole disc is such cells (any
            # other cell there is at least the lowest known height, so it alone sets the maximum)
            r = _radii(w, basis["cell_m"])
            np.copyto(out["heights"], basis["lowest"], where=pb["far"])
            np.copyto(out["foot"], basis["lowest"], where=pb["far"])    # unknown: the heights'
            deep = _disc_reduce(pb["far"].astype(float), r["leg"], np.minimum).astype(bool)
            np.copyto(out["dil"], basis["lowest"], where=deep)
    else:
        fresh = basis["deep"] if moved else basis["deep"] & ~pb["deep"]
        if fresh.any():
            for k, v in _uniform_outputs(basis["fill_hi"], w, basis["cell_m"], R).items():
                np.copyto(out[k], v, where=fresh)
    if rows is not None and rows.size:
        cols = np.flatnonzero(need.any(axis=0))
        nx, ny = basis["shape"]
        # the cells that may change, computed on a window grown by the support once more, so
        # no output kept sees the window's edge
        o0, o1, p0, p1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
        c0, c1 = max(o0 - R, 0), min(o1 + R, nx)
        d0, d1 = max(p0 - R, 0), min(p1 + R, ny)
        win = _features(basis, w, (slice(c0, c1), slice(d0, d1)))
        inner = (slice(o0 - c0, o1 - c0), slice(p0 - d0, p1 - d0))
        for k in out:
            if out[k] is not basis["field"]:
                out[k][o0:o1, p0:p1] = win[k][inner]
    return out


def _or_unknown(basis: dict) -> np.ndarray:
    """The cells that bear no strict foothold: not firm (where the map says), or unknown."""
    return basis["unknown"] if basis.get("loose") is None else basis["loose"]


def _grow(mask: np.ndarray, r_cells: int, outside: bool = False) -> np.ndarray:
    """Cells within a (2 r + 1)² square of a True cell (rows, then columns)."""
    return _square(mask, r_cells, np.logical_or, outside)


def _shrink(mask: np.ndarray, r_cells: int) -> np.ndarray:
    """Cells whose whole (2 r + 1)² square (clipped to the map) is True."""
    return _square(mask, r_cells, np.logical_and, True)


def _square(mask: np.ndarray, r_cells: int, op, outside: bool) -> np.ndarray:
    nx, ny = mask.shape
    p = np.pad(mask, r_cells, constant_values=outside)
    rows = p[0:nx].copy()
    for d in range(1, 2 * r_cells + 1):
        op(rows, p[d:d + nx], out=rows)
    out = rows[:, 0:ny].copy()
    for d in range(1, 2 * r_cells + 1):
        op(out, rows[:, d:d + ny], out=out)
    return out


def _uniform_outputs(height_m: float, w: FootholdWeights, cell_m: float, R: int) -> dict:
    """Every output of a cell whose whole support is unknown at the same clearance height."""
    n = 4 * R + 1
    patch = {"field": np.full((n, n), height_m), "unknown": np.ones((n, n), bool),
             "loose": None,
             "terrain": np.ones((n, n)), "cell_m": cell_m, "fill_hi": height_m}
    return {k: a[2 * R, 2 * R] for k, a in _features(patch, w, (slice(None), slice(None))).items()}


def _features(basis: dict, w: FootholdWeights, win: tuple) -> dict:
    """Every output array of the grid over the window `win` of the basis (pure, local)."""
    Hc, unknown, terrain = basis["field"][win], basis["unknown"][win], basis["terrain"][win]
    loose = basis["loose"][win] if basis.get("loose") is not None else None
    r = _radii(w, basis["cell_m"])
    c = basis["cell_m"]
    if w.ignore_missing:
        return _features_ignoring_missing(Hc, unknown, terrain, basis["lowest"], w, c, r)
    if w.ball_slope:
        foot = ball_surface(Hc, c, w.foot_radius_m)
        slope_foot = slide_slope(foot, c, w.slide_m)
    else:
        foot = Hc
        gx, gy = np.gradient(Hc, c)
        slope_foot = _disc_reduce(np.hypot(gx, gy), r["foot"], np.maximum)
    hmin = _disc_reduce(Hc, r["edge"], np.minimum)
    hmax = _disc_reduce(Hc, r["edge"], np.maximum)
    drop = np.maximum(Hc - hmin, 0.0)
    rise = np.maximum(hmax - Hc, 0.0)
    mean = _box_mean(Hc, r["rough"])
    var = np.maximum(_box_mean(Hc * Hc, r["rough"]) - mean * mean, 0.0)
    rough = np.sqrt(var)
    cost = (w.terrain * terrain + w.slope * slope_foot + w.roughness * rough
            + w.edge * np.maximum(drop, 0.5 * rise))
    near_unknown = _disc_reduce(unknown.astype(float), r["foot"], np.maximum).astype(bool)
    near_loose = near_unknown if loose is None else near_unknown | loose | (
        _box_mean(loose.astype(float), r["foot"]) > 1.0 - w.firm_share + 1e-9)
    bad = (slope_foot > w.max_slope) | (drop > w.max_drop_m) | (rise > w.max_rise_m) | near_loose
    # Last resort when nothing passes: rims and drops up to about twice the limits, at a price.
    worse = (slope_foot > 2 * w.max_slope) | (drop > 1.7 * w.max_drop_m) | (
        rise > 1.5 * w.max_rise_m) | near_unknown
    cost_relaxed = np.where(worse, np.inf, cost + np.where(bad, w.relaxed_penalty, 0.0))
    cost = np.where(bad, np.inf, cost)
    dil = _disc_reduce(Hc, r["leg"], np.maximum)
    return {"cost": cost, "cost_relaxed": cost_relaxed, "heights": Hc, "dil": dil, "foot": foot,
            "slope": slope_foot, "rough": rough, "drop": drop, "rise": rise}


def _features_ignoring_missing(Hn: np.ndarray, unknown: np.ndarray, terrain: np.ndarray,
                               lowest: float, w: FootholdWeights, c: float, r: dict) -> dict:
    """The no-fill ablation's features: every one over the known cells only (NaN-ignoring
    reductions), as if the unknown ones were not there; they stay non-footholds, and for
    clearance they count as high as their known neighbours (else as the lowest known height)."""
    if w.ball_slope:
        # where the ball rests over known cells; unknown cells take no part in its slide either
        feet_n = np.where(unknown, np.nan, ball_surface(Hn, c, w.foot_radius_m, np.fmax))
        with np.errstate(invalid="ignore"):
            slope_foot = np.nan_to_num(slide_slope(feet_n, c, w.slide_m, np.fmin), nan=0.0)
    else:
        feet_n = Hn
        with np.errstate(invalid="ignore"):
            gx, gy = np.gradient(Hn, c)
            slope = np.nan_to_num(np.hypot(gx, gy), nan=0.0)
        slope_foot = _disc_reduce(slope, r["foot"], np.maximum)
    hmin = _disc_reduce(Hn, r["edge"], np.fmin)
    hmax = _disc_reduce(Hn, r["edge"], np.fmax)
    drop = np.nan_to_num(np.maximum(Hn - hmin, 0.0), nan=0.0)
    rise = np.nan_to_num(np.maximum(hmax - Hn, 0.0), nan=0.0)
    known = (~unknown).astype(float)
    Hz = np.where(unknown, 0.0, Hn)
    n = np.maximum(_box_mean(known, r["rough"]), 1e-9)
    mean = _box_mean(Hz, r["rough"]) / n
    rough = np.sqrt(np.maximum(_box_mean(Hz * Hz, r["rough"]) / n - mean * mean, 0.0))
    cost = (w.terrain * terrain + w.slope * slope_foot + w.roughness * rough
            + w.edge * np.maximum(drop, 0.5 * rise))
    bad = (slope_foot > w.max_slope) | (drop > w.max_drop_m) | (rise > w.max_rise_m) | unknown
    worse = (slope_foot > 2 * w.max_slope) | (drop > 1.7 * w.max_drop_m) | (
        rise > 1.5 * w.max_rise_m) | unknown
    cost_relaxed = np.where(worse, np.inf, cost + np.where(bad, w.relaxed_penalty, 0.0))
    cost = np.where(bad, np.inf, cost)
    near = _disc_reduce(Hn, 2 * r["edge"], np.fmax)
    far = unknown & ~np.isfinite(near)
    Hc = np.where(far, lowest, np.where(unknown, near, Hn))
    dil = _disc_reduce(Hc, r["leg"], np.maximum)
    foot = np.where(np.isfinite(feet_n), feet_n, Hc)
    return {"cost": cost, "cost_relaxed": cost_relaxed, "heights": Hc, "dil": dil, "foot": foot,
            "slope": slope_foot, "rough": rough, "drop": drop, "rise": rise, "far": far}


def without_discs(grid: FootholdGrid, centres_xy, radius_m) -> FootholdGrid:
    """The grid with no foothold within radius_m of any of the centres (world xy): where a foot
    found no ground the map is wrong, and the planner must not send a foot back there. radius_m:
    one radius, or one per centre. The grid itself is not written to (the tick or the planner
    thread may be reading it)."""
    c = np.asarray(centres_xy, float).reshape(-1, 2)
    if c.size == 0:
        return grid
    radii = np.broadcast_to(np.asarray(radius_m, float), (len(c),))
    nx, ny = grid.cost.shape
    xs = grid.origin_xy[0] + grid.cell_m * np.arange(nx)
    ys = grid.origin_xy[1] + grid.cell_m * np.arange(ny)
    out = {}
    for name in ("cost", "cost_relaxed"):
        a = getattr(grid, name)
        if a is None:
            continue
        a = a.copy()
        for (cx, cy), radius_m in zip(c, radii):
            ix = np.flatnonzero(np.abs(xs - cx) <= radius_m)
            iy = np.flatnonzero(np.abs(ys - cy) <= radius_m)
            if ix.size == 0 or iy.size == 0:
                continue
            X, Y = np.meshgrid(xs[ix], ys[iy], indexing="ij")
            block = a[ix[0]:ix[-1] + 1, iy[0]:iy[-1] + 1]
            block[(X - cx) ** 2 + (Y - cy) ** 2 <= radius_m * radius_m] = np.inf
        out[name] = a
    return dataclasses.replace(grid, **out)
