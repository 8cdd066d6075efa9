"""The static-crawl Controller: rise, then step across the terrain to the goal and stand.

Per tick (500 Hz): leg odometry + IMU → pose estimate; the gait sequencer advances on time, foot
contact and the measured COM margin; the body follows minimum-jerk moves between statically stable
poses; the swing foot follows its clearance path; IK on the body-frame feet gives q, the Jacobian
gives qd, and τ = −Jᵀ f carries the body weight split over the loaded feet (ramped off before
lift-off and on after touch-down). The footstep planner runs in a worker thread after every
touch-down on the newest map; its result is joined when the next step begins (in lockstep that
join makes the run deterministic, in real time it is normally ready long before).
"""
from __future__ import annotations

import logging
import math
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from control import body as bodymod
from control import candidates as kern
from control.body import (BodyMove, load_split_kernel, cog_target, incentre, inset_triangle,
                          rotation, support_margin)
from control.estimator import DeadReckoning
from control.footholds import FootholdGrid, FootholdWeights, foothold_grid, without_discs
from control.gait import FOUR_FEET, Phase, Sequencer
from control.kinematics import (LITTLEDOG, com_body, com_feet_gain, fk_jac_kernel, forward, geometry_array,
                                leg_command_kernel)
from control.planner import FootstepPlanner, Plan, PlannerParams, choose_route_y
from control.standup import REST_Q, gains
from control.swing import SwingPath, apex_height
from control.trajectory import min_jerk
from firmware_iface.messages import LEG_NAMES, N_LEGS, JointCommand, RobotState

log = logging.getLogger(__name__)
GRAVITY = 9.81


@dataclass(frozen=True)
class CrawlParams:
    # Set from the configuration ([gait], [planner], [control]; runtime.assembly.CRAWL_PARAMS):
    # their defaults are declared there only.
    body_height_m: float
    stand_s: float
    swing_s: float
    shift_s: float                 # shortest COG shift
    load_s: float                  # load ramp on after touch-down / off before lift-off
    body_speed_m_s: float          # shifts are at most this fast on average
    climb_speed_m_s: float         # ... and this fast in height
    body_accel_m_s2: float         # ... and accelerate at most this much (friction at the feet)
    step_clearance_m: float
    wait_max_s: float
    lift_margin_frac: float        # lift-off needs this fraction of the margin, measured
    reach_depth_m: float
    max_roll_rad: float
    goal_x_m: float
    margin_m: float
    stride_m: float
    # over rough ground (height span under and ahead of the robot above rough_height_m) the
    # crawl takes shorter, slower steps: the legs work nearer their torque limits there
    rough_height_m: float
    rough_stride_m: float
    rough_swing_s: float
    rough_body_accel_m_s2: float
    rough_shift_s: float
    # The crawl's own constants (no configuration key).
    settle_s: float = 0.5
    swing_body_advance: float = 1.0  # how far the body moves during a swing (fraction of possible)
    # the COM path runs on from move to move (a shift ends at the rate the swing's move begins
    # with, which starts at the unload; a touch-down does not stop the body) instead of stopping
    continuous_com: bool = True
    com_end_rates_m_s: tuple = (0.15, 0.1, 0.07, 0.04)   # a swing's body move may end at these rates
    com_rate_min_shift_m: float = 0.005             # ... toward a next shift at least this long
    no_shift_climb_m: float = 0.01   # no shift when the body is there but for this much hip height
    com_arrive_rates_m_s: tuple = (0.25, 0.2, 0.15, 0.1)   # ... and a shift may end at these
    # ... and, on rough ground (not the roughest), the swing's move after such a shift may run on
    # toward its end instead of turning back (on smooth ground at its higher acceleration the
    # faster arrivals left the measured margin short at lift-off and lost the 2 cm margin)
    com_run_on: bool = True
    com_run_on_rates_m_s: tuple = (0.15, 0.1)
    reach_speed_m_s: float = 0.08
    # lift-off also waits until the three stance feet have felt ground this long without a break
    stance_contact_s: float = 0.04
    # a swing whose measured COM margin collapses below this (the body tipping toward the swing
    # corner) is abandoned: the foot goes straight down, fast, where it is
    abort_margin_m: float = 0.004
    abort_speed_m_s: float = 0.25
    # a stance foot without ground this long is lowered until it finds it, at most seat_depth_m
    seat_after_s: float = 0.03
    seat_speed_m_s: float = 0.05
    seat_depth_m: float = 0.03
    # ... and one lowered that far without finding it steps again (a reflex step out of the gait
    # order) onto a foothold away from where the ground was lost (the map is wrong there)
    reflex: bool = True
    reflex_hole_m: float = 0.05
    reflex_after_s: float = 0.1     # after the seat's full depth
    # a stance foot that loses its ground on four feet (the shift, unload or wait) and finds it
    # again lower down is on a hold the loaded ball is leaving (a rim, a flank): it is re-placed
    # by a reflex step at once (the shift turns toward the triangle without it) instead of
    # being leaned on again after a touch of ground; the disc of this radius around where it
    # touched down is struck off for the re-plan. Off by default: on unseen 12 cm boards it
    # crossed fewer (docs/results.md, issue 18 session 3)
    replace_unsteady: bool = False
    unsteady_hole_m: float = 0.02
    # ... and so is one that lost its ground this many times since it touched down (each time
    # the seat found ground again a little lower: the ball working its way off a rim)
    unsteady_losses: int = 3
    # a swing whose measured COM margin is not met after the re-shifts re-places the stance foot
    # whose own lift the measured COM allows (a reflex step of that leg) instead of stopping
    # (off by default, measured with the rest of that slice)
    margin_recovery: bool = False
    # in the wait, a measured COM margin below this (outside the three feet) reloads the leg and
    # shifts again at once, and any re-shift reloads it (off by default, as above)
    reload_on_tip: bool = False
    tip_margin_m: float = 0.0
    # stepping about without getting anywhere is a stop too, with its reason
    progress_steps: int = 16
    progress_m: float = 0.01
    press_m: float = 0.003           # touch-down target a little into the ground, to load the foot
    max_pitch_rad: float = 0.35
    margin_buffer_m: float = 0.008   # planned COG margin beyond margin_m, for tracking error
    # ... and over the roughest (a span above very_rough_height_m: the 12 cm boards) slower still:
    # there the faster rough-ground swings fell and stranded the trunk more often
    very_rough_height_m: float = 0.065
    very_rough_swing_s: float = 0.4
    very_rough_body_accel_m_s2: float = 0.6
    very_rough_stride_m: float = 0.08   # the rough-ground stride before it was lengthened

    @property
    def seat_search_s(self) -> float:
        """How long a stance foot without ground is lowered before the seat gives up: its wait,
        then the full depth at the seat's speed."""
        return self.seat_after_s + self.seat_depth_m / self.seat_speed_m_s

    @property
    def reflex_give_up_s(self) -> float:
        """Time without ground after which a foot is re-placed by a reflex step."""
        return self.seat_search_s + self.reflex_after_s


