"""The crawl's body planner: where the body goes and how it gets there (the commanded body pose).

A step's COG shift is the least one that puts the COM inside the coming swing's support triangle
with the margin; the swing's own body move (through the unload, the swing and the load after it)
carries the COM on toward the next swing's triangle, and the shift may end at the rate that move
begins with, so the COM path runs on from move to move. Body height, pitch and roll follow the
ground under the feet and keep the trunk and the legs off the rocks (the map).
"""
from __future__ import annotations

import math

import numpy as np

from control import body as bodymod
from control import candidates as kern
from control.body import BodyMove, cog_target, incentre, inset_triangle, rotation, support_margin
from control.crawl_params import CrawlParams
from control.footholds import FootholdGrid
from control.kinematics import com_body
from control.planner import FootstepPlanner, Plan
from firmware_iface.messages import N_LEGS


class BodyPlanner:
    """The body's moves. `body_vec` (x, y, z, pitch, yaw, roll) and `body_rate` are the commanded
    pose and rate; `feet_cmd_world` is the crawl's commanded-feet buffer (world, (4, 3)), which
    the COM offset reads."""

    def __init__(self, params: CrawlParams, geo, planner: FootstepPlanner, start_yaw: float,
                 feet_cmd_world: np.ndarray, com_gain: float):
        self.p = params
        self.geo = geo
        self.planner = planner             # its leg-clearance height (clear_legs_z)
        self.start_yaw = start_yaw
        self.feet_cmd_world = feet_cmd_world
        self._com_gain = com_gain
        self._com_gain_leg = com_gain / N_LEGS
        self.move: BodyMove | None = None
        self.body_vec = np.zeros(6)          # desired x, y, z, pitch, yaw, roll
        self.body_rate = np.zeros(6)
        self._stride, self._swing_s, self._accel, self._shift_s = (
            params.stride_m, params.swing_s, params.body_accel_m_s2, params.shift_s)
        self._run_on = False
        self._load_s = params.load_s
        self._swing_move: BodyMove | None = None   # the coming swing's body move, from the shift's goal
        self._brake: BodyMove | None = None        # the last brake follow started
        self._step_after: np.ndarray | None = None  # the feet after the step's swing
        self._step_tri: np.ndarray | None = None    # the swing's support triangle
        self._step_target_com: np.ndarray | None = None
        self._shift_held: tuple | None = None  # (goal, t): a shift stopped for a lost foot
        self._held_shift_t = -math.inf          # start of the last shift that was held
        # report
        self.min_margin_planned = math.inf
        self.buffer_waived = 0               # swings planned with the bare margin (no buffer)
        self.run_on_moves = 0
        self.shifts_held = 0           # COG shifts stopped for a stance foot without ground
        self.shift_held_s = 0.0        # ... and how long they were held, all told

    @property
    def swing_s(self) -> float:
        """The swing duration of the gait the step is planned at."""
        return self._swing_s

    def start(self, pos: np.ndarray, pitch: float, roll: float) -> None:
        """The walk begins with the body at rest at this pose (world position, the start yaw)."""
        self.body_vec = np.array([*pos, pitch, self.start_yaw, roll])
        self.body_rate = np.zeros(6)

    def set_gait(self, gait: tuple[float, float, float, float], run_on: bool,
                 load_s: float | None = None) -> None:
        """The step's gait (CrawlParams.gait_for), whether its swing move may run on, and its
        load ramps' duration (default load_s)."""
        self._stride, self._swing_s, self._accel, self._shift_s = gait
        self._run_on = run_on
        self._load_s = self.p.load_s if load_s is None else load_s

    def halt(self, t: float) -> None:
        """Stop where the body is (a moment's move to its own pose)."""
        self.move = BodyMove(self.body_vec, self.body_vec, t, 1e-3)
        self.body_rate = np.zeros(6)

    def stand_on(self, feet: np.ndarray, t: float) -> None:
        """Move, in a second, to stand centred over these feet (world): the crawl's last move."""
        z, pitch, roll = self._pose_for(feet)
        c = feet[:, :2].mean(axis=0)
        goal = np.array([c[0], c[1], z, pitch, self.start_yaw, roll])
        self.move = BodyMove(self.body_vec, goal, t, 1.0)

    def arrived(self, t: float) -> bool:
        """The present move is over."""
        return self.move is not None and self.move.finished(t)

    def plan_shift(self, t: float, feet: np.ndarray, leg: int, step_target: np.ndarray,
                   plan: Plan, grid: FootholdGrid) -> float | None:
        """The step's geometry: the COG shift (from t) to leg's swing support triangle, the feet
        (world) where they stand, and the swing's body move after it. Its duration (0: the body
        is there, no shift), or None when that triangle cannot hold the margin."""
        p = self.p
        stance = [j for j in range(N_LEGS) if j != leg]
        tri = feet[stance, :2]
        after = feet.copy()
        after[leg] = step_target
        # The least shift that makes the swing safe: the COG only moves as far as it must.
        com_off = self._com_offset()
        com_now = self.body_vec[:2] + com_off
        target_com = cog_target(tri, com_now, p.stability_margin_m + p.margin_buffer_m)
        if target_com is None:
            # a foot that touched down off its target can leave a triangle too small for the
            # tracking buffer: the margin itself is what the swing needs (counted)
            target_com = cog_target(tri, com_now, p.stability_margin_m)
            self.buffer_waived += target_com is not None
        if target_com is None:
            return None
        z_now, pitch_now, roll_now = self._pose_for(feet)
        z_after, pitch_after, roll_after = self._pose_for(after)
        goal_xy = self._body_for_com(target_com, com_now)
        pitch_goal = 0.5 * (pitch_now + pitch_after)
        roll_goal = 0.5 * (roll_now + roll_after)
        z_reach = min(bodymod.reach_max_z(feet, pitch_goal, self.geo.foot_radius_m, roll_goal),
                      bodymod.reach_max_z(after, pitch_goal, self.geo.foot_radius_m, roll_goal))
        z_goal = max(0.5 * (z_now + z_after),
                     min(self._belly_z(grid, goal_xy, pitch_goal, roll_goal), z_reach))
        z_goal = self.planner.clear_legs_z(grid, feet, goal_xy, pitch_goal, z_goal, z_reach,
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
            return 0.0
        d = goal - self.body_vec
        n = math.hypot(d[0], d[1])
        arrive = None
        if n > p.com_rate_min_shift_m:
            arrive = np.zeros(6)
            arrive[:2] = d[:2] / n
        options = self._swing_body_move(goal, leg, step_target, plan, grid, feet,
                                       arrive_dir=arrive)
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
        return dur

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

    def reshift(self, t: float, com_meas: np.ndarray) -> float:
        """The measured COM (world xy, com_meas) fell short: move the COG to the safest point of
        the triangle; the shift's duration."""
        p = self.p
        tri = self._step_tri
        inner = inset_triangle(tri, p.stability_margin_m + p.margin_buffer_m)
        target_com = incentre(tri) if inner is None else incentre(inner)
        # aim by the measured shortfall too: the body sits where it sits, not where it was sent
        com_des = self.body_vec[:2] + self._com_offset()
        aim = target_com + (com_des - com_meas)
        goal = self.body_vec.copy()
        goal[:2] = self._body_for_com(aim, com_des)
        v_now = self.body_rate.copy() if p.continuous_com else None
        dur = bodymod.moving_duration(self.body_vec, goal, v_now, None, self._shift_s,
                                      p.body_speed_m_s, p.climb_speed_m_s, self._accel,
                                      self.geo.hips[:, :2])
        self.move = BodyMove(self.body_vec, goal, t, dur, v_now)
        self._swing_move = None            # planned again from where this shift ends
        return dur

    def begin_unload(self, t: float, leg: int, plan: Plan, grid: FootholdGrid,
                     feet: np.ndarray) -> None:
        """The shift is done: the body goes on into the swing's move (the unload, any wait for
        the measured margin and the swing itself all run on it); leg is the one to swing, by the
        plan's first step, from these feet (world)."""
        if not self.p.continuous_com:
            return                     # the body waits, still, for the lift-off (begin_swing)
        m = self._swing_move
        prev = self.move
        # the shift ended this tick at the rate the planned move begins with (follow has
        # just started its brake, from the shift's end): the planned move takes over from it
        braking = (m is not None and prev is self._brake and t - prev.t0 <= 0.004
                   and np.array_equal(prev.start, m.start))
        if m is not None and (braking or (np.array_equal(self.body_vec, m.start) and prev.finished(t))):
            # on from the shift's exact end (the tick after it), at the rate it ended with
            t_end = prev.t0 if braking else prev.t0 + prev.duration
            t0 = t_end if t - t_end <= 0.004 else t
        else:
            m = self._swing_body_move(self.body_vec, leg, plan.steps[0].target, plan, grid, feet,
                                      v_start=self.body_rate.copy())[0]
            t0 = t
        self.move = BodyMove(m.start, m.end, t0, m.duration,
                             None if m.m0 is None else m.m0 / m.duration,
                             None if m.m1 is None else m.m1 / m.duration)
        self._swing_move = None

    def hold_shift(self, t: float, lost_support: bool, shift_t0: float) -> float | None:
        """A stance foot that loses its ground in a COG shift (slid off a rim; `lost_support`)
        stops the shift where the body is, until the seat has lowered it onto ground (or as long
        as that may take); then the shift goes on to its goal. Carried on, the COM leans on the
        corner that has gone. Once a shift (begun at shift_t0): a foot that never finds ground
        is for the reflex step. The time the shift still needs from t, or None: not held."""
        p = self.p
        if self._shift_held is None:
            if not lost_support or self._held_shift_t == shift_t0:
                return None
            self._held_shift_t = shift_t0
            self._shift_held = (self.move.end.copy(), t)
            self.halt(t)
            self.shifts_held += 1
        goal, t0 = self._shift_held
        if lost_support and t - t0 < p.seat_search_s:
            return 0.1                                  # the shift does not end while held
        dur = bodymod.shift_duration(self.body_vec, goal, self._shift_s, p.body_speed_m_s,
                                     p.climb_speed_m_s, self._accel, self.geo.hips[:, :2])
        self.move = BodyMove(self.body_vec, goal, t, dur)
        self._shift_held = None
        self.shift_held_s += t - t0
        return dur

    @property
    def shift_held(self) -> bool:
        return self._shift_held is not None

    def release_hold(self, t: float) -> None:
        """A held shift is over (a reflex step begins from it)."""
        if self._shift_held is not None:
            self.shift_held_s += t - self._shift_held[1]
            self._shift_held = None

    def begin_swing(self, t: float, leg: int, plan: Plan, grid: FootholdGrid,
                    feet: np.ndarray) -> None:
        """Lift-off. With a continuous COM path the body is already on the swing's move;
        otherwise it starts that move now, from rest."""
        if self.p.continuous_com:
            return
        m = self._swing_move
        if m is None or not np.array_equal(self.body_vec, m.start):
            m = self._swing_body_move(self.body_vec, leg, plan.steps[0].target, plan, grid, feet)[0]
        self.move = BodyMove(self.body_vec, m.end, t, m.duration)
        self._swing_move = None

    def follow(self, t: float) -> None:
        """The commanded body pose and rate at t, along the present move."""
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

    def _swing_body_move(self, b0: np.ndarray, leg: int, step_target: np.ndarray, plan: Plan,
                         grid: FootholdGrid, feet: np.ndarray, v_start=None,
                         arrive_dir=None) -> list[BodyMove]:
        """The body's move for the coming unload and swing, from pose b0 (the shift's goal).

        During the swing the body moves, inside the same support triangle, toward the next
        swing's support triangle (from the plan's next step), so the next shift is short; as far
        as the acceleration limit allows (the segment stays in the triangle). Options: the
        move beginning at v_start (given), or at rest and at 1.5, 1 or 0.5 of the segment's
        mean rate along it (for the shift before it to end at; the first is the one from rest)."""
        p = self.p
        start = feet[leg]
        target = np.asarray(step_target, float).copy()
        target[2] -= p.press_m
        tri = self._step_tri
        nxt = self._next_support(plan)
        if nxt is not None:
            inner_next = inset_triangle(nxt, p.stability_margin_m + p.margin_buffer_m)
            aim = incentre(nxt) if inner_next is None else incentre(inner_next)
        else:
            aim = self._step_after[:, :2].mean(axis=0)
        end_com = cog_target(tri, aim, p.stability_margin_m + p.margin_buffer_m)
        if end_com is None:           # a triangle planned with the bare margin (see plan_shift)
            end_com = cog_target(tri, aim, p.stability_margin_m)
        if end_com is None:
            end_com = np.asarray(self._step_target_com, float)
        com_now = b0[:2] + self._com_offset(b0)
        com_end_feet = com_now + self._com_gain_leg * (target[:2] - start[:2])
        both = None
        if p.continuous_com and nxt is not None:
            # where this swing's and the next one's triangles overlap (both with the margin), the
            # nearest point of the overlap: the next swing then needs no shift at all
            inner, inner_next = (inset_triangle(tri, p.stability_margin_m + p.margin_buffer_m),
                                 inset_triangle(nxt, p.stability_margin_m + p.margin_buffer_m))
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
        z_after = max(z_after, min(self._belly_z(grid, end_xy, pitch_after, roll_after), z_reach))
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
        T = self._swing_s + 2 * self._load_s
        u = None
        if nxt is not None:
            nxt_com = cog_target(nxt, end_com, p.stability_margin_m + p.margin_buffer_m)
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
        floor = p.stability_margin_m + 0.5 * p.margin_buffer_m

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

    def _belly_z(self, grid: FootholdGrid, body_xy, pitch: float, roll: float = 0.0) -> float:
        """Lowest body height at body_xy that keeps the trunk off the rocks (the map):
        bodymod.belly_min_z, in the planner's kernel (a step's first tick calls this)."""
        g = grid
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

    def _next_support(self, plan: Plan | None) -> np.ndarray | None:
        """Support triangle (3, 2) of the swing after this one, from the plan's next step."""
        if plan is None or len(plan.steps) < 2:
            return None
        after = self._step_after.copy()
        nxt = plan.steps[1]
        return after[[j for j in range(N_LEGS) if j != nxt.leg], :2]
