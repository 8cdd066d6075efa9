"""The crawl's planner thread: the newest map's foothold grid, footstep plans, and the step work
that runs between ticks.

On the wall clock the plans (after every touch-down) and the foothold grid are computed on one
worker thread so no tick waits for them; lockstep computes them in place, in the tick, which
makes the run deterministic. A step's geometry may also be deferred to that thread, to run after
the command of the tick that begins it went out (`defer`); the next tick joins it first thing.
"""
from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np

from control.crawl_params import CrawlParams
from control.footholds import FootholdGrid, FootholdWeights, foothold_grid, without_discs
from control.planner import FootstepPlanner, Plan, choose_route_y


class PlanThread:
    """Foothold grid, plans and between-tick work for one crawl.

    `holes` are discs (world x, y, r) struck off the map where a stance foot found no ground; the
    tick appends to it and the next grid build strikes them off."""

    def __init__(self, params: CrawlParams, planner: FootstepPlanner, map_source,
                 weights: FootholdWeights, start_y: float, route: bool, threaded: bool,
                 between_ticks: bool):
        self.p = params
        self.planner = planner
        self.map_source = map_source
        self.weights = weights
        self.route = route                 # choose the body path's lateral corridor ahead
        self.start_y = float(start_y)
        self.route_y = float(start_y)
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="planner") if threaded else None
        self._between_pool = (self._pool if self._pool is not None else
                              ThreadPoolExecutor(1, thread_name_prefix="planner-step")) \
            if between_ticks else None
        self._between_job: tuple | None = None        # (function, args), deferred in this tick
        self._between: Future | None = None           # ... running until the next tick
        self.between_jobs = 0                         # step work done between ticks
        self._grid: FootholdGrid | None = None
        self._grid_raw: FootholdGrid | None = None     # the map's grid, before the holes
        self._grid_key: tuple | None = None            # (map version, holes) self._grid is for
        self._grid_job: Future | None = None           # the walk's first grid (wall clock)
        self.holes: list[tuple] = []
        self._future: Future | None = None
        self.plan: Plan | None = None                  # the step's plan (take_plan's)
        self.plan_times_s: list[float] = []

    # -- the foothold grid --------------------------------------------------------------------------
    @property
    def grid(self) -> FootholdGrid | None:
        """The newest grid (holes struck off); the tick only reads it, a build replaces it whole."""
        return self._grid

    def foothold_grid(self) -> FootholdGrid:
        """The newest map's grid with the holes struck off. Built on the planner thread (and once
        before the loop)."""
        snap = self.map_source.latest()
        holes = tuple(self.holes)          # the tick appends; a snapshot of it keys the grid
        if self._grid_raw is None or self._grid_raw.version != snap.version:
            self._grid_raw = foothold_grid(snap, self.weights, previous=self._grid_raw)
        key = (self._grid_raw.version, len(holes))
        if key != self._grid_key:
            self._grid = without_discs(self._grid_raw, [h[:2] for h in holes],
                                       [h[2] for h in holes])
            self._grid_key = key
        return self._grid

    def grid_ready(self) -> bool:
        """The newest map's foothold grid is built, for the walk to begin on. On the wall clock
        it is built on the planner thread while the robot stands (a first onboard map's grid
        is a tick's worth of work); lockstep builds it when the walk begins."""
        if self._pool is None:
            return True
        if self._grid_job is not None:
            if not self._grid_job.done():
                return False
            job, self._grid_job = self._grid_job, None
            job.result()
        if self._grid_raw is not None and self._grid_raw.version == self.map_source.latest().version:
            return True
        self._grid_job = self._pool.submit(self.foothold_grid)
        return False

    def map_ready(self) -> bool:
        # an onboard map source is not ready before its first map or after a worker failure
        return getattr(self.map_source, "ready", True)

    # -- plans ----------------------------------------------------------------------------------------
    def _plan_job(self, feet: np.ndarray, index: int, stride_m: float | None = None) -> Plan:
        grid = self.foothold_grid()
        rough = self._roughness(grid, feet)
        if self.route:
            centre = feet[:, :2].mean(axis=0)
            self.route_y, _ = choose_route_y(grid, centre, self.route_y, self.start_y)
        stride = self.p.gait_for(rough)[0] if stride_m is None else stride_m
        plan = self.planner.plan(grid, feet, index, stride, self.route_y)
        plan.rough_m = rough
        return plan

    @staticmethod
    def _roughness(grid: FootholdGrid, feet: np.ndarray) -> float:
        """Height span (m) of the terrain under and one stride ahead of the feet: of the firm
        cells where the map marks them (onboard) and they cover a tenth of the window or more.
        The filled and single-view cells (and the unknown ones, at their clearance height) stand
        out by centimetres here and there, and one such cell sets a span: it would choose the
        roughest tier's slow gait over ground whose measured span is well under its threshold."""
        c = feet[:, :2].mean(axis=0)
        xs = np.arange(c[0] - 0.15, c[0] + 0.3, 0.01)
        ys = np.arange(c[1] - 0.1, c[1] + 0.1001, 0.01)
        X, Y = np.meshgrid(xs, ys, indexing="ij")
        h = grid.height_at(X.ravel(), Y.ravel())
        loose = None if grid.basis is None else grid.basis.get("loose")
        if loose is not None:
            ix, iy = grid.index(X.ravel(), Y.ravel())
            ins = (ix >= 0) & (ix < loose.shape[0]) & (iy >= 0) & (iy < loose.shape[1])
            firm = ins.copy()
            firm[ins] = ~loose[ix[ins], iy[ins]]
            if firm.sum() >= 0.1 * h.size:
                h = h[firm]
        h = h[np.isfinite(h)]
        return float(h.max() - h.min()) if h.size else 0.0

    def submit_plan(self, feet: np.ndarray, index: int, stride_m: float | None = None) -> None:
        """Plan the steps from these feet (world, a copy), leg order position `index` next."""
        if self._pool is None:
            self.plan = self._plan_job(feet, index, stride_m)
            self._future = None
        else:
            self._future = self._pool.submit(self._plan_job, feet, index, stride_m)

    @property
    def planned(self) -> bool:
        """The last plan submitted is done (take_plan will not wait)."""
        return self._future is None or self._future.done()

    def take_plan(self) -> Plan:
        if self._future is not None:
            self.plan = self._future.result()
            self._future = None
        self.plan_times_s.append(self.plan.compute_s)
        return self.plan

    # -- between ticks --------------------------------------------------------------------------------
    @property
    def defers(self) -> bool:
        """Step work runs between ticks (on the wall clock, by default), not in the tick."""
        return self._between_pool is not None

    def defer(self, fn, *args) -> None:
        """Run fn(*args) after this tick's command went out (start_between), joined by the next
        tick (join_between)."""
        self._between_job = (fn, args)

    def start_between(self) -> None:
        if self._between_job is not None:
            (fn, args), self._between_job = self._between_job, None
            self._between = self._between_pool.submit(fn, *args)
            self.between_jobs += 1

    def join_between(self) -> None:
        if self._between is not None:
            fut, self._between = self._between, None
            fut.result()          # its exception is this tick's, as it would have been the last's

    def close(self) -> None:
        if self._between_pool is not None and self._between_pool is not self._pool:
            self._between_pool.shutdown(wait=True)
        self._between_pool = None
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