class Crawl:
    """Controller protocol: step(state, t_s) -> JointCommand, done."""

    between_ticks: bool | None = None    # the default of __init__'s between_ticks (None: wall clock)

    def __init__(self, params: CrawlParams, planner_params: PlannerParams, order, map_source,
                 mass_kg: float, kp3, kd3, q_min, q_max, tau_max,
                 start_xy=(0.0, 0.0), start_yaw: float = 0.0, threaded_planner: bool = True,
                 weights: FootholdWeights = FootholdWeights(), hip_motor_max: float = 0.0,
                 route: bool = True, between_ticks: bool | None = None):
        self.p = params
        self.geo = LITTLEDOG
        self.g = geometry_array(self.geo)
        self.map_source = map_source
        self.weights = weights
        self.seq = Sequencer(order, params.load_s, params.swing_s, params.wait_max_s,
                             params.reach_depth_m / params.reach_speed_m_s)
        self.planner = FootstepPlanner(planner_params, self.seq.order)
        self.mass_kg = mass_kg
        self.kp, self.kd = gains(kp3, kd3)
        self.q_min, self.q_max = np.asarray(q_min, float), np.asarray(q_max, float)
        self.tau_max = np.asarray(tau_max, float)
        self.hip_motor_max = float(hip_motor_max)     # the hips' differential pair, 0: none
        self.route = route                 # choose the body path's lateral corridor ahead
        self.route_y = float(start_xy[1])
        self.start_xy = np.asarray(start_xy, float)
        self.start_yaw = start_yaw
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="planner") if threaded_planner else None
        # A step's geometry (the COG shift and the swing's body move, a few milliseconds of
        # numpy on small arrays) runs between ticks, on the planner's thread, after the command
        # of the tick that begins it went out: that command does not use it, the next tick joins
        # it first thing (see _defer). Default: on the wall clock (threaded planner) only;
        # lockstep computes it in place, in the tick.
        if between_ticks is None:
            between_ticks = threaded_planner if self.between_ticks is None else self.between_ticks
        self._between_pool = (self._pool if self._pool is not None else
                              ThreadPoolExecutor(1, thread_name_prefix="planner-step")) \
            if between_ticks else None
        self._between_job: tuple | None = None        # (method, args), deferred in this tick
        self._between: Future | None = None           # ... running until the next tick
        self.between_jobs = 0                         # step work done between ticks
        self._grid: FootholdGrid | None = None
        self._grid_raw: FootholdGrid | None = None     # the map's grid, before the holes
        self._grid_key: tuple | None = None            # (map version, holes) self._grid is for
        self._grid_job: Future | None = None           # the walk's first grid (wall clock)
        self.holes: list[tuple] = []         # where stance feet found no ground (world x, y, r)
        self._future: Future | None = None
        self._plan: Plan | None = None
        # stand-up geometry (body frame)
        self.rest_feet = forward(REST_Q, self.geo)
        self.stand_feet = self.rest_feet.copy()
        self.stand_feet[:, 2] = -(params.body_height_m - self.geo.foot_radius_m)
        # per-tick buffers
        self._q = np.zeros(12)
        self._qd = np.zeros(12)
        self._tau = np.zeros(12)
        self._J = np.zeros((N_LEGS, 3, 3))
        self._tmp = np.zeros((N_LEGS, 3))
        self._ok = np.zeros(N_LEGS, dtype=np.bool_)
        self._feet_meas = np.zeros((N_LEGS, 3))
        self._Jm = np.zeros((N_LEGS, 3, 3))
        self._stride, self._swing_s, self._accel, self._shift_s = (
            params.stride_m, params.swing_s, params.body_accel_m_s2, params.shift_s)
        self._com_gain = com_feet_gain()
        self._com_k = self._com_gain / N_LEGS          # com_body(feet) = k · Σ (feet − hips)
        self._loads = np.ones(N_LEGS)
        self._fz = np.zeros(N_LEGS)
        self._com_gain_leg = self._com_gain / N_LEGS
        self.est: DeadReckoning | None = None
        self.t_start: float | None = None
        self._standing_still = False
        self._last_quat = np.array([0.0, 0.0, 0.0, 1.0])
        self.done = False
        self.move: BodyMove | None = None
        self.buffer_waived = 0               # swings planned with the bare margin (no buffer)
        self.body_vec = np.zeros(6)          # desired x, y, z, pitch, yaw, roll
        self.body_rate = np.zeros(6)
        self.swing: SwingPath | None = None
        self.swing_pos = np.zeros(3)
        self.swing_vel = np.zeros(3)
        self.reach_from = np.zeros(3)
        self.load = np.ones(N_LEGS)           # share of the body weight each foot may carry
        self.feet_cmd_world = np.zeros((N_LEGS, 3))
        # report
        self.clamped = 0
        self.unreachable_ticks = 0
        self.min_margin_planned = math.inf
        self.min_margin_swing = math.inf      # measured (IMU + joint angles + footholds)
        self.swing_ticks = 0
        self.swing_ticks_below = 0
        self.swing_collisions = 0
        self._collision_latched = False
        self.plan_times_s: list[float] = []
        self.plan_failures = 0
        self.stop_reason = ""
        self.reached_goal = False
        self.margin_now = math.nan
        self._no_contact_t = np.full(N_LEGS, -math.inf)   # last tick each foot felt no ground
        self.aborted_swings = 0
        self.contact_wait_ticks = 0     # lift-off held: a stance foot without ground
        self._reach_speed = params.reach_speed_m_s
        self._contact_t = np.zeros(N_LEGS)             # last tick each foot felt ground
        self._lost = np.zeros(N_LEGS, dtype=bool)      # stance feet without ground, being seated
        self._seat_dz = np.zeros(N_LEGS)
        self._t_prev: float | None = None
        self.lost_feet = 0
        self.shifts_held = 0           # COG shifts stopped for a stance foot without ground
        self.shift_held_s = 0.0        # ... and how long they were held, all told
        self._holding = False          # loaded on four feet, waiting for a (fresh) map
        self._best_x, self._best_step = -math.inf, 0
        self._reach_depth = params.reach_depth_m
        self._unseated: tuple | None = None   # (leg, t): a swing that ended without ground
        self._shift_held: tuple | None = None  # (goal, t): a shift stopped for a lost foot
        self._held_shift_t = -math.inf          # start of the last shift that was held
        self._swing_move: BodyMove | None = None   # the coming swing's body move, from the shift's goal
        self._unsteady = np.zeros(N_LEGS, dtype=bool)  # lost its ground on four feet, this step
        self._td_xy = np.full((N_LEGS, 2), np.nan)     # where each foot last touched down
        self.unsteady_replaced = 0     # reflex steps for a foot that left its hold on four feet
        self._reflex_unsteady = False
        self.margin_recoveries = 0
        self.tip_reloads = 0
        self._losses = np.zeros(N_LEGS, dtype=np.int64)   # times lost since each touch-down
        self._run_on = False
        self.run_on_moves = 0
        self._brake: BodyMove | None = None        # the last brake _follow_body started

    # -- set-up ---------------------------------------------------------------------------------
    def warm(self) -> None:
        """Build the first foothold grid before the loop starts (the kernels are
        runtime.warmup's: the caller warms its CONTROL_MODULES first)."""
        self._foothold_grid()

    def _foothold_grid(self) -> FootholdGrid:
        """The newest map's grid with the holes struck off. Built on the planner thread (and once
        before the loop); the tick only reads self._grid, which this replaces whole."""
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

    def close(self) -> None:
        if self._between_pool is not None and self._between_pool is not self._pool:
            self._between_pool.shutdown(wait=True)
        self._between_pool = None
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def _defer(self, method, *args) -> None:
        """Run method(*args) after this tick's command, before the next tick (on the wall clock),
        or now (lockstep). Only for work whose results this tick's command does not read (the
        shift and swing moves a step begins with: the next tick's body follows them); the state
        it reads is the tick's, as nothing else writes the crawl until the next tick joins it."""
        if self._between_pool is None:
            method(*args)
        else:
            # the command rewrites the commanded feet in place: the work sees them as it would
            # have in the tick, before the command
            self._between_job = (method, args, self.feet_cmd_world.copy())

    def _start_between(self) -> None:
        if self._between_job is not None:
            job, self._between_job = self._between_job, None
            self._between = self._between_pool.submit(self._between_work, *job)
            self.between_jobs += 1

    def _between_work(self, method, args, feet_cmd: np.ndarray) -> None:
        now = self.feet_cmd_world.copy()
        self.feet_cmd_world[:] = feet_cmd
        try:
            method(*args)
        finally:
            self.feet_cmd_world[:] = now

    def _join_between(self) -> None:
        if self._between is not None:
            fut, self._between = self._between, None
            fut.result()          # its exception is this tick's, as it would have been the last's

    # -- planning -------------------------------------------------------------------------------
    def _plan_job(self, feet: np.ndarray, index: int, stride_m: float | None = None) -> Plan:
        grid = self._foothold_grid()
        rough = self._roughness(grid, feet)
        if self.route:
            centre = feet[:, :2].mean(axis=0)
            self.route_y, _ = choose_route_y(grid, centre, self.route_y, float(self.start_xy[1]))
        stride = self._gait_for(rough)[0] if stride_m is None else stride_m
        plan = self.planner.plan(grid, feet, index, stride, self.route_y)
        plan.rough_m = rough
        return plan

    def _roughness(self, grid: FootholdGrid, feet: np.ndarray) -> float:
        """Height span (m) of the terrain under and one stride ahead of the feet."""
        c = feet[:, :2].mean(axis=0)
        xs = np.arange(c[0] - 0.15, c[0] + 0.3, 0.01)
        ys = np.arange(c[1] - 0.1, c[1] + 0.1001, 0.01)
        X, Y = np.meshgrid(xs, ys, indexing="ij")
        h = grid.height_at(X.ravel(), Y.ravel())
        h = h[np.isfinite(h)]
        return float(h.max() - h.min()) if h.size else 0.0

    def _gait_for(self, rough_m: float) -> tuple[float, float, float, float]:
        """(stride, swing duration, body acceleration, shortest shift) for the terrain."""
        p = self.p
        if rough_m > p.very_rough_height_m:
            return p.very_rough_stride_m, p.very_rough_swing_s, p.very_rough_body_accel_m_s2, p.rough_shift_s
        if rough_m > p.rough_height_m:
            return p.rough_stride_m, p.rough_swing_s, p.rough_body_accel_m_s2, p.rough_shift_s
        return p.stride_m, p.swing_s, p.body_accel_m_s2, p.shift_s

    def _submit_plan(self, index: int | None = None, stride_m: float | None = None) -> None:
        feet = self.est.feet_world.copy()
        index = self.seq.index if index is None else index
        if self._pool is None:
            self._plan = self._plan_job(feet, index, stride_m)
            self._future = None
        else:
            self._future = self._pool.submit(self._plan_job, feet, index, stride_m)

    def _take_plan(self) -> Plan:
        if self._future is not None:
            self._plan = self._future.result()
            self._future = None
        self.plan_times_s.append(self._plan.compute_s)
        return self._plan

    # -- tick -----------------------------------------------------------------------------------
    def step(self, state: RobotState, t_s: float) -> JointCommand:
        self._join_between()
        if self.t_start is None:
            self.t_start = t_s
        t = t_s - self.t_start
        self._last_quat = state.imu_quat_xyzw
        fk_jac_kernel(state.q, self.g, self._feet_meas, self._Jm)
        if self.seq.phase == Phase.STAND and self.est is None:
            return self._stand(state, t)
        est = self.est
        contact = state.foot_contact
        self._no_contact_t[~contact] = t
        self._contact_t[contact] = t
        stance = self.seq.stance_mask()
        self._seat_feet(stance, contact, t)
        odometry = stance & ~self._lost
        if self.seq.reflex_leg is not None:
            odometry[self.seq.reflex_leg] = False     # in the air over the hole, not an anchor
        est.update(self._feet_meas, state.imu_quat_xyzw, odometry, t, state.q)
        self._advance(state, t)
        cmd = self._command(t)
        self._start_between()
        return cmd

    def _seat_feet(self, stance: np.ndarray, contact: np.ndarray, t: float) -> None:
        """A stance foot that lost the ground (slid off a rim, or the body rocked off it) no
        longer anchors the odometry, and its setpoint goes down until it feels ground again;
        there it is re-anchored. The leg unloading for its swing is left alone."""
        p = self.p
        unloading = self.seq.phase in (Phase.UNLOAD, Phase.WAIT)
        on_four = self.seq.phase in (Phase.SHIFT, Phase.UNLOAD, Phase.WAIT)
        dt = t - self._t_prev if self._t_prev is not None else 0.0
        self._t_prev = t
        if not self._lost.any() and (t - self._contact_t[stance] < p.seat_after_s).all():
            return                       # every stance foot on the ground: the usual tick
        for j in range(N_LEGS):
            if not stance[j] or (unloading and j == self.seq.leg):
                self._lost[j] = False
                if not stance[j] or j != self.seq.reflex_leg:
                    self._seat_dz[j] = 0.0     # a reflex swing starts where the foot was lowered to
                continue
            if self._lost[j]:
                if contact[j]:
                    self.est.touchdown(j, self._feet_meas[j])
                    self._lost[j] = False
                    self._seat_dz[j] = 0.0
                else:
                    self._seat_dz[j] = min(self._seat_dz[j] + p.seat_speed_m_s * dt, p.seat_depth_m)
            elif t - self._contact_t[j] >= p.seat_after_s:
                self._lost[j] = True
                self.lost_feet += 1
                self._losses[j] += 1
                if on_four:
                    self._unsteady[j] = True

    def _stand(self, state: RobotState, t: float) -> JointCommand:
        p = self.p
        settle0 = 0.3
        if t < settle0:
            feet, vel = self.rest_feet, np.zeros((N_LEGS, 3))
        elif t < settle0 + p.stand_s:
            s = (t - settle0) / p.stand_s
            f, df = min_jerk(s)
            feet = self.rest_feet + (self.stand_feet - self.rest_feet) * f
            vel = (self.stand_feet - self.rest_feet) * (df / p.stand_s)
        else:
            feet, vel = self.stand_feet, np.zeros((N_LEGS, 3))
        self._standing_still = t >= settle0 + p.stand_s
        if t >= settle0 + p.stand_s + p.settle_s and self._map_ready() and self._grid_ready():
            self._begin_walk(state, t)
            return self._command(t)
        force = np.zeros((N_LEGS, 3))
        if t >= settle0:
            force[:, 2] = self.mass_kg * GRAVITY / N_LEGS
        return self._joint_command(feet, vel, force)

    def _begin_walk(self, state: RobotState, t: float) -> None:
        """Anchor the world frame at the start pose, build the estimator, plan the first steps."""
        from control.estimator import quat_to_matrix, rot_z, yaw_of
        R_imu = quat_to_matrix(state.imu_quat_xyzw)
        R = rot_z(self.start_yaw - yaw_of(R_imu)) @ R_imu
        rel = self._feet_meas @ R.T
        feet = np.zeros((N_LEGS, 3))
        feet[:, :2] = self.start_xy + rel[:, :2]
        grid = self._foothold_grid()
        ground = grid.height_at(feet[:, 0], feet[:, 1])
        feet[:, 2] = np.nan_to_num(ground, nan=0.0) + self.geo.foot_radius_m
        self.est = DeadReckoning(feet, self.start_yaw, self.geo.foot_radius_m)
        self.est.update(self._feet_meas, state.imu_quat_xyzw, np.ones(N_LEGS, bool), t, state.q)
        self.est.start_rolling()
        pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
        roll = math.atan2(R[2, 1], R[2, 2])
        self.body_vec = np.array([*self.est.pos, pitch, self.start_yaw, roll])
        self.body_rate = np.zeros(6)
        self.seq.index = 0
        self.seq._enter(Phase.LOAD, t)     # the first step begins after one load period
        self._submit_plan()

    def _advance(self, state: RobotState, t: float) -> None:
        seq, p = self.seq, self.p
        ph = seq.phase
        contact = bool(state.foot_contact[seq.leg])
        descending = False
        if ph == Phase.LOAD:
            leg = seq.last_leg
            s = min(1.0, seq.elapsed(t) / p.load_s)
            self.load[leg] = max(self.load[leg], s) if seq.steps > 0 else 1.0
            ready = seq.ready_for_step(t)
            # loaded on four feet and held for want of a map: as stable as a finished shift
            self._holding = ready and not self._map_ready()
            # on the wall clock the step waits for its plan here, loaded on four feet, rather
            # than the tick blocking on the planner thread (lockstep plans inline)
            planned = self._future is None or self._future.done()
            if ready and self._unseated is not None and not self._seated(state, t):
                return            # held on the feet that have ground (or re-placed: _seated)
            if ready and not self._holding and planned:
                self.load[:] = 1.0
                if seq.reflex_leg is not None and not self._reflex_unsteady:
                    self.load[seq.reflex_leg] = 0.0      # no ground under it to carry anything
                self._start_step(t)           # its geometry deferred (_plan_step)
        elif ph == Phase.SHIFT:
            if (p.reload_on_tip and self.load[seq.leg] < 1.0
                    and (seq.reflex_leg is None or self._reflex_unsteady)):
                # a re-shift: the leg unloaded for its swing takes its share back on first (not
                # a foot re-placed for want of ground: it has none to carry anything)
                self.load[seq.leg] = min(1.0, max(self.load[seq.leg], seq.elapsed(t) / p.load_s))
            unsteady = self._unsteady_leg([j for j in range(N_LEGS) if j != seq.leg])
            if unsteady is not None:
                self.unsteady_replaced += 1
                self._start_reflex(unsteady, t, unsteady=True)
                return
            self._hold_shift(t)
            self._follow_body(t)
            if seq.update(t) == Phase.UNLOAD:
                self._defer(self._begin_unload, t)
        elif ph == Phase.UNLOAD:
            self._follow_body(t)
            s = min(1.0, seq.elapsed(t) / p.load_s)
            self.load[seq.leg] = min(self.load[seq.leg], 1.0 - s)
            seq.update(t)
        elif ph == Phase.WAIT:
            self._follow_body(t)
            m = self._measured_margin(seq.leg)
            others = [j for j in range(N_LEGS) if j != seq.leg]
            grounded = bool((t - self._no_contact_t[others] >= p.stance_contact_s).all())
            unsteady = self._unsteady_leg(others)
            if unsteady is not None:
                self.unsteady_replaced += 1
                self._start_reflex(unsteady, t, unsteady=True)
                return
            # the leg due to swing, still down, carries its share again while a stance foot has
            # no ground (with the body moving on into the swing, three unloaded corners tip it)
            self.load[seq.leg] = 0.0 if grounded else 1.0
            if not grounded:
                self.contact_wait_ticks += 1
                reflex = self._reflex_leg(others, t)
                if reflex is not None:
                    self._start_reflex(reflex, t)
                    return
            margin_ok = grounded and m >= p.lift_margin_frac * p.margin_m
            if m < p.tip_margin_m and p.reload_on_tip:
                # the measured COM is outside the triangle the unloaded leg leaves: the body is
                # tipping toward that corner; reload the leg and shift again now, not after the
                # wait (a second on three feet with the COM outside them is a fall)
                if seq.reshift(t):
                    self.tip_reloads += 1
                    self._reshift(t)
                    return
            if (not margin_ok and grounded and p.margin_recovery and seq.reflex_leg is None
                    and seq.reshifts >= seq.max_reshifts and seq.elapsed(t) >= seq.wait_max_s):
                # the COM cannot be placed for this swing: re-place the stance foot whose lift
                # the measured COM allows best instead of stopping (the order then goes on)
                j = max(others, key=self._measured_margin)
                if self._measured_margin(j) >= p.lift_margin_frac * p.margin_m:
                    self.margin_recoveries += 1
                    self._start_reflex(j, t, unsteady=True, hole=False)
                    return
            new = seq.update(t, margin_ok=margin_ok)
            if new == Phase.SWING:
                self._start_swing(t)
            elif new == Phase.SHIFT:
                self._reshift(t)
            elif new == Phase.STOP:
                if not grounded:
                    # the wait ran out on a stance foot without ground, not on the COM margin
                    bare = [LEG_NAMES[j] for j in others
                            if t - self._no_contact_t[j] < p.stance_contact_s]
                    seq.reason = (f"stance foot {', '.join(bare)} found no ground (lowered up to "
                                  f"{100 * p.seat_depth_m:.0f} cm) before lift-off; measured COM "
                                  f"margin {100 * m:.1f} cm")
                self.stop_reason = seq.reason
                self.load[:] = 1.0
                self.done = True
        elif ph in (Phase.SWING, Phase.REACH):
            leg = seq.leg
            self._follow_body(t)
            if ph == Phase.SWING:
                self.swing_pos, self.swing_vel = self.swing.eval(t)
                descending = self.swing.descending(t)
                if contact and not descending and self.swing.phase(t) > 0.25:
                    if not self._collision_latched:
                        self.swing_collisions += 1
                        self._collision_latched = True
                else:
                    self._collision_latched = False
            else:
                depth = min(self._reach_depth, self._reach_speed * seq.elapsed(t))
                self.swing_pos = self.reach_from - np.array([0.0, 0.0, depth])
                self.swing_vel = np.array([0.0, 0.0, -self._reach_speed])
                descending = True
            m = self._measured_margin(leg)
            if ph == Phase.SWING and m < p.abort_margin_m and self.swing.phase(t) < 0.7:
                self._abort_swing(t)
                return
            self.margin_now = m
            self.swing_ticks += 1
            self.min_margin_swing = min(self.min_margin_swing, m)
            if m < p.margin_m:
                self.swing_ticks_below += 1
            new = seq.update(t, contact=contact, swing_descending=descending)
            if new == Phase.REACH:
                self.reach_from = self.swing.target.copy()
                self._reach_speed, self._reach_depth = p.reach_speed_m_s, p.reach_depth_m
                seq.reach_max_s = self._reach_depth / self._reach_speed
            elif new == Phase.LOAD:
                self._touchdown(leg, t)
                if not contact and p.reflex:
                    self._unseated = (leg, t)     # the search ran out: no ground under it yet

    def _hold_shift(self, t: float) -> None:
        """A stance foot that loses its ground in a COG shift (slid off a rim) stops the shift
        where the body is, until the seat has lowered it onto ground (or as long as that may
        take); then the shift goes on to its goal. Carried on, the COM leans on the corner that
        has gone."""
        p, seq = self.p, self.seq
        if self._shift_held is None:
            if seq.reflex_leg is not None and self._reflex_unsteady:
                return       # the shift carries the COM off the corner that is giving way
            if not self._lost_support() or self._held_shift_t == seq.t_phase:
                return                       # (once a shift: a foot that never finds ground
            self._held_shift_t = seq.t_phase  # is for the reflex step in WAIT)
            self._shift_held = (self.move.end.copy(), t)
            self.move = BodyMove(self.body_vec, self.body_vec, t, 1e-3)
            self.body_rate = np.zeros(6)
            self.shifts_held += 1
        goal, t0 = self._shift_held
        if self._lost_support() and t - t0 < p.seat_search_s:
            seq.shift_s = seq.elapsed(t) + 0.1          # the shift does not end while held
            return
        dur = bodymod.shift_duration(self.body_vec, goal, self._shift_s, p.body_speed_m_s,
                                     p.climb_speed_m_s, self._accel, self.geo.hips[:, :2])
        self.move = BodyMove(self.body_vec, goal, t, dur)
        seq.shift_s = seq.elapsed(t) + dur
        self._shift_held = None
        self.shift_held_s += t - t0

    def _lost_support(self) -> bool:
        """A foot of the coming swing's support triangle is without ground. The leg about to
        swing is not one of them (the shift carries the COM away from it; in a reflex step it is
        the foot that lost its ground, and holding the shift for it would only wait out the seat)."""
        lost = self._lost
        leg = self.seq.leg
        return bool(lost[:leg].any() or lost[leg + 1:].any())

    def _seated(self, state: RobotState, t: float) -> bool:
        """After a swing that found no ground: the next step waits until the foot has it (the
        stance seat lowers it), and re-places it by a reflex step when it never does; a shift
        onto a foot in the air tips the body toward it."""
        p = self.p
        leg, t0 = self._unseated
        if t - self._no_contact_t[leg] >= p.stance_contact_s:
            self._unseated = None
            return True
        if t - t0 >= p.reflex_give_up_s and self.seq.reflex_leg is None:
            self._unseated = None
            self._start_reflex(leg, t)
        return False

    def _reflex_leg(self, others, t: float) -> int | None:
        """A stance leg lowered to the seat's full depth without finding ground, if any."""
        p = self.p
        if not p.reflex or self.seq.reflex_leg is not None:
            return None
        for j in others:
            if self._lost[j] and t - self._contact_t[j] >= p.reflex_give_up_s:
                return j
        return None

    def _unsteady_leg(self, others) -> int | None:
        """A stance leg that lost its ground in this step's shift, unload or wait (on four feet),
        or unsteady_losses times since it touched down, and has found it again lower down, if
        any: the hold is one the loaded ball is leaving."""
        p = self.p
        if not (p.replace_unsteady and p.reflex) or self.seq.reflex_leg is not None:
            return None
        for j in others:
            # once it has ground again: a foot still without it is the seat's (and the reflex
            # step's for no ground, when the seat gives up)
            if (self._unsteady[j] or self._losses[j] >= p.unsteady_losses) and not self._lost[j]:
                return j
        return None

    def _start_reflex(self, leg: int, t: float, unsteady: bool = False, hole: bool = True) -> None:
        """Re-place a stance foot that lost its ground: the leg due to swing reloads, the map
        around the lost foothold is struck off, and the lost leg steps (planned from where the feet
        are) before the gait order goes on. An unsteady foot (it left its hold on four feet and
        found ground lower down) has only the disc around where it touched down struck off (the
        rim it sat on), carries its share until its unload, and its shift is never held."""
        est = self.est
        self._unsteady[:] = False
        if self._shift_held is not None:       # started in a held shift: that shift is over
            self.shift_held_s += t - self._shift_held[1]
            self._shift_held = None
        # an unsteady foot still stands on ground: it carries its share until its unload
        self._reflex_unsteady = unsteady
        # the reflex plan's grid build strikes it off (the planner thread, not the tick)
        if not hole:
            log.info("COM margin not met for leg %s at t = %.2f s: re-placing %s",
                     LEG_NAMES[self.seq.leg], t, LEG_NAMES[leg])
        elif unsteady and np.isfinite(self._td_xy[leg]).all():
            self.holes.append((float(self._td_xy[leg, 0]), float(self._td_xy[leg, 1]),
                               self.p.unsteady_hole_m))
            log.info("stance foot %s left its hold at t = %.2f s: reflex step",
                     LEG_NAMES[leg], t)
        else:
            self.holes.append((float(est.feet_world[leg, 0]), float(est.feet_world[leg, 1]),
                               self.p.reflex_hole_m))
            log.info("stance foot %s found no ground at t = %.2f s: reflex step", LEG_NAMES[leg], t)
        self.seq.begin_reflex(leg, t)
        # planned as if it were the leg's turn: with no stride, the hole struck off leaves a
        # hind foot little within reach behind it
        self._submit_plan(index=self.seq.order.index(leg),
                          stride_m=self._gait_for(self.p.rough_height_m + 1e-6)[0])

    def _abort_swing(self, t: float) -> None:
        """The body tips toward the swing corner: put the swing foot down where it is, fast,
        onto whatever the map shows under it (the next plan starts from wherever it lands)."""
        p = self.p
        self.aborted_swings += 1
        self.reach_from = self.swing_pos.copy()
        ground = self._grid.height_at(np.array([self.swing_pos[0]]), np.array([self.swing_pos[1]]))[0]
        above = self.swing_pos[2] - (ground + self.geo.foot_radius_m) if np.isfinite(ground) else 0.0
        self._reach_speed = p.abort_speed_m_s
        self._reach_depth = max(p.reach_depth_m, above + 0.02)
        self.seq.reach_max_s = self._reach_depth / self._reach_speed
        self.seq.abort_swing(t)
        log.info("swing of leg %d abandoned at t = %.2f s: measured COM margin below %.1f cm",
                 self.seq.leg, t, 100 * p.abort_margin_m)

    def _measured_margin(self, swing_leg: int) -> float:
        est = self.est
        com = est.pos + est.R @ (self._com_k * self._feet_meas.sum(axis=0))
        tri = est.feet_world[[j for j in range(N_LEGS) if j != swing_leg], :2]
        return support_margin(com[:2], tri)

    def _follow_body(self, t: float) -> None:
        m = self.move
        if m is None:
            return
        if m.m1 is not None and m.m1.any() and m.finished(t):
            # it ended at a rate and nothing took over (a late touch-down, a wait): brake within
            # the acceleration limit, a few millimetres on along the way it was going
            v = m.m1 / m.duration
            tau = max(0.02, 1.5 * math.hypot(v[0], v[1]) / self._accel)
            m = self.move = BodyMove(m.end, m.end + v * (0.5 * tau), m.t0 + m.duration, tau, v)
            self._brake = m
        self.body_vec, self.body_rate = m.eval(t)

    def _start_step(self, t: float) -> None:
        p, seq, est = self.p, self.seq, self.est
        if est.pos[0] >= p.goal_x_m:
            self._finish(t, "goal reached")
            self.reached_goal = True
            return
        if est.pos[0] > self._best_x + p.progress_m:
            self._best_x, self._best_step = float(est.pos[0]), seq.steps
        elif seq.steps - self._best_step >= p.progress_steps:
            self._finish(t, f"no progress: {p.progress_steps} steps without gaining "
                            f"{100 * p.progress_m:.0f} cm (the footholds ahead are out of reach)")
            return
        plan = self._take_plan()
        if not plan.ok:
            self.plan_failures += 1
            self._finish(t, f"planner: {plan.reason}")
            return
        self._plan = plan
        self._unsteady[:] = False
        self._defer(self._plan_step, t)

    def _plan_step(self, t: float) -> None:
        """The step's geometry: the COG shift to the swing's support triangle and the swing's body
        move after it (_start_step's, deferred to between ticks on the wall clock)."""
        p, seq, est = self.p, self.seq, self.est
        plan = self._plan
        # a reflex step (a stance foot re-placed out of the order) goes at the rough-ground gait
        # at least: the fast smooth-ground gait tipped the body over a foot lost in a hole
        rough = plan.rough_m if seq.reflex_leg is None else max(plan.rough_m, p.rough_height_m + 1e-6)
        self._stride, self._swing_s, self._accel, self._shift_s = self._gait_for(rough)
        self._run_on = p.com_run_on and p.rough_height_m < plan.rough_m <= p.very_rough_height_m
        self.seq.swing_s = self._swing_s
        step = plan.steps[0]
        leg = seq.leg
        if step.leg != leg:
            raise RuntimeError(f"plan for leg {step.leg} while leg {leg} is next")
        feet = est.feet_world
        stance = [j for j in range(N_LEGS) if j != leg]
        tri = feet[stance, :2]
        after = feet.copy()
        after[leg] = step.target
        # The least shift that makes the swing safe: the COG only moves as far as it must.
        com_off = self._com_offset()
        com_now = self.body_vec[:2] + com_off
        target_com = cog_target(tri, com_now, p.margin_m + p.margin_buffer_m)
        if target_com is None:
            # a foot that touched down off its target can leave a triangle too small for the
            # tracking buffer: the margin itself is what the swing needs (counted)
            target_com = cog_target(tri, com_now, p.margin_m)
            self.buffer_waived += target_com is not None
        if target_com is None:
            self._finish(t, f"support triangle of leg {leg}'s swing cannot hold the margin")
            return
        z_now, pitch_now, roll_now = self._pose_for(feet)
        z_after, pitch_after, roll_after = self._pose_for(after)
        goal_xy = self._body_for_com(target_com, com_now)
        pitch_goal = 0.5 * (pitch_now + pitch_after)
        roll_goal = 0.5 * (roll_now + roll_after)
        z_reach = min(bodymod.reach_max_z(feet, pitch_goal, self.geo.foot_radius_m, roll_goal),
                      bodymod.reach_max_z(after, pitch_goal, self.geo.foot_radius_m, roll_goal))
        z_goal = max(0.5 * (z_now + z_after),
                     min(self._belly_z(goal_xy, pitch_goal, roll_goal), z_reach))
        z_goal = self.planner.clear_legs_z(self._grid, feet, goal_xy, pitch_goal, z_goal, z_reach,
                                           roll=roll_goal)
        goal = np.array([goal_xy[0], goal_xy[1], z_goal, pitch_goal, self.start_yaw, roll_goal])
        self._step_after = after
        self._step_tri = tri
        self._step_target_com = target_com
        self.min_margin_planned = min(self.min_margin_planned, support_margin(target_com, tri))
        # The swing's body move (from the shift's goal on, through the unload and the swing) is
        # planned now, so the shift can end at the rate that move begins with: the COM runs on
        # into the swing instead of stopping in between.
        if p.continuous_com and self._no_shift(goal):
            # the body is (nearly) where the swing needs it: no shift, it runs on into the
            # swing's move (planned at the unload from where it is)
            self._swing_move = None
            seq.begin_step(t, 0.0)
            return
        d = goal - self.body_vec
        n = math.hypot(d[0], d[1])
        arrive = None
        if n > p.com_rate_min_shift_m:
            arrive = np.zeros(6)
            arrive[:2] = d[:2] / n
        options = self._swing_body_move(goal, leg, step.target, arrive_dir=arrive)
        v_now = self.body_rate.copy() if p.continuous_com else None
        best = None
        for m in options:
            v_goal = None if not m.m0.any() else m.m0 / m.duration
            dur = bodymod.moving_duration(self.body_vec, goal, v_now, v_goal, self._shift_s,
                                          p.body_speed_m_s, p.climb_speed_m_s, self._accel,
                                          self.geo.hips[:, :2])
            if best is None or dur < best[0] - 1e-9:
                best = (dur, m, v_goal)
        dur, self._swing_move, v_goal = best
        if not np.array_equal(self._swing_move.end, options[0].end):
            self.run_on_moves += 1         # the shift arrives fast; the body runs on, not back
        self.move = BodyMove(self.body_vec, goal, t, dur, v_now, v_goal)
        seq.begin_step(t, dur)

    def _no_shift(self, goal: np.ndarray) -> bool:
        """The shift's goal is within a few millimetres of where the body's present move takes
        it, and no hip's height changes by more than a centimetre (the swing's move makes the
        body's height and attitude changes, within the climb rate over its time)."""
        end = self.move.end if self.move is not None else self.body_vec
        d = goal - end
        if math.hypot(d[0], d[1]) >= 0.003:
            return False
        h = self.geo.hips[:, :2]

        def hip_z(v):
            return v[2] - math.sin(v[3]) * h[:, 0] + math.cos(v[3]) * math.sin(v[5]) * h[:, 1]
        return float(np.abs(hip_z(goal) - hip_z(end)).max()) < self.p.no_shift_climb_m

    def _reshift(self, t: float) -> None:
        """The measured COM fell short: move the COG to the safest point of the triangle."""
        p = self.p
        tri = self._step_tri
        inner = inset_triangle(tri, p.margin_m + p.margin_buffer_m)
        target_com = incentre(tri) if inner is None else incentre(inner)
        # aim by the measured shortfall too: the body sits where it sits, not where it was sent
        est = self.est
        com_meas = (est.pos + est.R @ (self._com_k * self._feet_meas.sum(axis=0)))[:2]
        com_des = self.body_vec[:2] + self._com_offset()
        aim = target_com + (com_des - com_meas)
        goal = self.body_vec.copy()
        goal[:2] = self._body_for_com(aim, com_des)
        v_now = self.body_rate.copy() if p.continuous_com else None
        dur = bodymod.moving_duration(self.body_vec, goal, v_now, None, self._shift_s,
                                      p.body_speed_m_s, p.climb_speed_m_s, self._accel,
                                      self.geo.hips[:, :2])
        self.move = BodyMove(self.body_vec, goal, t, dur, v_now)
        self.seq.shift_s = dur
        self._swing_move = None            # planned again from where this shift ends

    def _begin_unload(self, t: float) -> None:
        """The shift is done: the body goes on into the swing's move (the unload, any wait for
        the measured margin and the swing itself all run on it)."""
        if not self.p.continuous_com:
            return                     # the body waits, still, for the lift-off (_start_swing)
        m = self._swing_move
        prev = self.move
        # the shift ended this tick at the rate the planned move begins with (_follow_body has
        # just started its brake, from the shift's end): the planned move takes over from it
        braking = (m is not None and prev is self._brake and t - prev.t0 <= 0.004
                   and np.array_equal(prev.start, m.start))
        if m is not None and (braking or (np.array_equal(self.body_vec, m.start) and prev.finished(t))):
            # on from the shift's exact end (the tick after it), at the rate it ended with
            t_end = prev.t0 if braking else prev.t0 + prev.duration
            t0 = t_end if t - t_end <= 0.004 else t
        else:
            m = self._swing_body_move(self.body_vec, self.seq.leg, self._plan.steps[0].target,
                                      v_start=self.body_rate.copy())[0]
            t0 = t
        self.move = BodyMove(m.start, m.end, t0, m.duration,
                             None if m.m0 is None else m.m0 / m.duration,
                             None if m.m1 is None else m.m1 / m.duration)
        self._swing_move = None

    def _start_swing(self, t: float) -> None:
        p, seq, est = self.p, self.seq, self.est
        leg = seq.leg
        step = self._plan.steps[0]
        start = est.feet_world[leg].copy()
        if seq.reflex_leg is not None:
            start = self.feet_cmd_world[leg].copy()     # lowered into the hole, not the foothold
            self._seat_dz[leg] = 0.0
        target = step.target.copy()
        target[2] -= p.press_m
        top = self._grid.max_height_along(start[:2], target[:2], 0.02)
        apex = apex_height(top, start[2], target[2], p.step_clearance_m, self.geo.foot_radius_m)
        self.swing = SwingPath(start, target, apex, t, self._swing_s)
        self.swing_pos, self.swing_vel = start, np.zeros(3)
        if not p.continuous_com:
            m = self._swing_move
            if m is None or not np.array_equal(self.body_vec, m.start):
                m = self._swing_body_move(self.body_vec, leg, step.target)[0]
            self.move = BodyMove(self.body_vec, m.end, t, m.duration)
            self._swing_move = None

    def _swing_body_move(self, b0: np.ndarray, leg: int, step_target: np.ndarray,
                         v_start=None, arrive_dir=None) -> list[BodyMove]:
        """The body's move for the coming unload and swing, from pose b0 (the shift's goal).

        During the swing the body moves, inside the same support triangle, toward the next
        swing's support triangle (from the plan's next step), so the next shift is short; as far
        as the acceleration limit allows (the segment stays in the triangle). Options: the
        move beginning at v_start (given), or at rest and at 1.5, 1 or 0.5 of the segment's
        mean rate along it (for the shift before it to end at; the first is the one from rest)."""
        p = self.p
        grid = self._grid
        start = self.est.feet_world[leg]
        target = np.asarray(step_target, float).copy()
        target[2] -= p.press_m
        tri = self._step_tri
        nxt = self._next_support()
        if nxt is not None:
            inner_next = inset_triangle(nxt, p.margin_m + p.margin_buffer_m)
            aim = incentre(nxt) if inner_next is None else incentre(inner_next)
        else:
            aim = self._step_after[:, :2].mean(axis=0)
        end_com = cog_target(tri, aim, p.margin_m + p.margin_buffer_m)
        if end_com is None:           # a triangle planned with the bare margin (see _start_step)
            end_com = cog_target(tri, aim, p.margin_m)
        if end_com is None:
            end_com = np.asarray(self._step_target_com, float)
        com_now = b0[:2] + self._com_offset(b0)
        com_end_feet = com_now + self._com_gain_leg * (target[:2] - start[:2])
        both = None
        if p.continuous_com and nxt is not None:
            # where this swing's and the next one's triangles overlap (both with the margin), the
            # nearest point of the overlap: the next swing then needs no shift at all
            inner, inner_next = (inset_triangle(tri, p.margin_m + p.margin_buffer_m),
                                 inset_triangle(nxt, p.margin_m + p.margin_buffer_m))
            if inner is not None and inner_next is not None:
                both = bodymod.clip_convex(inner, inner_next)
                if len(both) >= 3:
                    end_com = bodymod.nearest_in_polygon(com_end_feet, both)
                else:
                    both = None
        z_after, pitch_after, roll_after = self._pose_for(self._step_after)
        # with the swing foot at its target, where must the body be for the COM to be at end_com
        end_xy = self._body_for_com(end_com, com_end_feet, b0)
        z_reach = bodymod.reach_max_z(self._step_after, pitch_after, self.geo.foot_radius_m,
                                      roll_after)
        z_after = max(z_after, min(self._belly_z(end_xy, pitch_after, roll_after), z_reach))
        z_after = self.planner.clear_legs_z(grid, self._step_after, end_xy, pitch_after, z_after,
                                            z_reach, roll=roll_after)
        end = np.array([end_xy[0], end_xy[1], z_after, pitch_after, self.start_yaw, roll_after])
        self.min_margin_planned = min(self.min_margin_planned, support_margin(end_com, tri))
        if not p.continuous_com:
            # as far as the acceleration limit allows in one swing, from rest to rest
            d = math.hypot(end[0] - b0[0], end[1] - b0[1])
            d_max = self._accel * self._swing_s ** 2 / bodymod.MIN_JERK_PEAK_ACC
            if d > d_max:
                end[:2] = b0[:2] + (end[:2] - b0[:2]) * (d_max / d)
            return [BodyMove(b0, end, 0.0, self._swing_s)]
        # It runs from the unload to the next step's start (unload, swing, load) and ends at a
        # rate toward where the next shift goes (that shift begins at it); as far toward its end
        # point, and as fast at its end, as the acceleration limit allows.
        T = self._swing_s + 2 * p.load_s
        u = None
        if nxt is not None:
            nxt_com = cog_target(nxt, end_com, p.margin_m + p.margin_buffer_m)
            if nxt_com is not None:
                dcom = nxt_com - end_com
                n = math.hypot(dcom[0], dcom[1])
                if n > p.com_rate_min_shift_m:
                    u = np.zeros(6)
                    u[:2] = dcom / n
        ends = (p.com_end_rates_m_s if u is not None else ()) + (0.0,)
        v0 = np.zeros(6) if v_start is None else np.asarray(v_start, float)
        foot_com = self._com_gain_leg * (target[:2] - start[:2])
        s = np.linspace(0.0, 1.0, 9)
        sigma = np.clip((s - 0.2) / 0.6, 0.0, 1.0)[:, None]     # the swing foot's travel
        floor = p.margin_m + 0.5 * p.margin_buffer_m

        def ok(m: BodyMove, check_path: bool = True) -> bool:
            if m.peak_accel_xy() > self._accel * 1.001:
                return False
            if not check_path:
                return True
            path = m.samples(len(s))[:, :2]
            com = com_now + foot_com * sigma + (path - b0[:2]) * (1.0 - self._com_gain)
            if m.m1 is not None and m.m1.any():
                # where the brake (_follow_body) would take it if the swing ran late
                v = m.m1[:2] / m.duration
                tau = max(0.02, 1.5 * math.hypot(v[0], v[1]) / self._accel)
                com = np.vstack([com, com[-1] + v * (0.5 * tau) * (1.0 - self._com_gain)])
            return bool(bodymod.support_margins(com, tri).min() >= floor)

        best = None
        for f in (1.0, 0.8, 0.64, 0.5, 0.4, 0.3, 0.2):
            e = end.copy()
            e[:2] = b0[:2] + (end[:2] - b0[:2]) * f
            for v in ends:
                m = BodyMove(b0, e, 0.0, T, v0, None if v == 0.0 else u * v)
                if ok(m, check_path=v != 0.0):
                    best = m
                    break
            if best is not None:
                break
        if best is None:
            best = m
        out = [best]
        if v_start is None:
            # faster at its start, the shift before it ending at that rate (the caller picks):
            # along the move, or on along the shift's way (the body swinging on into the triangle
            # and back while the foot is in the air)
            v1 = None if best.m1 is None else best.m1 / T
            starts = [(best.end - b0) * (k / T) for k in (1.5, 1.0, 0.5)]
            if arrive_dir is not None:
                starts += [arrive_dir * v for v in p.com_arrive_rates_m_s]
            for v in starts:
                m = BodyMove(b0, best.end, 0.0, T, v, v1)
                if ok(m):
                    out.append(m)
            if arrive_dir is not None and both is not None and self._run_on:
                # or on along the shift's way without coming back: the move ends where a move
                # from that rate to rest would (half its rate times its time on), the COM drawn
                # back into the overlap of the two triangles, so the next swing still needs no
                # shift. The shift may then arrive faster than a move that must turn back allows.
                for v in p.com_run_on_rates_m_s:
                    e = best.end.copy()
                    e[:2] += arrive_dir[:2] * (0.5 * v * T)
                    com_e = com_now + foot_com + (e[:2] - b0[:2]) * (1.0 - self._com_gain)
                    com_e = bodymod.nearest_in_polygon(com_e, both)
                    e[:2] = b0[:2] + (com_e - com_now - foot_com) / (1.0 - self._com_gain)
                    m = BodyMove(b0, e, 0.0, T, arrive_dir * v, None)
                    if ok(m):
                        out.append(m)
                        break
        return out

    def _body_for_com(self, com_target, com_now, b0=None) -> np.ndarray:
        """Body xy that puts the COM at com_target, the feet fixed: the legs trail the body
        (com_now: the COM with the body at b0, default the commanded pose)."""
        b0 = self.body_vec if b0 is None else b0
        return b0[:2] + (np.asarray(com_target) - com_now) / (1.0 - self._com_gain)

    def _belly_z(self, body_xy, pitch: float, roll: float = 0.0) -> float:
        """Lowest body height at body_xy that keeps the trunk off the rocks (the map):
        bodymod.belly_min_z, in the planner's kernel (a step's first tick calls this)."""
        g = self._grid
        out = np.empty(1)
        kern.belly_kernel(np.ascontiguousarray(g.heights_dilated, dtype=float),
                          float(g.origin_xy[0]), float(g.origin_xy[1]), float(g.cell_m),
                          float(body_xy[0]), float(body_xy[1]), math.cos(self.start_yaw),
                          math.sin(self.start_yaw), bodymod._BELLY_XY, np.array([float(pitch)]),
                          np.array([float(roll)]), bodymod.BELLY_HALF_M[2], bodymod.BELLY_CLEARANCE_M,
                          out)
        return float(out[0])

    def _pose_for(self, feet_world: np.ndarray) -> tuple[float, float, float]:
        """Body z, pitch and roll that follow the ground under these feet (4, 3):
        body_pose_from_feet, in the planner's kernels (a step's first tick calls this)."""
        p, r = self.p, self.geo.foot_radius_m
        f = np.ascontiguousarray(feet_world, dtype=float)
        feet4, yx = np.empty((1, 4, 3)), np.empty((2, 2))
        kern.pose_args_kernel(f[None], 0, f[:1, :2].copy(), f[:1, 2].copy(), r, feet4, yx)
        atan = np.arctan2(yx[0], yx[1])
        pitch, full, level = np.empty(1), np.empty(1), np.empty((1, 4))
        need = kern.level_kernel(feet4, atan, r, p.max_pitch_rad, p.max_roll_rad, bodymod.HIP_X_M,
                                 bodymod.ROLL_SPAN_M, pitch, full, level)
        tan_f = np.tan(bodymod.ROLL_FRACTIONS[1:, None] * full[need][None, :])
        roll, gmin, z = np.empty(1), np.empty(1), np.empty(1)
        kern.pose_kernel(feet4, level, pitch, full, need, tan_f, bodymod.ROLL_FRACTIONS, r,
                         p.body_height_m, bodymod.HIP_X_M, bodymod.ROLL_SPAN_M,
                         bodymod.HIP_ABOVE_LOWEST_MAX_M, bodymod.HIP_ABOVE_HIGHEST_MIN_M, roll, gmin, z)
        return float(z[0]), float(pitch[0]), float(roll[0])

    def _com_offset(self, b0=None) -> np.ndarray:
        """COM minus body origin, world xy, for the commanded feet (body at pose b0, default
        the commanded pose)."""
        b0 = self.body_vec if b0 is None else b0
        R = rotation(b0[3], b0[4], b0[5])
        return (R @ com_body((self.feet_cmd_world - b0[:3]) @ R, self.geo))[:2]

    def _next_support(self) -> np.ndarray | None:
        """Support triangle (3, 2) of the swing after this one, from the plan's next step."""
        plan = self._plan
        if plan is None or len(plan.steps) < 2:
            return None
        after = self._step_after.copy()
        nxt = plan.steps[1]
        return after[[j for j in range(N_LEGS) if j != nxt.leg], :2]

    def _touchdown(self, leg: int, t: float) -> None:
        self.est.touchdown(leg, self._feet_meas[leg])
        self._td_xy[leg] = self.est.feet_world[leg, :2]
        self._losses[leg] = 0
        self.load[leg] = 0.0
        if not self.p.continuous_com:
            self.move = BodyMove(self.body_vec, self.body_vec, t, 1e-3)
            self.body_rate = np.zeros(6)
        self._submit_plan()

    def _finish(self, t: float, reason: str) -> None:
        p = self.p
        feet = self.est.feet_world
        z, pitch, roll = self._pose_for(feet)
        c = feet[:, :2].mean(axis=0)
        goal = np.array([c[0], c[1], z, pitch, self.start_yaw, roll])
        self.move = BodyMove(self.body_vec, goal, t, 1.0)
        self.stop_reason = reason
        self.seq.stop(t, reason)
        self.load[:] = 1.0

    # -- command ----------------------------------------------------------------------------------
    def _command(self, t: float) -> JointCommand:
        seq, est = self.seq, self.est
        if seq.phase == Phase.STOP:
            self._follow_body(t)
            if self.move is not None and self.move.finished(t):
                self.done = True
        feet_w = self.feet_cmd_world
        feet_w[:] = est.feet_world
        feet_w[:, 2] -= self._seat_dz
        vel_w = np.zeros((N_LEGS, 3))
        if seq.swinging:
            feet_w[seq.leg] = self.swing_pos
            vel_w[seq.leg] = self.swing_vel
        bx = self.body_vec
        R = rotation(bx[3], bx[4], bx[5])
        feet_b = (feet_w - bx[:3]) @ R
        vel_b = (vel_w - self.body_rate[:3]) @ R
        # weight split over the loaded feet at the desired COM
        loads = self._loads
        loads[:] = self.load
        if seq.swinging:
            loads[seq.leg] = 0.0
        com = bx[:3] + R @ (self._com_k * feet_b.sum(axis=0))
        load_split_kernel(com[0], com[1], feet_w, loads, self.mass_kg * GRAVITY, self._fz)
        # ground reaction is vertical in the world: express it in the measured body frame
        force = np.outer(self._fz, est.R[2, :])
        return self._joint_command(feet_b, vel_b, force)

    def _joint_command(self, feet_b, vel_b, force_b) -> JointCommand:
        n = leg_command_kernel(np.ascontiguousarray(feet_b), np.ascontiguousarray(vel_b),
                               np.ascontiguousarray(force_b), self.g, self.q_min, self.q_max,
                               self.tau_max, self.hip_motor_max, self._q, self._qd, self._tau,
                               self._J, self._tmp,
                               self._ok)
        self.clamped += n
        if not self._ok.all():
            self.unreachable_ticks += 1
        np.clip(self._qd, -15.0, 15.0, out=self._qd)
        return JointCommand(q=self._q.copy(), qd=self._qd.copy(), kp=self.kp.copy(),
                            kd=self.kd.copy(), tau_ff=self._tau.copy())

    # -- report -----------------------------------------------------------------------------------
    @property
    def phase(self) -> str:
        return self.seq.phase.value

    @property
    def stable(self) -> bool:
        """Body still on four feet: a COG shift finished, standing before the walk, or loaded
        and held for want of a map (after a perception worker failure)."""
        if self.est is None:
            return self._standing_still
        return self.seq.stable or (self._holding and self.seq.phase == Phase.LOAD)

    def _grid_ready(self) -> bool:
        """The newest map's foothold grid is built, for the walk to begin on. On the wall clock
        it is built on the planner thread while the robot stands (a first onboard map's grid
        took ~11 ms: in _begin_walk it was a tick's); lockstep builds it in _begin_walk."""
        if self._pool is None:
            return True
        if self._grid_job is not None:
            if not self._grid_job.done():
                return False
            job, self._grid_job = self._grid_job, None
            job.result()
        if self._grid_raw is not None and self._grid_raw.version == self.map_source.latest().version:
            return True
        self._grid_job = self._pool.submit(self._foothold_grid)
        return False

    def _map_ready(self) -> bool:
        # an onboard map source is not ready before its first map or after a worker failure
        return getattr(self.map_source, "ready", True)

    def pose_estimate(self) -> np.ndarray:
        """4×4 world ← body: the controller's own estimate (the start pose before walking)."""
        T = np.eye(4)
        if self.est is not None:
            T[:3, :3], T[:3, 3] = self.est.R, self.est.pos
            return T
        from control.estimator import quat_to_matrix, rot_z, yaw_of
        R_imu = quat_to_matrix(self._last_quat)
        T[:3, :3] = rot_z(self.start_yaw - yaw_of(R_imu)) @ R_imu
        foot_z = self.stand_feet[:, 2].mean() if self._standing_still else self.rest_feet[:, 2].mean()
        T[:3, 3] = (*self.start_xy, self.geo.foot_radius_m - foot_z)
        return T

    def report(self) -> dict:
        self._join_between()          # the last tick's step work, if the loop ended on one
        pt = np.array(self.plan_times_s) if self.plan_times_s else np.array([np.nan])
        return {
            "steps": self.seq.steps,
            "stop_reason": self.stop_reason,
            "reached_goal_estimate": self.reached_goal,
            "estimated_x_m": float(self.est.pos[0]) if self.est is not None else 0.0,
            "min_margin_planned_m": float(self.min_margin_planned),
            "min_margin_swing_measured_m": float(self.min_margin_swing),
            "swing_ticks": self.swing_ticks,
            "swing_ticks_below_margin": self.swing_ticks_below,
            "swing_collisions": self.swing_collisions,
            "early_touchdowns": self.seq.early_touchdowns,
            "late_touchdowns": self.seq.late_touchdowns,
            "missed_touchdowns": self.seq.missed_touchdowns,
            "lift_off_timeouts": self.seq.wait_timeouts,
            "reshifts": self.seq.reshifts_total,
            "margin_buffer_waived": self.buffer_waived,
            "aborted_swings": self.aborted_swings,
            "contact_wait_ticks": self.contact_wait_ticks,
            "lost_stance_feet": self.lost_feet,
            "reflex_steps": self.seq.reflex_steps,
            "unsteady_replaced": self.unsteady_replaced,
            "margin_recoveries": self.margin_recoveries,
            "tip_reloads": self.tip_reloads,
            "shifts_held": self.shifts_held,
            "shift_held_s": self.shift_held_s,
            "odometry_reanchors": self.est.reanchors if self.est is not None else 0,
            "clamped_values": self.clamped,
            "unreachable_ticks": self.unreachable_ticks,
            "plan_p50_s": float(np.nanmedian(pt)),
            "plan_max_s": float(np.nanmax(pt)),
            "plans": len(self.plan_times_s),
            "between_ticks_jobs": self.between_jobs,
            "run_on_moves": self.run_on_moves,
            "phase_time_s": {k: round(v, 4) for k, v in self.seq.phase_time_s.items()},
            "load_extra_s": round(self.seq.load_extra_s, 4),
        }
