"""Ground truth of a simulated crossing, for evaluation only: the per-tick crossing monitor (true
pose, body contact, foot slip, true stability margin), the map against the true terrain, and the
evaluation pictures. The controller never sees any of it."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def write_figures(out: Path, terrain, map_source, onboard: bool, path_est, path_true) -> list[str]:
    """Evaluation pictures: the map against the truth (onboard) and the path (Fig. 10)."""
    from runtime.lab import figures
    out.mkdir(parents=True, exist_ok=True)
    snap = map_source.latest()
    written = []
    if onboard:
        written.append(figures.map_vs_truth(out / "map_vs_truth.png", snap.heights,
                                            map_source.measured, terrain, snap.cell_m,
                                            snap.origin_xy))
    written.append(figures.path_figure(out / "path.png", terrain, np.array(path_est)[:, :2] if path_est else np.zeros((0, 2)),
                                       np.array(path_true)[:, :2] if path_true else np.zeros((0, 2)),
                                       snap.cell_m, snap.origin_xy, snap.heights.shape))
    return [str(p) for p in written]


def map_errors(snapshot, terrain, measured_heights: np.ndarray) -> dict:
    """Evaluation only: the map against the true terrain, on measured cells and on all known
    (measured or filled) cells."""
    ox, oy = snapshot.origin_xy
    nx, ny = snapshot.heights.shape
    X, Y = np.meshgrid(ox + snapshot.cell_m * np.arange(nx), oy + snapshot.cell_m * np.arange(ny),
                       indexing="ij")
    truth = terrain.height_at(X, Y)

    def rms(H):
        m = np.isfinite(H)
        return (float(np.sqrt(np.mean((H[m] - truth[m]) ** 2))) if m.any() else float("nan")), int(m.sum())

    rmse_meas, n_meas = rms(measured_heights)
    rmse_known, n_known = rms(snapshot.heights)
    return {"map_cells_measured": n_meas, "map_rmse_measured_m": rmse_meas,
            "map_cells_known": n_known, "map_rmse_known_m": rmse_known}


class MapAheadMonitor:
    """Evaluation only: over every map the worker sends, the measured cells within ahead_m in
    front of the body (and half_width_m to either side), where the next footholds are chosen,
    and how many of them are more than tol_m off the true terrain."""

    def __init__(self, terrain, ahead_m: float = 0.6, half_width_m: float = 0.2, tol_m: float = 0.02):
        self.terrain, self.ahead_m, self.half_width_m, self.tol_m = terrain, ahead_m, half_width_m, tol_m
        self.version = -1
        self.cells = 0
        self.wrong = 0
        self._truth = None

    def prime(self, map_source) -> "MapAheadMonitor":
        """The true heights at the map's cells, before the loop (~5 ms: a wall-clock tick's
        whole period, when the first map arrived)."""
        snap = map_source.latest()
        ox, oy = snap.origin_xy
        nx, ny = map_source.measured.shape
        X, Y = np.meshgrid(ox + snap.cell_m * np.arange(nx), oy + snap.cell_m * np.arange(ny),
                           indexing="ij")
        self._truth = (X, Y, self.terrain.height_at(X, Y))
        return self

    def __call__(self, map_source, pos_world, yaw_rad: float) -> None:
        snap = map_source.latest()
        if snap.version == self.version or snap.version == 0:
            return
        self.version = snap.version
        H = map_source.measured
        if self._truth is None:
            self.prime(map_source)
        X, Y, truth = self._truth
        ox, oy = snap.origin_xy
        nx, ny = H.shape
        r = self.ahead_m + self.half_width_m
        i0, i1 = (int(np.clip((pos_world[0] + s * r - ox) / snap.cell_m, 0, nx)) for s in (-1, 1))
        j0, j1 = (int(np.clip((pos_world[1] + s * r - oy) / snap.cell_m, 0, ny)) for s in (-1, 1))
        dx, dy = X[i0:i1 + 1, j0:j1 + 1] - pos_world[0], Y[i0:i1 + 1, j0:j1 + 1] - pos_world[1]
        c, s = np.cos(yaw_rad), np.sin(yaw_rad)
        fwd, side = c * dx + s * dy, -s * dx + c * dy
        h = H[i0:i1 + 1, j0:j1 + 1]
        sel = (fwd > 0) & (fwd <= self.ahead_m) & (np.abs(side) <= self.half_width_m) & np.isfinite(h)
        self.cells += int(np.count_nonzero(sel))
        self.wrong += int(np.count_nonzero(np.abs(h[sel] - truth[i0:i1 + 1, j0:j1 + 1][sel]) > self.tol_m))

    def report(self) -> dict:
        return {"ahead_cells": self.cells, "ahead_wrong": self.wrong,
                "ahead_wrong_frac": self.wrong / self.cells if self.cells else float("nan")}


class CrossingMonitor:
    """Evaluation only (ground truth): slips per stance, true COM margin on swing ticks,
    saturated ticks, body contact and tilt. It never feeds anything back to the controller.

    It runs every tick, so it reads only the body's position and orientation from pybullet,
    builds the rotation once, takes the feet from the controller's own forward-kinematics
    kernel (the same numbers as control.kinematics.forward) and follows the four stances as
    arrays."""

    def __init__(self, world, crawl, tau_max: np.ndarray, contact_every: int = 10):
        from control.kinematics import com_body, geometry_array
        self._com = com_body
        self._g = geometry_array()          # the geometry control.kinematics.forward defaults to
        self._feet_b = np.zeros((4, 3))
        self._J = np.zeros((4, 3, 3))
        self.world, self.crawl, self.tau_max = world, crawl, tau_max
        self.contact_every = contact_every
        from firmware_iface.robot import BODY
        bx, by, bz = BODY.size_m
        gx, gy = np.meshgrid(np.linspace(-bx / 2, bx / 2, 9), np.linspace(-by / 2, by / 2, 3))
        # points of the body box's bottom face and lower edges, body frame
        self.box_pts = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, -bz / 2)])
        self.limb_contact_ticks = 0
        self.ticks = 0
        self.walk_ticks = 0
        self.saturated_ticks = 0
        self.body_contact = False
        self.max_tilt_rad = 0.0
        # per leg, the current stance: started, contact point and shank angles at its start,
        # largest slip so far
        self.in_stance = np.zeros(4, bool)
        self.stance_p0 = np.zeros((4, 3))
        self.stance_ax0 = np.zeros(4)
        self.stance_ay0 = np.zeros(4)
        self.stance_max = np.zeros(4)
        self.slips_m: list[float] = []
        self.true_margin_min = np.inf
        self.true_margin_ticks_below = 0
        self.swing_ticks = 0
        self.t_walk0 = None
        self.x_walk0 = None
        self.t_stop = None
        self.x_end = 0.0

    @staticmethod
    def _rotation(quat_xyzw) -> np.ndarray:
        """Body rotation, the (strided) 3 x 3 block of a pose matrix as BasePose.matrix builds it,
        so every product with it is the same floating-point operation as before."""
        import pybullet as pb
        T = np.eye(4)
        T[:3, :3] = np.array(pb.getMatrixFromQuaternion(quat_xyzw)).reshape(3, 3)
        return T[:3, :3]

    def __call__(self, i, state, cmd) -> bool:
        """Per tick; returns True when the run should end (a fall)."""
        from control.kinematics import fk_jac_kernel
        from runtime.safety import tilt_rad
        from control.body import support_margin
        w, crawl = self.world, self.crawl
        self.ticks += 1
        pos_t, quat_t = w.base_pos_quat()
        self.x_end = float(pos_t[0])
        roll, pitch = tilt_rad(quat_t)
        self.max_tilt_rad = max(self.max_tilt_rad, abs(roll), abs(pitch))
        R = None
        if i % self.contact_every == 0 and w.body_contact():
            # the trunk itself on the terrain is a fall; a shank brushing a rock is counted
            R = self._rotation(quat_t)
            pts = np.array(pos_t) + self.box_pts @ R.T
            ground = w.terrain.height_at(pts[:, 0], pts[:, 1])
            if np.any(ground > pts[:, 2] - 0.002):
                self.body_contact = True
            else:
                self.limb_contact_ticks += self.contact_every
        if not crawl.walking or state is None:
            return self.body_contact
        if self.t_walk0 is None:
            self.t_walk0, self.x_walk0 = w.t, float(pos_t[0])
        if crawl.phase != "stop":
            self.walk_ticks += 1
            if w.saturated_now.any():
                self.saturated_ticks += 1
        elif self.t_stop is None:
            self.t_stop = w.t
        if R is None:
            R = self._rotation(quat_t)
        pos = np.array(pos_t)
        feet_b = self._feet_b
        fk_jac_kernel(state.q, self._g, feet_b, self._J)
        feet = pos + feet_b @ R.T
        stance = crawl.stance_mask()
        # A ball foot rolls as its shank turns; slip is what the contact point moved beyond that.
        yaw = np.arctan2(R[1, 0], R[0, 0])
        cy, sy = np.cos(yaw), np.sin(yaw)
        shank_x = roll + state.q[0::3]
        shank_y = pitch + state.q[1::3] + state.q[2::3]
        r = crawl.geo.foot_radius_m
        ended = self.in_stance & ~stance
        if ended.any():
            self.slips_m.extend(float(v) for v in self.stance_max[ended])
            self.in_stance[ended] = False
        new = stance & ~self.in_stance
        if new.any():
            self.stance_p0[new] = feet[new]
            self.stance_ax0[new] = shank_x[new]
            self.stance_ay0[new] = shank_y[new]
            self.stance_max[new] = 0.0
            self.in_stance[new] = True
        dx, dy = r * (shank_y - self.stance_ay0), -r * (shank_x - self.stance_ax0)
        d = np.hypot(feet[:, 0] - self.stance_p0[:, 0] - (cy * dx - sy * dy),
                     feet[:, 1] - self.stance_p0[:, 1] - (sy * dx + cy * dy))
        np.maximum(self.stance_max, d, out=self.stance_max, where=stance)
        leg = crawl.swing_leg
        if leg is not None:
            self.swing_ticks += 1
            com = pos + R @ self._com(feet_b)
            m = support_margin(com[:2], feet[[j for j in range(4) if j != leg], :2])
            self.true_margin_min = min(self.true_margin_min, m)
            if m < crawl.stability_margin_m:
                self.true_margin_ticks_below += 1
        return self.body_contact
