"""A short crawl on flat ground in lockstep simulation (the whole controller under the real loop)."""
import numpy as np

from runtime import config
from runtime.commands.run import run_crossing


def test_short_flat_crawl_in_lockstep_advances_without_falling():
    cfg = config.override(config.load(), perception__mode="oracle", sim__terrain="flat",
                          planner__goal_x_m=0.22)
    s = run_crossing(cfg, duration_s=16.0)
    c = s["crossing"]
    assert c["success"], c["reason"]
    assert c["distance_m"] >= 0.20
    assert c["max_tilt_deg"] < 10
    assert c["min_stability_margin_m"] > 0.015
    assert c["slip_per_stance_max_m"] < 0.01
    assert s["safety"]["mode"] == "run"
    assert s["loop"]["missed"] == 0
