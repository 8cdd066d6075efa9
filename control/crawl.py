"""The static-crawl controller: rise, then step across the terrain to the goal and stand.

Per tick (500 Hz): leg odometry + IMU → pose estimate; the gait sequencer advances on time, foot
contact and the measured COM margin; the body follows minimum-jerk moves between statically stable
poses; the swing foot follows its clearance path; IK on the body-frame feet gives q, the Jacobian
gives qd, and τ = −Jᵀ f carries the body weight split over the loaded feet (ramped off before
lift-off and on after touch-down). The footstep planner runs in a worker thread after every
touch-down on the newest map; its result is joined when the next step begins (in lockstep that
join makes the run deterministic, in real time it is normally ready long before).

`Crawl` is the sequencer's side: it runs the phases and wires its collaborators, each holding its
own state: the body planner (control.body_planner: the COG shifts and the body's moves), the
stance tracker (control.stance: ground under the stance feet, the seat, the measured margin), the
planner thread (control.plan_thread: foothold grid, plans, between-tick work), the swing path
(control.swing) and the estimator (control.estimator). The runtime sees the crawl only through
the few public members listed under "what the runtime sees".
"""
from __future__ import annotations

import logging
import math

import numpy as np

from control.body import balance_point, load_split_kernel, rotation
from control.body_planner import BodyPlanner
from control.crawl_params import CrawlParams
from control.estimator import DeadReckoning
from control.footholds import FootholdWeights
from control.gait import Phase, Sequencer
from control.kinematics import (LITTLEDOG, com_feet_gain, fk_jac_kernel, forward, geometry_array,
                                leg_command_kernel)
from control.plan_thread import PlanThread
from control.planner import FootstepPlanner, PlannerParams
from control.stance import StanceTracker
from control.standup import REST_Q, gains
from control.swing import SwingPath, apex_height
from control.trajectory import min_jerk
from firmware_iface.messages import LEG_NAMES, N_LEGS, JointCommand, RobotState

__all__ = ["Crawl", "CrawlParams"]

log = logging.getLogger(__name__)
GRAVITY = 9.81


