"""A short walk on the wall clock (the robot's own mode): every step's geometry runs between
ticks, and no tick's own CPU time (thread time) comes near what the step start used to cost.

The controller's CPU per tick is ~0.2 ms (p50) and at most ~1.2 ms on a quiet machine with a
step's geometry between ticks, against 4-8 ms when it ran in the tick that begins the step.
Thread time is not free of load on this 2-core machine (two hardware threads share a core's
caches: at load 8-10 the same tick measured up to 3 ms), so the limits here are two periods for
the controller and three for the whole tick (the simulator's read, the evaluation hook); the
one-period figure on a quiet machine is `rockstep bench loop-perception`'s."""
import gc

from runtime import config
from runtime.commands.run import run_crossing


def test_a_wall_clock_walk_runs_step_geometry_between_ticks_and_no_long_tick():
    cfg = config.override(config.load(None), loop__clock="wall", perception__mode="oracle",
                          sim__terrain="rocks", sim__terrain_height_m=0.06, sim__terrain_seed=0,
                          planner__goal_x_m=0.12, control__stand_s=1.0, service__loop_cpu=-1,
                          service__worker_cpu=-1, service__rt_priority=0)
    seen = {"gc_on": 0, "ticks": 0}

    def hook(t_s, crawl, onboard):
        seen["ticks"] += 1
        seen["gc_on"] += gc.isenabled()
    was = gc.isenabled()
    s = run_crossing(cfg, duration_s=14.0, hook=hook)
    lp, c = s["loop"], s["crossing"]
    period = lp["period_s"]
    assert c["steps"] >= 2, c["reason"]      # (a starved loop skips ticks: fewer at high load)
    rep = c["controller"]
    # every step's geometry and every unload's swing move ran between ticks
    assert rep["between_ticks_jobs"] >= 2 * rep["steps"] - 1
    assert lp["controller_cpu_max_s"] < 2 * period, lp["controller_cpu_max_s"]
    assert lp["tick_cpu_max_s"] < 3 * period, lp["over_period"]
    assert 0 < lp["tick_cpu_p50_s"] < lp["tick_cpu_p99_s"] <= lp["tick_cpu_max_s"]
    # the garbage collector never ran automatically while the loop did, and is back on after it
    assert seen["ticks"] > 0 and seen["gc_on"] == 0
    assert gc.isenabled() == was
