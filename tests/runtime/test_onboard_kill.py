"""The perception worker killed mid-walk on the wall clock: the robot holds on four feet, the
worker restarts while the loop keeps ticking, and walking resumes on the fresh map.

Asserts on the order of events, not on their timing: the machine may be loaded."""
import os
import signal

import numpy as np

from runtime import config
from runtime.commands.run import run_crossing


def wall_cfg(**over):
    # a shared test machine: no pinning, no SCHED_FIFO; a short flat course; the ideal-depth
    # camera (the restart is what this tests, and SGBM on the wall clock would load it more)
    return config.override(config.load(None), loop__clock="wall", perception__mode="onboard",
                           sim__terrain="flat", planner__goal_x_m=0.3, fill__library_terrains=3,
                           control__stand_s=1.0, service__loop_cpu=-1, service__worker_cpu=-1,
                           service__rt_priority=0, camera__stereo="ideal", **over)


class KillAtStep:
    """Run hook: SIGKILL the worker in the first swing after `at_step` steps; then watch."""

    def __init__(self, at_step: int):
        self.at_step = at_step
        self.ev = {}
        self.held_phases = set()      # crawl phases while held for want of a map
        self.held_swinging = 0
        self.held_ticks = 0
        self.down_ticks = 0

    def __call__(self, t_s, crawl, onboard):
        ev = self.ev
        if "kill_t" not in ev:
            if crawl.steps >= self.at_step and crawl.phase == "swing":
                ev.update(kill_t=t_s, steps_at_kill=crawl.steps, pid=onboard.worker.pid)
                os.kill(onboard.worker.pid, signal.SIGKILL)
            return
        if "ready_t" in ev:
            return
        self.down_ticks += 1
        if onboard.failures and "noticed_t" not in ev:
            ev["noticed_t"] = t_s
        if onboard.maps.ready and onboard.worker.restarts >= 1:
            ev.update(ready_t=t_s, steps_at_ready=crawl.steps, x_at_ready=float(crawl.pose_estimate()[0, 3]),
                      new_pid=onboard.worker.pid)
            return
        if "hold_t" not in ev and crawl.phase == "load" and crawl.stable:
            ev.update(hold_t=t_s, steps_at_hold=crawl.steps)
        if "hold_t" in ev:
            self.held_ticks += 1
            self.held_phases.add(crawl.phase)
            self.held_swinging += int(crawl.swing_leg is not None)
            ev["steps_while_held"] = crawl.steps


def test_worker_killed_on_the_wall_clock_robot_holds_then_walks_on():
    kill = KillAtStep(at_step=3)
    s = run_crossing(wall_cfg(), hook=kill)
    ev, p, c = kill.ev, s["perception"], s["crossing"]
    assert "kill_t" in ev, f"never reached step {kill.at_step}: {c['reason']}"
    assert p["worker_failures"] == 1 and p["worker_restarts"] == 1
    assert "ready_t" in ev and ev["ready_t"] > ev["noticed_t"] >= ev["kill_t"], ev
    assert ev["new_pid"] != ev["pid"]
    # down: the swing in progress was finished, then the robot held loaded on four feet and
    # made no step until the fresh map came
    assert ev["steps_at_hold"] == ev["steps_at_kill"] + 1, ev
    assert ev["steps_at_ready"] == ev["steps_at_hold"], ev
    assert "hold_t" in ev, "the worker was back before the step in progress ended"
    assert kill.held_phases == {"load"} and kill.held_swinging == 0, kill.held_phases
    assert ev["steps_while_held"] == ev["steps_at_hold"]
    assert kill.held_ticks > 50             # restarting a worker takes a while: the loop ticked on
    # no fall at any time, and the walk went on after the restart
    assert s["safety"]["mode"] == "run" and c["max_tilt_deg"] < 10.0, (s["safety"], c["reason"])
    assert c["steps"] >= ev["steps_at_ready"] + 3, c
    est_x = s["paths"]["estimated"][-1][0]
    assert est_x > ev["x_at_ready"] + 0.05, (est_x, ev["x_at_ready"])
    assert p["frames"] > 3 and np.isfinite(p["latency_p50_s"])
