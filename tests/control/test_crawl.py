"""A short crawl on flat ground in lockstep simulation (the whole controller under the real loop)."""
import numpy as np

from runtime import config
from runtime.commands.run import run_crossing


def test_short_flat_crawl_in_lockstep_advances_without_falling():
    cfg = config.override(config.load(), perception__mode="oracle", sim__terrain="flat",
                          planner__goal_x_m=0.22)
    moved = []              # per LOAD tick after a swing: the commanded body moved since the last

    def hook(t_s, crawl, onboard):
        x = float(crawl.body.body_vec[0])
        if crawl.phase == "load" and crawl.steps > 0 and moved and moved[-1][0] == "load":
            moved.append(("load", x != moved[-1][1], x))
        else:
            moved.append((crawl.phase, False, x))
    s = run_crossing(cfg, duration_s=16.0, hook=hook)
    c = s["crossing"]
    assert c["success"], c["reason"]
    assert c["distance_m"] >= 0.20
    # smooth ground's 0.02 s load ramps, a tick over each (the first step's is load_s)
    steps = c["steps"]
    assert c["controller"]["phase_time_s"]["load"] <= 0.035 + steps * 0.0225
    # the swing's body move goes on through the load ramp after its touch-down
    load_ticks = [m for m in moved if m[0] == "load"]
    assert sum(m[1] for m in load_ticks) >= 0.5 * len(load_ticks) > 10
    assert c["max_tilt_deg"] < 10
    # the 2 cm margin on every single-swing tick (true pose), the stance feet balancing the
    # weight beyond the measured COM (CrawlParams.balance_gain)
    assert c["min_stability_margin_m"] >= 0.02
    assert c["swing_ticks_below_margin_frac"] == 0.0
    # the smooth-ground gait's 2 m/s² shifts slide a loaded ball up to about 14 mm (1.5 m/s²: 4)
    assert c["slip_per_stance_max_m"] < 0.016
    assert s["safety"]["mode"] == "run"
    assert s["loop"]["missed"] == 0


def test_a_triangle_too_small_for_the_buffer_steps_with_the_bare_margin():
    import dataclasses
    cfg = config.override(config.load(), perception__mode="oracle", sim__terrain="flat",
                          planner__goal_x_m=0.22)
    seen = []

    def hook(t_s, crawl, onboard):
        if not seen:
            # no support triangle of the crawl holds 2 cm + 5 cm: every swing waives the buffer
            crawl.p = dataclasses.replace(crawl.p, margin_buffer_m=0.05)
            seen.append(crawl)
    s = run_crossing(cfg, duration_s=16.0, hook=hook)
    c = s["crossing"]
    assert c["success"], c["reason"]
    assert c["distance_m"] >= 0.20
    assert c["controller"]["margin_buffer_waived"] == c["steps"] > 4
    assert c["min_stability_margin_m"] > 0.012      # the bare 2 cm, less tracking error


def test_on_rough_ground_the_body_runs_on_after_a_fast_shift_and_keeps_the_margin():
    # flat ground walked in the rough-ground gait (every step's terrain counts as rough): the
    # diagonal shifts arrive at a rate and the swing's move runs on into the next overlap
    # instead of turning back; the true COM keeps the 2 cm margin on every single-swing tick
    import dataclasses
    cfg = config.override(config.load(), perception__mode="oracle", sim__terrain="flat",
                          planner__goal_x_m=0.3)
    seen = []

    def hook(t_s, crawl, onboard):
        if not seen:
            crawl.p = dataclasses.replace(crawl.p, rough_height_m=-1.0)
            seen.append(crawl)
    s = run_crossing(cfg, duration_s=20.0, hook=hook)
    c = s["crossing"]
    assert c["success"], c["reason"]
    assert c["controller"]["run_on_moves"] >= 2
    assert c["swing_ticks_below_margin_frac"] == 0.0
    assert c["min_stability_margin_m"] >= 0.02
    assert c["controller"]["lift_off_timeouts"] == 0
