"""Height-map fusion with localisation: each frame is aligned to the map by ICP, then fused.

HeightMap holds H[ix, iy] (NaN unknown), a per-cell variance, observation counts and the
line-of-sight upper bound (+inf unconstrained), on the grid convention of
sim_backend.terrain.Terrain (`origin_xy` is the centre of cell (0, 0)).

TerrainMapper.integrate(clouds, T_world_body_guess) is one frame of the onboard pipeline, pure
computation: the coarse cloud is aligned by point-to-plane ICP against the map (cell centres
with normals from the map's gradient) from the dead-reckoning guess; a correction beyond the
jump gate rejects the frame; otherwise the fine cloud is fused (inverse-variance per cell, with
outlier gating) and every camera-to-point ray lowers the upper bound.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field, replace

import numba as nb
import numpy as np

from perception import clouds as clouds_mod
from perception import icp as icp_mod
from perception import nn_index
from perception.clouds import FrameClouds
from perception.icp import IcpParams, IcpResult, TargetCloud, icp_point_to_plane, transform_points
from perception.los_bound import update_bound_and_free, update_upper_bound

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FusionParams:
    gate_sigma: float = 4.0          # reject a cell measurement beyond this many sigmas ...
    gate_floor_m: float = 0.01       # ... and beyond this absolute difference
    # gate cells already seen this many times: 1 gates the second frame too, so a mismatch that
    # arrived first is not averaged with the frame that contradicts it
    gate_min_count: int = 1
    min_var_m2: float = 1e-8         # variance floor of one frame's cell measurement
    # every n-th fine point casts a line-of-sight ray (and carves): neighbouring pixels' rays
    # cross nearly the same cells, so more rays mostly repeat the walk
    bound_stride: int = 4
    # Never trust one view: a cell is firm (HeightMap.firm, what the planner may stand on) once
    # a frame agrees with it whose sight line to the cell differs by at least confirm_angle_deg
    # from that of the cell's first observation. A mismatch repeats from the same viewpoint:
    # frames from a few cm further along the same sight line see the same patches with the
    # same perspective. The stereo pair's own two rays differ by B / z (8.6 deg at 0.4 m): a
    # view turned that much sees the cell as differently as the right camera does the left's.
    confirm_angle_deg: float = 8.0
    # ... and a cell is cleared (its height proven too high) once sight lines of two frames
    # whose viewpoints differ by confirm_angle_deg pass more than carve_tol_m below it: one
    # frame's ray may end at a mismatch itself. The sight lines used for this stop
    # carve_shorten_m (horizontally) before their point, so a wall's cells, whose points spread
    # over the wall's height, are not cleared by the rays to the wall's own foot (0: no carving)
    carve_tol_m: float = 0.015
    carve_shorten_m: float = 0.01
    # a cell's variance stays above its best frame's over this (see _fuse; 0: no cap)
    var_cap_ratio: float = 4.0
    # ... and a gated frame this many times more precise than the cell's best replaces it (0:
    # never). Far views of a steep cell (a rock's far rim, the foot of a wall) are biased the
    # same way from every viewpoint, so they agree and cap the cell's variance near their best
    # one's; a view 2x more precise (about 16 % nearer) that disagrees is the better estimate,
    # and, starting again, it is not firm until a view 8 deg apart agrees with it
    override_var_ratio: float = 2.0


@dataclass(frozen=True)
class MapperParams:
    fusion: FusionParams = FusionParams()
    # frame-to-map ICP: the guess is a prior, so directions the view barely constrains (a flat
    # pad: x, y, yaw) stay with dead reckoning instead of following stereo noise
    # a 1 mm Cauchy kernel: source points on walls and occlusion edges, whose surface has no
    # map cell under them, pair with the rock top or the ground beside it and pull the frame
    # sideways (a 5 mm kernel lets them; docs/perception.md). The
    # small kernel weighs the points less against the prior, so the yaw prior is looser (0.6 deg)
    icp: IcpParams = IcpParams(kernel_m=0.001, weak_ratio=0.0, prior_sigma_m=0.003,
                               prior_sigma_rad=math.radians(0.6), residual_sigma_m=0.003,
                               prior_tilt_sigma_rad=math.radians(0.1))
    icp_enabled: bool = True
    jump_gate_m: float = 0.05             # a larger ICP correction rejects the frame
    jump_gate_deg: float = 5.0
    min_map_cells: int = 500         # below this the map cannot anchor ICP: fuse at the guess
    target_stride: int = 1           # map cells subsampled for the ICP target
    max_target_points: int = 40_000
    target_margin_m: float = 0.05    # the ICP target covers the guessed cloud's footprint plus this
    index_cell_m: float = 0.02
    target_interior_only: bool = True
    target_max_slope: float = 1.5    # tan of the steepest map cell used as an ICP target
    target_min_count: int = 2        # ICP may use cells seen twice: the frontier is what overlaps
    # Normals from central differences of a stereo map are noisy (1-3 mm heights 10 mm apart:
    # 10-20 deg on a flat pad), and noisy normals invent x/y constraints on flat ground. Where
    # the map is flat-ish, fit a plane over target_normal_radius cells instead, leaving out
    # cells across a step steeper than target_fit_step_slope; steeper cells keep their own.
    target_normal_radius: int = 2
    target_fit_max_slope: float = 0.3
    target_fit_step_slope: float = 0.6
    # Frame to frame first, over the first f2f_frames frames that have a previous one (0: off):
    # there the view holds only the start pad and the board's edge, and the 5 mm cells' means
    # are not the surface the frame's points lie on, while the previous frame's own points are
    # (a precise range image aligns to them an order of magnitude better in yaw; figures in
    # docs/results.md). Each such frame is first aligned to the last fused frame's target
    # cloud from the guess (with the guess's prior); the map ICP then starts there, with that
    # pose as a prior of f2f_prior_sigma_*. Only a fit whose robust cost per pair is that of a
    # residual under f2f_max_residual_m is used: stereo's frame-to-frame fits (~1 mm noise, and
    # a view-dependent bias that a chain of them adds up, so they make rendered runs worse)
    # never pass it, a precise range image's do.
    f2f_frames: int = 20
    f2f_max_residual_m: float = 0.0004
    # Frame to frame also for depth matched from a stereo pair (FrameClouds.matched). Rendered
    # stereo's fits cost 3-8x the gate's cost per pair on the start pad, so they are never
    # used: by default they are not computed (nor the matched frames' target clouds).
    f2f_stereo: bool = False
    f2f_prior_sigma_m: float = 0.001
    f2f_prior_sigma_rad: float = math.radians(0.1)
    # A guess moved from the last estimate by visual odometry (integrate(..., visual=True)) is
    # off by the images' frame-to-frame error (~0.2 mm, ~0.02 deg), not the odometry's slip:
    # the map ICP takes it as a prior of these deviations (0: the dead-reckoning prior).
    vo_prior_sigma_m: float = 0.001
    vo_prior_sigma_rad: float = math.radians(0.1)


@dataclass
class FrameStats:
    seq: int
    accepted: bool
    reason: str
    icp: IcpResult | None
    correction: np.ndarray           # 4x4 applied to the guess (identity when not aligned)
    fused_cells: int = 0
    gated_cells: int = 0
    target_points: int = 0
    timings_s: dict = field(default_factory=dict)
    frame_icp: IcpResult | None = None    # the frame-to-frame alignment, from the guess

    @property
    def correction_m(self) -> float:
        return float(np.linalg.norm(self.correction[:3, 3]))

    @property
    def correction_deg(self) -> float:
        c = np.clip((np.trace(self.correction[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
        return math.degrees(math.acos(c))


# -- kernels --------------------------------------------------------------------------------------
EV_NONE, EV_STARTED, EV_AGREED, EV_GATED = 0, 1, 2, 3


@nb.njit(cache=True)
def _fuse(points, var, ox, oy, cell, H, W, MX, MY, count, conflict, vbest, acc_w, acc_wz, acc_wx,
          acc_wy, acc_n, touched, event, gate_sigma, gate_floor, gate_min_count, min_var,
          cap_ratio, override_ratio):
    """Fold one frame into the map. Returns (fused cells, gated cells, n): the frame touched the
    cells touched[:n], and event[i, j] says what
    the frame did to each cell it touched (EV_STARTED: a first estimate, new or replacing an
    outvoted or less precise one; EV_AGREED: fused; EV_GATED: gated, kept).

    A cell's weight is capped at cap_ratio over the best (smallest) frame variance it has had
    (0: no cap): frames from nearby viewpoints repeat each other's stereo error, so many far
    views are not better than a few, and a nearer view must still outweigh and pass the gate.
    A gated frame whose variance is override_ratio times below the cell's best (a view from
    half as far at 16) replaces the cell at once (0: never).

    A gated measurement counts as a conflict; once a cell has had more conflicts in a row than
    agreeing frames, its estimate (a mismatch that happened to arrive first) is replaced.
    """
    nx, ny = H.shape
    nt = 0
    for k in range(points.shape[0]):
        x, y, z = points[k, 0], points[k, 1], points[k, 2]
        if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)):
            continue
        i = int(math.floor((x - ox) / cell + 0.5))
        j = int(math.floor((y - oy) / cell + 0.5))
        if i < 0 or i >= nx or j < 0 or j >= ny:
            continue
        v = max(var[k], min_var)
        if acc_n[i, j] == 0:
            touched[nt, 0] = i
            touched[nt, 1] = j
            nt += 1
        w = 1.0 / v
        acc_w[i, j] += w
        acc_wz[i, j] += w * z
        acc_wx[i, j] += w * (x - (ox + i * cell))
        acc_wy[i, j] += w * (y - (oy + j * cell))
        acc_n[i, j] += 1
    fused = 0
    gated = 0
    for t in range(nt):
        i, j = touched[t, 0], touched[t, 1]
        n = acc_n[i, j]
        z_f = acc_wz[i, j] / acc_w[i, j]
        dx_f = acc_wx[i, j] / acc_w[i, j]
        dy_f = acc_wy[i, j] / acc_w[i, j]
        # neighbouring pixels share their matching error (the SGBM window), so a cell's frame
        # measurement is as uncertain as its mean point, not n times better
        v_f = max(n / acc_w[i, j], min_var)
        acc_w[i, j] = 0.0
        acc_wz[i, j] = 0.0
        acc_wx[i, j] = 0.0
        acc_wy[i, j] = 0.0
        acc_n[i, j] = 0
        if count[i, j] == 0:
            H[i, j] = z_f
            MX[i, j] = dx_f
            MY[i, j] = dy_f
            W[i, j] = 1.0 / v_f
            vbest[i, j] = v_f
            count[i, j] = 1
            event[i, j] = EV_STARTED
            fused += 1
            continue
        v_m = 1.0 / W[i, j]
        dz = z_f - H[i, j]
        if count[i, j] >= gate_min_count and abs(dz) > gate_floor and \
                dz * dz > gate_sigma * gate_sigma * (v_m + v_f):
            gated += 1
            conflict[i, j] += 1
            if conflict[i, j] > count[i, j] or (override_ratio > 0
                                                and v_f * override_ratio < vbest[i, j]):
                H[i, j] = z_f
                MX[i, j] = dx_f
                MY[i, j] = dy_f
                W[i, j] = 1.0 / v_f
                vbest[i, j] = v_f
                count[i, j] = 1
                conflict[i, j] = 0
                event[i, j] = EV_STARTED
            else:
                event[i, j] = EV_GATED
            continue
        conflict[i, j] = 0
        w_f = 1.0 / v_f
        s = 1.0 / (W[i, j] + w_f)
        H[i, j] = (W[i, j] * H[i, j] + w_f * z_f) * s
        MX[i, j] = (W[i, j] * MX[i, j] + w_f * dx_f) * s
        MY[i, j] = (W[i, j] * MY[i, j] + w_f * dy_f) * s
        W[i, j] += w_f
        if v_f < vbest[i, j]:
            vbest[i, j] = v_f
        if cap_ratio > 0 and W[i, j] > cap_ratio / vbest[i, j]:
            W[i, j] = cap_ratio / vbest[i, j]
        count[i, j] += 1
        event[i, j] = EV_AGREED
        fused += 1
    return fused, gated, nt


@nb.njit(cache=True)
def _centre_heights(H, MX, MY, count, min_count, cell, max_slope2):
    """Heights at the cell centres of the confirmed cells (NaN elsewhere).

    H holds the mean height of the points that fell in a cell, whose mean position (MX, MY off
    the centre) is not the centre: on a slope seen obliquely that alone is a few mm. Move each
    value to its centre along the local gradient (central differences of H)."""
    nx, ny = H.shape
    out = np.full((nx, ny), np.nan)
    for i in range(nx):
        for j in range(ny):
            if count[i, j] < min_count:
                continue
            h = H[i, j]
            gx = 0.0
            gy = 0.0
            if i > 0 and i + 1 < nx and count[i - 1, j] >= min_count and count[i + 1, j] >= min_count:
                gx = (H[i + 1, j] - H[i - 1, j]) / (2 * cell + MX[i + 1, j] - MX[i - 1, j])
            if j > 0 and j + 1 < ny and count[i, j - 1] >= min_count and count[i, j + 1] >= min_count:
                gy = (H[i, j + 1] - H[i, j - 1]) / (2 * cell + MY[i, j + 1] - MY[i, j - 1])
            if gx * gx + gy * gy > max_slope2:
                # across a wall the neighbours' difference is not the slope inside the cell
                out[i, j] = h
            else:
                out[i, j] = h - gx * MX[i, j] - gy * MY[i, j]
    return out


@nb.njit(cache=True)
def _plane_slope(H, i, j, r, cell, max_slope, gx0, gy0):
    """Least-squares slope of the known cells within r cells of (i, j) that can lie on one
    surface with it (no step steeper than max_slope between them); (gx0, gy0) if too few."""
    nx, ny = H.shape
    h0 = H[i, j]
    n = 0
    sx = sy = sh = sxx = sxy = syy = sxh = syh = 0.0
    for a in range(max(i - r, 0), min(i + r + 1, nx)):
        for b in range(max(j - r, 0), min(j + r + 1, ny)):
            h = H[a, b]
            if not np.isfinite(h):
                continue
            dx = (a - i) * cell
            dy = (b - j) * cell
            dh = h - h0
            if abs(dh) > max_slope * math.sqrt(dx * dx + dy * dy) + 0.5 * cell:
                continue
            n += 1
            sx += dx
            sy += dy
            sh += dh
            sxx += dx * dx
            sxy += dx * dy
            syy += dy * dy
            sxh += dx * dh
            syh += dy * dh
    if n < 6:
        return gx0, gy0
    # centred normal equations of dh = c + gx dx + gy dy
    cxx = sxx - sx * sx / n
    cxy = sxy - sx * sy / n
    cyy = syy - sy * sy / n
    cxh = sxh - sx * sh / n
    cyh = syh - sy * sh / n
    det = cxx * cyy - cxy * cxy
    if det <= 1e-6 * (cxx * cyy + 1e-300):
        return gx0, gy0
    return (cyy * cxh - cxy * cyh) / det, (cxx * cyh - cxy * cxh) / det


@nb.njit(cache=True)
def _difference(h_lo, h, h_hi, cell):
    """Slope at a cell from its two neighbours along one axis: central where both are known,
    one-sided where one is, 0 where neither is."""
    if np.isfinite(h_lo) and np.isfinite(h_hi):
        return (h_hi - h_lo) / (2 * cell)
    if np.isfinite(h_hi):
        return (h_hi - h) / cell
    if np.isfinite(h_lo):
        return (h - h_lo) / cell
    return 0.0


@nb.njit(cache=True)
def _map_target(H, MX, MY, ox, oy, cell, i0, i1, j0, j1, stride, interior_only, max_slope,
                normal_radius, fit_max_slope, fit_step_slope):
    """Cell centres (x, y, H) with unit normals from central differences of H, over a window.

    interior_only keeps cells whose four neighbours are known (no occlusion edges, where a
    cell's mean mixes a rock's top with the ground behind it); cells steeper than max_slope
    (walls, whose mean height depends on the viewpoint) are left out too.
    """
    nx, ny = H.shape
    m = 0
    for i in range(i0, i1, stride):
        for j in range(j0, j1, stride):
            if np.isfinite(H[i, j]):
                m += 1
    pts = np.empty((m, 3))
    nrm = np.empty((m, 3))
    k = 0
    for i in range(i0, i1, stride):
        for j in range(j0, j1, stride):
            h = H[i, j]
            if not np.isfinite(h):
                continue
            hl = H[i - 1, j] if i > 0 else np.nan
            hr = H[i + 1, j] if i + 1 < nx else np.nan
            hd = H[i, j - 1] if j > 0 else np.nan
            hu = H[i, j + 1] if j + 1 < ny else np.nan
            gx = _difference(hl, h, hr, cell)
            gy = _difference(hd, h, hu, cell)
            if interior_only and not (np.isfinite(hl) and np.isfinite(hr) and np.isfinite(hd)
                                      and np.isfinite(hu)):
                continue
            if gx * gx + gy * gy > max_slope * max_slope:
                continue
            if normal_radius > 0 and gx * gx + gy * gy < fit_max_slope * fit_max_slope:
                gx, gy = _plane_slope(H, i, j, normal_radius, cell, fit_step_slope, gx, gy)
            s = math.sqrt(gx * gx + gy * gy + 1.0)
            # the cell's value is the mean height of its points, so place it at their mean position
            pts[k, 0] = ox + i * cell + MX[i, j]
            pts[k, 1] = oy + j * cell + MY[i, j]
            pts[k, 2] = h
            nrm[k, 0] = -gx / s
            nrm[k, 1] = -gy / s
            nrm[k, 2] = 1.0 / s
            k += 1
    return pts[:k].copy(), nrm[:k].copy()


# -- the map ----------------------------------------------------------------------------------------
class HeightMap:
    """A fixed grid (board-sized or robot-centred) of fused heights and the upper bound."""

    def __init__(self, shape: tuple[int, int], origin_xy, cell_m: float, min_count: int = 3):
        nx, ny = int(shape[0]), int(shape[1])
        if nx < 1 or ny < 1:
            raise ValueError(f"height map shape must be positive, got {shape}")
        if not cell_m > 0:
            raise ValueError(f"cell_m must be > 0, got {cell_m}")
        self.cell_m = float(cell_m)
        self.origin_xy = (float(origin_xy[0]), float(origin_xy[1]))
        # a cell is known once this many frames agree on it: a stereo mismatch seen by one or two
        # frames only is not a height (single-view and two-view cells carry most of rendered
        # stereo's mismatches; docs/perception.md)
        self.min_count = int(min_count)
        # ICP targets at the cell centres with the raw cell means: the crawl's final error is
        # lower than with targets at the points' centroids (docs/perception.md)
        self.target_at_centroids = False
        self.heights = np.full((nx, ny), np.nan)    # running estimate, including unconfirmed cells
        self.weight = np.zeros((nx, ny))           # sum of inverse variances, 1/m^2
        self.offset_x = np.zeros((nx, ny))         # mean position of the cell's points, off its
        self.offset_y = np.zeros((nx, ny))         # centre (m)
        self.count = np.zeros((nx, ny), np.int32)
        self.conflict = np.zeros((nx, ny), np.int32)
        self.best_var = np.full((nx, ny), np.inf)  # the smallest frame variance fused per cell
        self.bound = np.full((nx, ny), np.inf)
        self._acc_w = np.zeros((nx, ny))
        self._acc_wz = np.zeros((nx, ny))
        self._acc_wx = np.zeros((nx, ny))
        self._acc_wy = np.zeros((nx, ny))
        self._acc_n = np.zeros((nx, ny), np.int32)
        self._touched = np.zeros((nx * ny, 2), np.int64)
        self._event = np.zeros((nx, ny), np.int8)
        self._n_touched = 0                 # the last frame's cells: touched[:n] (events to clear)
        # where each cell was first seen from, whether a second viewpoint confirmed it, where a
        # frame's sight line first proved it too high, and this frame's lowest shortened sight
        # line over each cell (for carving)
        self.first_cam = np.full((nx, ny, 3), np.nan)
        self.firm = np.zeros((nx, ny), bool)
        self.carve_cam = np.full((nx, ny, 3), np.nan)
        self.free = np.full((nx, ny), np.inf)
        self.carved = 0

    @classmethod
    def covering(cls, x_range_m, y_range_m, cell_m: float) -> "HeightMap":
        nx = int(math.floor((x_range_m[1] - x_range_m[0]) / cell_m + 1e-9)) + 1
        ny = int(math.floor((y_range_m[1] - y_range_m[0]) / cell_m + 1e-9)) + 1
        return cls((nx, ny), (x_range_m[0], y_range_m[0]), cell_m)

    @property
    def shape(self) -> tuple[int, int]:
        return self.heights.shape

    @property
    def variance(self) -> np.ndarray:
        with np.errstate(divide="ignore"):
            return np.where(self.count > 0, 1.0 / self.weight, np.inf)

    @property
    def known_cells(self) -> int:
        return int(np.count_nonzero(self.count >= self.min_count))

    def seed(self, heights: np.ndarray, bound: np.ndarray, sigma_m: float = 0.003) -> None:
        """Start from a map fused before (a restarted worker resumes from the last map it sent):
        its known cells count as confirmed with standard deviation sigma_m; the bound is kept."""
        H = np.asarray(heights, float)
        if H.shape != self.heights.shape or np.shape(bound) != self.heights.shape:
            raise ValueError(f"seed maps {H.shape} do not match the map {self.heights.shape}")
        k = np.isfinite(H)
        self.heights[k] = H[k]
        self.weight[k] = 1.0 / sigma_m ** 2
        self.best_var[k] = sigma_m ** 2
        self.count[k] = np.maximum(self.count[k], self.min_count)
        self.firm[k] = True
        np.minimum(self.bound, bound, out=self.bound)

    def estimate(self) -> np.ndarray:
        """H[ix, iy] at the cell centres of the confirmed cells, NaN elsewhere: the map other
        modules use."""
        return _centre_heights(self.heights, self.offset_x, self.offset_y, self.count,
                               self.min_count, self.cell_m, 1.0)

    def cell_index(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xy = np.asarray(xy, float)
        return (np.floor((xy[..., 0] - self.origin_xy[0]) / self.cell_m + 0.5).astype(np.int64),
                np.floor((xy[..., 1] - self.origin_xy[1]) / self.cell_m + 0.5).astype(np.int64))

    def firm_heights(self) -> np.ndarray:
        """The running heights of the firm cells (confirmed from a second viewpoint), NaN
        elsewhere."""
        return np.where(self.firm, self.heights, np.nan)

    def fuse(self, points_world: np.ndarray, var_m2: np.ndarray, p: FusionParams = FusionParams(),
             cam_pos_world: np.ndarray | None = None) -> tuple[int, int]:
        """Fold world points with per-point height variance in; returns (fused, gated) cells.

        With the camera's position, a cell becomes firm when a frame agrees with it whose sight
        line to the cell is p.confirm_angle_deg off that of its first observation (without it,
        every fused cell is firm)."""
        pts = np.ascontiguousarray(points_world, dtype=np.float64).reshape(-1, 3)
        var = np.ascontiguousarray(np.broadcast_to(np.asarray(var_m2, np.float64), (pts.shape[0],)))
        ev = self._event
        tt = self._touched
        # only the last frame's cells hold an event: clear those, not the whole map
        ev[tt[:self._n_touched, 0], tt[:self._n_touched, 1]] = EV_NONE
        f, g, n = _fuse(pts, var, self.origin_xy[0], self.origin_xy[1], self.cell_m, self.heights,
                        self.weight, self.offset_x, self.offset_y, self.count, self.conflict,
                        self.best_var, self._acc_w, self._acc_wz, self._acc_wx, self._acc_wy,
                        self._acc_n, tt, ev,
                        p.gate_sigma, p.gate_floor_m, p.gate_min_count, p.min_var_m2,
                        p.var_cap_ratio, p.override_var_ratio)
        self._n_touched = int(n)
        # first observations (new, or replacing an outvoted or less precise estimate: the
        # viewpoint that vouches for a cell is that of its current estimate) and agreeing frames
        ti, tj = tt[:n, 0], tt[:n, 1]
        e = ev[ti, tj]
        started = (ti[e == EV_STARTED], tj[e == EV_STARTED])
        ii, jj = ti[e == EV_AGREED], tj[e == EV_AGREED]
        if cam_pos_world is None:
            self.firm[started] = True
            self.firm[ii, jj] = True
        else:
            c = np.asarray(cam_pos_world, np.float64).reshape(3)
            self.firm[started] = False
            self.first_cam[started] = c
            self.carve_cam[started] = np.nan
            other = self._views_apart(ii, jj, self.first_cam[ii, jj], c, p.confirm_angle_deg)
            self.firm[ii[other], jj[other]] = True
        return int(f), int(g)

    def _views_apart(self, ii, jj, cams: np.ndarray, c: np.ndarray, angle_deg: float) -> np.ndarray:
        """Whether the sight lines from the cells (ii, jj) at their heights to cams and to c
        differ by at least angle_deg (False where cams is unknown)."""
        q = np.column_stack([self.origin_xy[0] + ii * self.cell_m,
                             self.origin_xy[1] + jj * self.cell_m, self.heights[ii, jj]])
        a = cams - q
        b = c - q
        with np.errstate(invalid="ignore"):
            cos = np.einsum("ij,ij->i", a, b) / np.sqrt(np.einsum("ij,ij->i", a, a)
                                                        * np.einsum("ij,ij->i", b, b))
            return cos <= math.cos(math.radians(angle_deg))

    def update_bound(self, cam_pos_world: np.ndarray, points_world: np.ndarray,
                     p: FusionParams | None = None) -> int:
        """Lower the line-of-sight bound along the sight lines to points_world and, given fusion
        parameters that carve, carve with the same sight lines in the same walk (see carve).
        Returns the number of cells cleared."""
        if p is None or p.carve_tol_m <= 0:
            update_upper_bound(self.bound, self.origin_xy, self.cell_m, cam_pos_world, points_world)
            return 0
        # free is +inf outside this walk's box (every walk sets its own box back to +inf)
        points_world = np.ascontiguousarray(points_world, dtype=np.float64)
        update_bound_and_free(self.bound, self.free, p.carve_shorten_m, self.origin_xy,
                              self.cell_m, cam_pos_world, points_world)
        box = self._ray_box(cam_pos_world, points_world)
        if box is None:
            return 0
        n = self._carve_proven(cam_pos_world, p, box)
        self.free[box] = np.inf
        return n

    def _ray_box(self, cam_pos_world, points_world) -> tuple[slice, slice] | None:
        """The cells sight lines from the camera to the points can pass over (None: none), a
        cell of margin around the cells of their ends: a segment stays within the box of its
        ends."""
        pts = np.ascontiguousarray(points_world, dtype=np.float64).reshape(-1, 3)
        c = np.asarray(cam_pos_world, np.float64).reshape(3)
        ok = np.isfinite(pts.sum(axis=1))     # a row's sum is finite iff all its values are
        if not ok.any():
            return None
        if not ok.all():
            pts = pts[ok]
        # reductions over contiguous columns (a strided (N, 2) min is 4x slower)
        x, y = pts[:, 0].copy(), pts[:, 1].copy()
        lo_xy = np.array([min(x.min(), c[0]), min(y.min(), c[1])])
        hi_xy = np.array([max(x.max(), c[0]), max(y.max(), c[1])])
        lo = np.floor((lo_xy - self.origin_xy) / self.cell_m + 0.5).astype(np.int64) - 1
        hi = np.floor((hi_xy - self.origin_xy) / self.cell_m + 0.5).astype(np.int64) + 2
        nx, ny = self.shape
        i0, j0 = max(int(lo[0]), 0), max(int(lo[1]), 0)
        i1, j1 = min(int(hi[0]), nx), min(int(hi[1]), ny)
        if i0 >= i1 or j0 >= j1:
            return None
        return slice(i0, i1), slice(j0, j1)

    def carve(self, cam_pos_world: np.ndarray, points_world: np.ndarray,
              p: FusionParams = FusionParams()) -> int:
        """This frame's sight lines, each stopped p.carve_shorten_m (horizontally) before its
        point, prove the cells more than p.carve_tol_m above them too high; a cell proven too
        high by two frames whose sight lines to it differ by p.confirm_angle_deg is cleared.
        Returns the number of cells cleared. (update_bound does this with the bound's rays.)"""
        if p.carve_tol_m <= 0:
            return 0
        update_bound_and_free(np.full(self.shape, np.inf), self.free, p.carve_shorten_m,
                              self.origin_xy, self.cell_m, cam_pos_world, points_world)
        n = self._carve_proven(cam_pos_world, p)
        self.free.fill(np.inf)
        return n

    def _carve_proven(self, cam_pos_world: np.ndarray, p: FusionParams, box=None) -> int:
        """Clear the cells this frame's free space (self.free, +inf outside `box`) proves too
        high from a second viewpoint."""
        c = np.asarray(cam_pos_world, np.float64).reshape(3)
        box = box or (slice(0, self.shape[0]), slice(0, self.shape[1]))
        with np.errstate(invalid="ignore"):
            ii, jj = np.nonzero((self.count[box] > 0)
                                & (self.heights[box] > self.free[box] + p.carve_tol_m))
        ii = ii + box[0].start
        jj = jj + box[1].start
        first = np.isnan(self.carve_cam[ii, jj, 0])
        self.carve_cam[ii[first], jj[first]] = c
        apart = self._views_apart(ii, jj, self.carve_cam[ii, jj], c, p.confirm_angle_deg)
        ii, jj = ii[apart], jj[apart]
        n = ii.size
        if n:
            self.heights[ii, jj] = np.nan
            self.weight[ii, jj] = 0.0
            self.best_var[ii, jj] = np.inf
            self.count[ii, jj] = 0
            self.conflict[ii, jj] = 0
            self.firm[ii, jj] = False
            self.first_cam[ii, jj] = np.nan
            self.carve_cam[ii, jj] = np.nan
            self.carved += n
        return n

    def target(self, x_range_m=None, y_range_m=None, stride: int = 1, interior_only: bool = True,
               max_slope: float = np.inf, min_count: int | None = None, normal_radius: int = 0,
               fit_max_slope: float = np.inf, fit_step_slope: float = np.inf
               ) -> tuple[np.ndarray, np.ndarray]:
        """Known cells (x, y, H) and their normals inside a window (default: the whole map)."""
        nx, ny = self.shape
        if x_range_m is None:
            i0, i1, j0, j1 = 0, nx, 0, ny
        else:
            (i0, j0), (i1, j1) = (np.array(self.cell_index(np.array([x_range_m[0], y_range_m[0]]))),
                                  np.array(self.cell_index(np.array([x_range_m[1], y_range_m[1]]))) + 1)
            i0, i1 = int(np.clip(i0, 0, nx)), int(np.clip(i1, 0, nx))
            j0, j1 = int(np.clip(j0, 0, ny)), int(np.clip(j1, 0, ny))
        mc = self.min_count if min_count is None else int(min_count)
        H = np.where(self.count >= mc, self.heights, np.nan)
        if self.target_at_centroids:
            mx, my = self.offset_x, self.offset_y
        else:
            mx = my = np.zeros_like(H)
        return _map_target(H, mx, my, self.origin_xy[0], self.origin_xy[1], self.cell_m,
                           i0, i1, j0, j1, max(1, int(stride)), bool(interior_only),
                           float(max_slope), int(normal_radius), float(fit_max_slope),
                           float(fit_step_slope))

    def to_npz_dict(self) -> dict:
        return dict(heights=self.estimate(), variance=self.variance, count=self.count,
                    bound=self.bound, origin_xy=np.array(self.origin_xy), cell_m=self.cell_m)

    def to_image(self, z_range_m=None) -> np.ndarray:
        """(ny, nx, 3) uint8 BGR picture, x to the right and y up; unknown cells red."""
        H = self.estimate()
        known = np.isfinite(H)
        lo, hi = z_range_m if z_range_m is not None else (
            (float(np.nanmin(H)), float(np.nanmax(H))) if known.any() else (0.0, 1.0))
        g = np.clip((np.nan_to_num(H, nan=lo) - lo) / max(hi - lo, 1e-9), 0, 1)
        img = np.empty(H.shape + (3,), np.uint8)
        img[...] = (g * 255).astype(np.uint8)[..., None]
        img[~known] = (40, 40, 200)
        return np.ascontiguousarray(np.transpose(img, (1, 0, 2))[::-1])


# -- per-frame alignment and fusion -----------------------------------------------------------------
class TerrainMapper:
    """The map and the pose estimate it yields, updated one frame at a time."""

    def __init__(self, heightmap: HeightMap, params: MapperParams = MapperParams()):
        self.map = heightmap
        self.params = params
        self.frames = 0
        self.rejected = 0
        self.unaligned = 0
        # the last fused frame (clouds, pose) and, once needed, its target cloud in the world
        self._ref: tuple[FrameClouds, np.ndarray] | None = None
        self._ref_target: TargetCloud | None = None
        self._f2f_tried = 0

    def integrate(self, clouds: FrameClouds, T_world_body_guess: np.ndarray,
                  visual: bool = False) -> tuple[np.ndarray, FrameStats]:
        """Align the frame from the guess, fuse it, and return (corrected T_world_body, stats).

        visual: the guess is the last estimate moved by visual odometry (a tighter prior).
        A rejected frame returns the guess unchanged and leaves the map untouched.
        """
        t0 = time.perf_counter()
        self.frames += 1
        T_guess = np.asarray(T_world_body_guess, dtype=np.float64)
        st = self.align(clouds, T_guess, visual)
        if not st.accepted:
            self.rejected += 1
            st.timings_s["total_s"] = time.perf_counter() - t0
            return T_guess, st
        if st.icp is None:
            self.unaligned += 1
        T_body = st.correction @ T_guess
        st.fused_cells, st.gated_cells = self.fuse_frame(clouds, T_body, st.timings_s)
        st.timings_s["total_s"] = time.perf_counter() - t0
        return T_body, st

    def align(self, clouds: FrameClouds, T_world_body_guess: np.ndarray,
              visual: bool = False) -> FrameStats:
        """The frame's ICP correction against the map from the guess (or, frame to frame, from
        its alignment to the last fused frame), without fusing it (and without counting it):
        rejected (not converged, or beyond the jump gate), accepted with
        the correction, or accepted unaligned (identity) when the map cannot anchor it."""
        p = self.params
        tm = {}
        T_guess = np.asarray(T_world_body_guess, dtype=np.float64)
        icp_params = p.icp
        if visual and p.vo_prior_sigma_m > 0 and p.vo_prior_sigma_rad > 0:
            icp_params = replace(p.icp, prior_sigma_m=p.vo_prior_sigma_m,
                                 prior_sigma_rad=p.vo_prior_sigma_rad)
        frame_icp = self._frame_to_frame(clouds, T_guess, icp_params, tm)
        correction = np.eye(4)
        if frame_icp is not None:
            correction = frame_icp.transform
            icp_params = replace(p.icp, prior_sigma_m=p.f2f_prior_sigma_m,
                                 prior_sigma_rad=p.f2f_prior_sigma_rad)
        T_start = correction @ T_guess
        t0 = time.perf_counter()
        coarse_w = transform_points(T_start @ clouds.T_body_cam, clouds.coarse)
        n_target = 0
        min_count = p.target_min_count
        if int(np.count_nonzero(self.map.count >= min_count)) < p.min_map_cells:
            # the second frame has only the first one to align to (its cells seen once):
            # fusing it unaligned would put its dead-reckoning error into the map's anchor
            min_count = 1
        anchored = int(np.count_nonzero(self.map.count >= min_count)) >= p.min_map_cells
        if p.icp_enabled and anchored and coarse_w.shape[0] > 0:
            lo = np.nanmin(coarse_w[:, :2], axis=0) - p.target_margin_m
            hi = np.nanmax(coarse_w[:, :2], axis=0) + p.target_margin_m
            stride = p.target_stride
            window = ((lo[0], hi[0]), (lo[1], hi[1]))
            tgt, nrm = self.map.target(*window, stride, p.target_interior_only, p.target_max_slope,
                                       min_count, p.target_normal_radius,
                                       p.target_fit_max_slope, p.target_fit_step_slope)
            while tgt.shape[0] > p.max_target_points:
                stride += 1
                tgt, nrm = self.map.target(*window, stride, p.target_interior_only,
                                           p.target_max_slope, min_count,
                                           p.target_normal_radius, p.target_fit_max_slope,
                                           p.target_fit_step_slope)
            n_target = tgt.shape[0]
            tm["target_s"] = time.perf_counter() - t0
        # ICP needs enough confirmed map under this frame, not just somewhere in the map (the start
        # footprint prior is behind the camera's first view)
        if not (p.icp_enabled and n_target >= p.min_map_cells and coarse_w.shape[0] > 0):
            reason = "unaligned (map too small)" if p.icp_enabled else "unaligned (icp off)"
            return FrameStats(clouds.seq, True, reason, None, correction, target_points=n_target,
                              timings_s=tm, frame_icp=frame_icp)
        t1 = time.perf_counter()
        tc = TargetCloud(tgt, nrm, p.index_cell_m)
        tm["index_s"] = time.perf_counter() - t1
        t1 = time.perf_counter()
        # the guess is the body's pose: its prior holds the body, not the cloud's centroid
        result = icp_point_to_plane(coarse_w, tc, init=np.eye(4), params=icp_params,
                                    prior_centre=T_start[:3, 3])
        tm["icp_s"] = time.perf_counter() - t1
        if not result.converged:
            # an unaligned frame is still fused at the guess only if the map cannot say better
            return FrameStats(clouds.seq, False, f"icp: {result.reason}", result, np.eye(4),
                              target_points=n_target, timings_s=tm, frame_icp=frame_icp)
        correction = result.transform @ correction
        st = FrameStats(clouds.seq, True, "", result, correction, target_points=n_target,
                        timings_s=tm, frame_icp=frame_icp)
        if st.correction_m > p.jump_gate_m or st.correction_deg > p.jump_gate_deg:
            st.accepted = False
            st.reason = (f"jump gate ({st.correction_m * 1000:.0f} mm, "
                         f"{st.correction_deg:.1f} deg)")
        return st

    def wants_frame_target(self, matched: bool = False) -> bool:
        """Whether the next frames' target clouds (FrameClouds.target) can still be used
        (matched: the frames' depth is matched from a stereo pair)."""
        p = self.params
        return (p.icp_enabled and self._f2f_tried < p.f2f_frames
                and (p.f2f_stereo or not matched))

    def _frame_to_frame(self, clouds: FrameClouds, T_guess: np.ndarray, icp_params: IcpParams,
                        tm: dict) -> IcpResult | None:
        """The frame aligned to the last fused frame's target cloud from the guess (with the
        guess's prior); None when off or past f2f_frames, without a reference, or when the fit
        did not converge, is not close enough or jumps beyond the gate; None too for a matched
        frame unless p.f2f_stereo."""
        p = self.params
        if not (self.wants_frame_target(clouds.matched) and self._ref is not None
                and clouds.coarse.shape[0] > 0):
            return None
        t0 = time.perf_counter()
        if self._ref_target is None:
            ref, T_ref = self._ref
            if ref.target is None or ref.target.shape[0] < p.min_map_cells:
                return None
            T_wc = T_ref @ ref.T_body_cam
            self._ref_target = TargetCloud(transform_points(T_wc, ref.target),
                                           np.ascontiguousarray(ref.target_normals @ T_wc[:3, :3].T),
                                           p.index_cell_m)
        src = transform_points(T_guess @ clouds.T_body_cam, clouds.coarse)
        r = icp_point_to_plane(src, self._ref_target, init=np.eye(4), params=icp_params,
                               prior_centre=T_guess[:3, 3])
        tm["f2f_s"] = time.perf_counter() - t0
        self._f2f_tried += 1
        k2 = p.icp.kernel_m ** 2
        if not (r.converged and r.cost <= 0.5 * k2 * math.log1p(p.f2f_max_residual_m ** 2 / k2)):
            return None
        c = np.clip((np.trace(r.transform[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
        if (np.linalg.norm(r.transform[:3, 3]) > p.jump_gate_m
                or math.degrees(math.acos(c)) > p.jump_gate_deg):
            return None
        return r

    def fuse_frame(self, clouds: FrameClouds, T_world_body: np.ndarray,
                   timings_s: dict | None = None) -> tuple[int, int]:
        """Fuse the fine cloud at T_world_body and lower the bound along its rays; returns
        (fused, gated) cells. The frame becomes the next frame-to-frame reference."""
        p = self.params
        self._ref = (clouds, np.array(T_world_body, dtype=np.float64))
        self._ref_target = None
        tm = timings_s if timings_s is not None else {}
        T_wc = np.asarray(T_world_body, dtype=np.float64) @ clouds.T_body_cam
        t1 = time.perf_counter()
        fine_w = transform_points(T_wc, clouds.fine)
        fused, gated = self.map.fuse(fine_w, clouds.fine_var_m2, p.fusion, T_wc[:3, 3])
        tm["fuse_s"] = time.perf_counter() - t1
        t1 = time.perf_counter()
        s = max(1, p.fusion.bound_stride)
        # the bound's sight lines carve too, in the same walk
        self.map.update_bound(T_wc[:3, 3], fine_w[::s], p.fusion)
        tm["bound_s"] = time.perf_counter() - t1
        return fused, gated


def warmup() -> None:
    """Compile every numba kernel of the perception front end on tiny inputs (cached on disk)."""
    from perception import los_bound, stereo
    nn_index.warmup()
    stereo.warmup()
    icp_mod.warmup()
    clouds_mod.warmup()
    los_bound.warmup()
    m = HeightMap((20, 20), (0.0, 0.0), 0.01)
    xy = np.random.default_rng(0).uniform(0, 0.19, (300, 2))
    pts = np.column_stack([xy, 0.01 * np.sin(30 * xy[:, 0])])
    m.fuse(pts, np.full(300, 1e-6))
    m.target((0.0, 0.1), (0.0, 0.1))
    m.update_bound(np.array([0.0, 0.0, 0.3]), pts[:10])