class Crawl:
    """Controller protocol: step(state, t_s) -> JointCommand, done."""

    between_ticks: bool | None = None    # the default of __init__'s between_ticks (None: wall clock)

    def __init__(self, params: CrawlParams, planner_params: PlannerParams, order, map_source,
                 mass_kg: float, kp3, kd3, q_min, q_max, tau_max,
                 start_xy=(0.0, 0.0), start_yaw: float = 0.0, threaded_planner: bool = True,
                 weights: FootholdWeights = FootholdWeights(), hip_motor_max: float = 0.0,
                 route: bool = True, between_ticks: bool | None = None):
        self._p = params
        self.geo = LITTLEDOG
        self.g = geometry_array(self.geo)
        self.map_source = map_source
        self.seq = Sequencer(order, params.load_s, params.swing_s, params.lift_wait_s,
                             params.reach_depth_m / params.reach_speed_m_s)
        self.planner = FootstepPlanner(planner_params, self.seq.order)
        self.mass_kg = mass_kg
        self.kp, self.kd = gains(kp3, kd3)
        self.q_min, self.q_max = np.asarray(q_min, float), np.asarray(q_max, float)
        self.tau_max = np.asarray(tau_max, float)
        self.hip_motor_max = float(hip_motor_max)     # the hips' differential pair, 0: none
        self.start_xy = np.asarray(start_xy, float)
        self.start_yaw = start_yaw
        # A step's geometry (the COG shift and the swing's body move, a few milliseconds of
        # numpy on small arrays) runs between ticks, on the planner's thread, after the command
        # of the tick that begins it went out: that command does not use it, the next tick joins
        # it first thing (see _defer). Default: on the wall clock (threaded planner) only;
        # lockstep computes it in place, in the tick.
        if between_ticks is None:
            between_ticks = threaded_planner if self.between_ticks is None else self.between_ticks
        self.thread = PlanThread(params, self.planner, map_source, weights, float(self.start_xy[1]),
                                 route, threaded_planner, between_ticks)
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
        self._com_gain = com_feet_gain()
        self._com_k = self._com_gain / N_LEGS          # com_body(feet) = k · Σ (feet − hips)
        self._balance = False          # the load split balances beyond the measured COM (rough)
        self._loads = np.ones(N_LEGS)
        self._fz = np.zeros(N_LEGS)
        self.feet_cmd_world = np.zeros((N_LEGS, 3))
        self.body = BodyPlanner(params, self.geo, self.planner, start_yaw, self.feet_cmd_world,
                                self._com_gain)
        self.stance = StanceTracker(params, self._feet_meas, self._com_k)
        self.est: DeadReckoning | None = None
        self.t_start: float | None = None
        self._standing_still = False
        self._last_quat = np.array([0.0, 0.0, 0.0, 1.0])
        self.done = False
        self.swing: SwingPath | None = None
        self.swing_pos = np.zeros(3)
        self.swing_vel = np.zeros(3)
        self.reach_from = np.zeros(3)
        self._reach_speed = params.reach_speed_m_s
        self._reach_depth = params.reach_depth_m
        self.load = np.ones(N_LEGS)           # share of the body weight each foot may carry
        self._follow_load = False             # the body moves on in this step's load (follow_in_load)
        # report
        self.clamped = 0
        self.unreachable_ticks = 0
        self.min_margin_swing = math.inf      # measured (IMU + joint angles + footholds)
        self.swing_ticks = 0
        self.swing_ticks_below = 0
        self.swing_collisions = 0
        self._collision_latched = False
        self.plan_failures = 0
        self.stop_reason = ""
        self.reached_goal = False
        self.margin_now = math.nan
        self.aborted_swings = 0
        self.contact_wait_ticks = 0     # lift-off held: a stance foot without ground
        self._holding = False          # loaded on four feet, waiting for a (fresh) map
        self._best_x, self._best_step = -math.inf, 0
        self._unseated: tuple | None = None   # (leg, t): a swing that ended without ground

    @property
    def p(self) -> CrawlParams:
        return self._p

    @p.setter
    def p(self, params: CrawlParams) -> None:
        """Parameters replaced before the walk begins (the crawl's constants, in tests): its
        collaborators take them too."""
        self._p = self.thread.p = self.body.p = self.stance.p = params

    # -- set-up ---------------------------------------------------------------------------------
    def warm(self) -> None:
        """Build the first foothold grid before the loop starts (the kernels are
        runtime.warmup's: the caller warms its CONTROL_MODULES first)."""
        self.thread.foothold_grid()

    def close(self) -> None:
        self.thread.close()

    def _defer(self, method, *args) -> None:
        """Run method(*args) after this tick's command, before the next tick (on the wall clock),
        or now (lockstep). Only for work whose results this tick's command does not read (the
        shift and swing moves a step begins with: the next tick's body follows them); the state
        it reads is the tick's, as nothing else writes the crawl until the next tick joins it."""
        if not self.thread.defers:
            method(*args)
        else:
            # the command rewrites the commanded feet in place: the work sees them as it would
            # have in the tick, before the command
            self.thread.defer(self._between_work, method, args, self.feet_cmd_world.copy())

    def _between_work(self, method, args, feet_cmd: np.ndarray) -> None:
        now = self.feet_cmd_world.copy()
        self.feet_cmd_world[:] = feet_cmd
        try:
            method(*args)
        finally:
            self.feet_cmd_world[:] = now

    def _submit_plan(self, index: int | None = None, stride_m: float | None = None) -> None:
        self.thread.submit_plan(self.est.feet_world.copy(),
                                self.seq.index if index is None else index, stride_m)

    # -- tick -----------------------------------------------------------------------------------
    def step(self, state: RobotState, t_s: float) -> JointCommand:
        self.thread.join_between()
        if self.t_start is None:
            self.t_start = t_s
        t = t_s - self.t_start
        self._last_quat = state.imu_quat_xyzw
        fk_jac_kernel(state.q, self.g, self._feet_meas, self._Jm)
        if self.seq.phase == Phase.STAND and self.est is None:
            return self._stand(state, t)
        est = self.est
        contact = state.foot_contact
        self.stance.sense(contact, t)
        stance = self.seq.stance_mask()
        self._seat_feet(stance, contact, t)
        odometry = stance & ~self.stance.lost
        if self.seq.reflex_leg is not None:
            odometry[self.seq.reflex_leg] = False     # in the air over the hole, not an anchor
        est.update(self._feet_meas, state.imu_quat_xyzw, odometry, t, state.q)
        self._advance(state, t)
        cmd = self._command(t)
        self.thread.start_between()
        return cmd

    def _seat_feet(self, stance: np.ndarray, contact: np.ndarray, t: float) -> None:
        """Stance feet without ground are lowered (control.stance); the ones that found it again
        are re-anchored there. The leg unloading for its swing is left alone."""
        seq = self.seq
        unloading = seq.phase in (Phase.UNLOAD, Phase.WAIT)
        for j in self.stance.seat(stance, contact, t, seq.leg if unloading else None,
                                  seq.reflex_leg):
            self.est.touchdown(j, self._feet_meas[j])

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
        if (t >= settle0 + p.stand_s + p.settle_s and self.thread.map_ready()
                and self.thread.grid_ready()):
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
        grid = self.thread.foothold_grid()
        ground = grid.height_at(feet[:, 0], feet[:, 1])
        feet[:, 2] = np.nan_to_num(ground, nan=0.0) + self.geo.foot_radius_m
        self.est = DeadReckoning(feet, self.start_yaw, self.geo.foot_radius_m)
        self.est.update(self._feet_meas, state.imu_quat_xyzw, np.ones(N_LEGS, bool), t, state.q)
        self.est.start_rolling()
        self.stance.est = self.est
        pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
        roll = math.atan2(R[2, 1], R[2, 2])
        self.body.start(self.est.pos, pitch, roll)
        self.seq.index = 0
        self.seq._enter(Phase.LOAD, t)     # the first step begins after one load period
        self._submit_plan()

    def _advance(self, state: RobotState, t: float) -> None:
        seq, p = self.seq, self.p
        ph = seq.phase
        contact = bool(state.foot_contact[seq.leg])
        descending = False
        if ph == Phase.LOAD:
            if self._follow_load and seq.reflex_leg is None:
                self.body.follow(t)           # the swing's move runs on through the load ramp
            leg = seq.last_leg
            s = min(1.0, seq.elapsed(t) / seq.unload_s)
            self.load[leg] = max(self.load[leg], s) if seq.steps > 0 else 1.0
            ready = seq.ready_for_step(t)
            # loaded on four feet and held for want of a map: as stable as a finished shift
            self._holding = ready and not self.thread.map_ready()
            # on the wall clock the step waits for its plan here, loaded on four feet, rather
            # than the tick blocking on the planner thread (lockstep plans inline)
            planned = self.thread.planned
            if ready and self._unseated is not None and not self._seated(state, t):
                return            # held on the feet that have ground (or re-placed: _seated)
            if ready and not self._holding and planned:
                self.load[:] = 1.0
                if seq.reflex_leg is not None:
                    self.load[seq.reflex_leg] = 0.0      # no ground under it to carry anything
                self._start_step(t)           # its geometry deferred (_plan_step)
        elif ph == Phase.SHIFT:
            self._hold_shift(t)
            self.body.follow(t)
            if seq.update(t) == Phase.UNLOAD:
                self._defer(self._begin_unload, t)
        elif ph == Phase.UNLOAD:
            self.body.follow(t)
            s = min(1.0, seq.elapsed(t) / seq.unload_s)
            self.load[seq.leg] = min(self.load[seq.leg], 1.0 - s)
            seq.update(t)
        elif ph == Phase.WAIT:
            self.body.follow(t)
            m = self.stance.measured_margin(seq.leg)
            others = [j for j in range(N_LEGS) if j != seq.leg]
            grounded = self.stance.all_grounded(others, t)
            # the leg due to swing, still down, carries its share again while a stance foot has
            # no ground (with the body moving on into the swing, three unloaded corners tip it)
            self.load[seq.leg] = 0.0 if grounded else 1.0
            if not grounded:
                self.contact_wait_ticks += 1
                reflex = self._reflex_leg(others, t)
                if reflex is not None:
                    self._start_reflex(reflex, t)
                    return
            margin_ok = grounded and m >= p.lift_margin_frac * p.stability_margin_m
            new = seq.update(t, margin_ok=margin_ok)
            if new == Phase.SWING:
                self._start_swing(t)
            elif new == Phase.SHIFT:
                self._reshift(t)
            elif new == Phase.STOP:
                if not grounded:
                    # the wait ran out on a stance foot without ground, not on the COM margin
                    bare = [LEG_NAMES[j] for j in others
                            if not self.stance.grounded_for(j, t)]
                    seq.reason = (f"stance foot {', '.join(bare)} found no ground (lowered up to "
                                  f"{100 * p.seat_depth_m:.0f} cm) before lift-off; measured COM "
                                  f"margin {100 * m:.1f} cm")
                self.stop_reason = seq.reason
                self.load[:] = 1.0
                self.done = True
        elif ph in (Phase.SWING, Phase.REACH):
            leg = seq.leg
            self.body.follow(t)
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
            m = self.stance.measured_margin(leg)
            if ph == Phase.SWING and m < p.abort_margin_m and self.swing.phase(t) < 0.7:
                self._abort_swing(t)
                return
            self.margin_now = m
            self.swing_ticks += 1
            self.min_margin_swing = min(self.min_margin_swing, m)
            if m < p.stability_margin_m:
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
        """A stance foot that loses its ground in a COG shift holds the shift (body planner's
        hold_shift)."""
        seq = self.seq
        left = self.body.hold_shift(t, self.stance.lost_support(seq.leg), seq.t_phase)
        if left is not None:
            seq.shift_s = seq.elapsed(t) + left

    def _seated(self, state: RobotState, t: float) -> bool:
        """After a swing that found no ground: the next step waits until the foot has it (the
        stance seat lowers it), and re-places it by a reflex step when it never does; a shift
        onto a foot in the air tips the body toward it."""
        p = self.p
        leg, t0 = self._unseated
        if self.stance.grounded_for(leg, t):
            self._unseated = None
            return True
        if t - t0 >= p.reflex_give_up_s and self.seq.reflex_leg is None:
            self._unseated = None
            self._start_reflex(leg, t)
        return False

    def _reflex_leg(self, others, t: float) -> int | None:
        """A stance leg lowered to the seat's full depth without finding ground, if any."""
        if not self.p.reflex or self.seq.reflex_leg is not None:
            return None
        return self.stance.reflex_leg(others, t)

    def _start_reflex(self, leg: int, t: float) -> None:
        """Re-place a stance foot that lost its ground: the leg due to swing reloads, the map
        around the lost foothold is struck off, and the lost leg steps (planned from where the feet
        are) before the gait order goes on."""
        est = self.est
        self.body.release_hold(t)              # started in a held shift: that shift is over
        # the reflex plan's grid build strikes it off (the planner thread, not the tick)
        self.thread.holes.append((float(est.feet_world[leg, 0]), float(est.feet_world[leg, 1]),
                                  self.p.reflex_hole_m))
        log.info("stance foot %s found no ground at t = %.2f s: reflex step", LEG_NAMES[leg], t)
        self.seq.begin_reflex(leg, t)
        # planned as if it were the leg's turn: with no stride, the hole struck off leaves a
        # hind foot little within reach behind it
        self._submit_plan(index=self.seq.order.index(leg),
                          stride_m=self.p.gait_for(self.p.rough_height_m + 1e-6)[0])

    def _abort_swing(self, t: float) -> None:
        """The body tips toward the swing corner: put the swing foot down where it is, fast,
        onto whatever the map shows under it (the next plan starts from wherever it lands)."""
        p = self.p
        self.aborted_swings += 1
        self.reach_from = self.swing_pos.copy()
        ground = self.thread.grid.height_at(np.array([self.swing_pos[0]]),
                                            np.array([self.swing_pos[1]]))[0]
        above = self.swing_pos[2] - (ground + self.geo.foot_radius_m) if np.isfinite(ground) else 0.0
        self._reach_speed = p.abort_speed_m_s
        self._reach_depth = max(p.reach_depth_m, above + 0.02)
        self.seq.reach_max_s = self._reach_depth / self._reach_speed
        self.seq.abort_swing(t)
        log.info("swing of leg %d abandoned at t = %.2f s: measured COM margin below %.1f cm",
                 self.seq.leg, t, 100 * p.abort_margin_m)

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
        plan = self.thread.take_plan()
        if not plan.ok:
            self.plan_failures += 1
            self._finish(t, f"planner: {plan.reason}")
            return
        self._defer(self._plan_step, t)

    def _plan_step(self, t: float) -> None:
        """The step's geometry: the COG shift to the swing's support triangle and the swing's body
        move after it (body planner's plan_shift; _start_step's, deferred to between ticks on the
        wall clock)."""
        p, seq = self.p, self.seq
        plan = self.thread.plan
        # a reflex step (a stance foot re-placed out of the order) goes at the rough-ground gait
        # at least: the fast smooth-ground gait tipped the body over a foot lost in a hole
        rough = plan.rough_m if seq.reflex_leg is None else max(plan.rough_m, p.rough_height_m + 1e-6)
        self._balance = plan.rough_m > p.rough_height_m      # the load split's (_command)
        self._follow_load = (p.follow_in_load and seq.reflex_leg is None
                             and plan.rough_m <= p.very_rough_height_m)
        # this step's load ramps (the sequencer's unload_s, which times the ramps' phases too)
        seq.unload_s = p.smooth_load_s if rough <= p.rough_height_m else p.load_s
        self.body.set_gait(p.gait_for(rough),
                           p.com_run_on and p.rough_height_m < plan.rough_m <= p.very_rough_height_m,
                           seq.unload_s)
        seq.swing_s = self.body.swing_s
        step = plan.steps[0]
        leg = seq.leg
        if step.leg != leg:
            raise RuntimeError(f"plan for leg {step.leg} while leg {leg} is next")
        shift_s = self.body.plan_shift(t, self.est.feet_world, leg, step.target, plan,
                                       self.thread.grid)
        if shift_s is None:
            self._finish(t, f"support triangle of leg {leg}'s swing cannot hold the margin")
            return
        seq.begin_step(t, shift_s)

    def _reshift(self, t: float) -> None:
        """The measured COM fell short: move the COG to the safest point of the triangle."""
        self.seq.shift_s = self.body.reshift(t, self.stance.measured_com()[:2])

    def _begin_unload(self, t: float) -> None:
        """The shift is done: the body goes on into the swing's move."""
        self.body.begin_unload(t, self.seq.leg, self.thread.plan, self.thread.grid,
                               self.est.feet_world)

    def _start_swing(self, t: float) -> None:
        p, seq, est = self.p, self.seq, self.est
        leg = seq.leg
        plan = self.thread.plan
        step = plan.steps[0]
        start = est.feet_world[leg].copy()
        if seq.reflex_leg is not None:
            start = self.feet_cmd_world[leg].copy()     # lowered into the hole, not the foothold
            self.stance.seat_dz[leg] = 0.0
        target = step.target.copy()
        target[2] -= p.press_m
        top = self.thread.grid.max_height_along(start[:2], target[:2], 0.02)
        apex = apex_height(top, start[2], target[2], p.step_height_m, self.geo.foot_radius_m)
        self.swing = SwingPath(start, target, apex, t, self.body.swing_s)
        self.swing_pos, self.swing_vel = start, np.zeros(3)
        self.body.begin_swing(t, leg, plan, self.thread.grid, est.feet_world)

    def _touchdown(self, leg: int, t: float) -> None:
        self.est.touchdown(leg, self._feet_meas[leg])
        self.load[leg] = 0.0
        if not self.p.continuous_com:
            self.body.halt(t)
        self._submit_plan()

    def _finish(self, t: float, reason: str) -> None:
        self.body.stand_on(self.est.feet_world, t)
        self.stop_reason = reason
        self.seq.stop(t, reason)
        self.load[:] = 1.0

    # -- command ----------------------------------------------------------------------------------
    def _command(self, t: float) -> JointCommand:
        seq, est, body = self.seq, self.est, self.body
        if seq.phase == Phase.STOP:
            body.follow(t)
            if body.arrived(t):
                self.done = True
        feet_w = self.feet_cmd_world
        feet_w[:] = est.feet_world
        feet_w[:, 2] -= self.stance.seat_dz
        vel_w = np.zeros((N_LEGS, 3))
        if seq.swinging:
            feet_w[seq.leg] = self.swing_pos
            vel_w[seq.leg] = self.swing_vel
        bx = body.body_vec
        R = rotation(bx[3], bx[4], bx[5])
        feet_b = (feet_w - bx[:3]) @ R
        vel_b = (vel_w - body.body_rate[:3]) @ R
        # weight split over the loaded feet at the desired COM, moved by the measured COM's
        # error (body.balance_point) on rough ground: the feet push a sagging body back toward
        # the plan. Not while a stance foot has lost its ground (the body sags toward the foot
        # that gave way, and the split would load that corner more), nor in a reflex step; on
        # smooth ground the body did not sag, and flat ground's hole test fell with it
        loads = self._loads
        loads[:] = self.load
        if seq.swinging:
            loads[seq.leg] = 0.0
        com = bx[:3] + R @ (self._com_k * feet_b.sum(axis=0))
        cx, cy = com[0], com[1]
        k = self.p.balance_gain
        if k != 0.0 and self._balance and seq.reflex_leg is None and not self.stance.lost.any():
            cx, cy = balance_point(com, self.stance.measured_com(), k)
        load_split_kernel(cx, cy, feet_w, loads, self.mass_kg * GRAVITY, self._fz)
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

    # -- what the runtime sees (onboard perception, the walking service, telemetry, monitors) ----
    # The crawl's whole interface outside control/: the controller protocol (step, done), warm,
    # close, report; the properties and methods below; and the attributes stop_reason,
    # reached_goal, geo (leg geometry), map_source and planner (benches wrap its plan). The rest,
    # collaborators included, is the crawl's own.
    @property
    def phase(self) -> str:
        """The gait phase's name (control.gait.Phase values: "stand", "load", ..., "stop")."""
        return self.seq.phase.value

    @property
    def stable(self) -> bool:
        """Body still on four feet: a COG shift finished, standing before the walk, or loaded
        and held for want of a map (after a perception worker failure)."""
        if self.est is None:
            return self._standing_still
        return self.seq.stable or (self._holding and self.seq.phase == Phase.LOAD)

    @property
    def walking(self) -> bool:
        """Risen and walking: the pose estimate runs (before it, pose_estimate is the start pose)."""
        return self.est is not None

    @property
    def steps(self) -> int:
        """Completed steps."""
        return self.seq.steps

    @property
    def swing_leg(self) -> int | None:
        """The leg in the air (swing or reach), or None."""
        return self.seq.leg if self.seq.swinging else None

    @property
    def swing_target(self) -> np.ndarray | None:
        """The foothold (world) of the leg in the air, a copy; None on four feet."""
        if self.swing is None or not self.seq.swinging:
            return None
        return self.swing.target.copy()

    @property
    def stability_margin_m(self) -> float:
        return self.p.stability_margin_m

    def stance_mask(self) -> np.ndarray:
        """(4,) bool: the legs on the ground by the gait (not the one in the air)."""
        return self.seq.stance_mask()

    def feet_estimate(self) -> np.ndarray | None:
        """(4, 3) the feet (world) by the estimate, a copy; None before the walk."""
        return None if self.est is None else self.est.feet_world.copy()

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

    def standing_feet(self, pose: np.ndarray) -> np.ndarray:
        """(4, 3) world: where the feet stand when risen, with the body at pose (4×4)."""
        return self.stand_feet @ pose[:3, :3].T + pose[:3, 3]

    def correct_pose(self, shift_m: np.ndarray, yaw_rad: float, t_s: float) -> bool:
        """Apply a map-registration correction (world shift, yaw) to the estimate; False (and
        nothing done) before the walk."""
        if self.est is None:
            return False
        self.est.correct(shift_m, yaw_rad, t_s)
        return True

    def calibrate_odometry(self, scale: float, yaw_rate_rad_per_s: float) -> bool:
        """Set the leg odometry's calibration (from perception); False before the walk."""
        if self.est is None:
            return False
        self.est.set_calibration(scale, yaw_rate_rad_per_s)
        return True

    def report(self) -> dict:
        self.thread.join_between()    # the last tick's step work, if the loop ended on one
        thread, body, stance = self.thread, self.body, self.stance
        pt = np.array(thread.plan_times_s) if thread.plan_times_s else np.array([np.nan])
        return {
            "steps": self.seq.steps,
            "stop_reason": self.stop_reason,
            "reached_goal_estimate": self.reached_goal,
            "estimated_x_m": float(self.est.pos[0]) if self.est is not None else 0.0,
            "min_margin_planned_m": float(body.min_margin_planned),
            "min_margin_swing_measured_m": float(self.min_margin_swing),
            "swing_ticks": self.swing_ticks,
            "swing_ticks_below_margin": self.swing_ticks_below,
            "swing_collisions": self.swing_collisions,
            "early_touchdowns": self.seq.early_touchdowns,
            "late_touchdowns": self.seq.late_touchdowns,
            "missed_touchdowns": self.seq.missed_touchdowns,
            "lift_off_timeouts": self.seq.wait_timeouts,
            "reshifts": self.seq.reshifts_total,
            "margin_buffer_waived": body.buffer_waived,
            "aborted_swings": self.aborted_swings,
            "contact_wait_ticks": self.contact_wait_ticks,
            "lost_stance_feet": stance.lost_feet,
            "reflex_steps": self.seq.reflex_steps,
            "shifts_held": body.shifts_held,
            "shift_held_s": body.shift_held_s,
            "odometry_reanchors": self.est.reanchors if self.est is not None else 0,
            "clamped_values": self.clamped,
            "unreachable_ticks": self.unreachable_ticks,
            "plan_p50_s": float(np.nanmedian(pt)),
            "plan_max_s": float(np.nanmax(pt)),
            "plans": len(thread.plan_times_s),
            "between_ticks_jobs": thread.between_jobs,
            "run_on_moves": body.run_on_moves,
            "phase_time_s": {k: round(v, 4) for k, v in self.seq.phase_time_s.items()},
            "load_extra_s": round(self.seq.load_extra_s, 4),
        }
