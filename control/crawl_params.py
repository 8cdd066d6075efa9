"""The crawl's parameters: those set from the configuration ([gait], [planner], [control]; named
as their keys are), and the crawl's own constants."""
from __future__ import annotations

from dataclasses import dataclass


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
    step_height_m: float           # swing clearance over the highest ground along the way
    lift_wait_s: float             # lift-off waits at most this long for the measured margin
    lift_margin_frac: float        # lift-off needs this fraction of the margin, measured
    reach_depth_m: float
    max_roll_rad: float
    goal_x_m: float
    stability_margin_m: float      # the COM's least distance inside the support triangle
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
    # on smooth ground the load ramps are this long (rough ground keeps load_s: with 0.02 s there
    # an onboard 6 cm crossing fell after its perception worker's restart)
    smooth_load_s: float = 0.02
    # the swing's body move (planned through the unload, the swing and the load after it) is
    # followed in that load too, instead of the commanded body standing still at the touch-down
    follow_in_load: bool = True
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
    # stepping about without getting anywhere is a stop too, with its reason
    progress_steps: int = 16
    progress_m: float = 0.01
    press_m: float = 0.003           # touch-down target a little into the ground, to load the foot
    # the stance feet's vertical forces balance the weight at the planned COM moved this many
    # times the measured COM's error (body.balance_point; 0: at the planned COM). At the planned
    # COM a body sagging toward an edge of its three feet rolled on through the swing (3° and a
    # centimetre in 0.3 s, the true margin under 2 cm); 2 pushes it back toward the plan
    balance_gain: float = 2.0
    max_pitch_rad: float = 0.35
    margin_buffer_m: float = 0.008   # planned COG margin beyond stability_margin_m, for tracking error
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

    def gait_for(self, rough_m: float) -> tuple[float, float, float, float]:
        """(stride, swing duration, body acceleration, shortest shift) for terrain whose height
        span under and ahead of the feet is rough_m."""
        if rough_m > self.very_rough_height_m:
            return (self.very_rough_stride_m, self.very_rough_swing_s,
                    self.very_rough_body_accel_m_s2, self.rough_shift_s)
        if rough_m > self.rough_height_m:
            return self.rough_stride_m, self.rough_swing_s, self.rough_body_accel_m_s2, self.rough_shift_s
        return self.stride_m, self.swing_s, self.body_accel_m_s2, self.shift_s
