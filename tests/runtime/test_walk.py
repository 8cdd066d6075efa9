"""The walking service's stop: the crawl finishes its step behind a closed map gate, then the
robot sits down from the footprint it stands on."""
import numpy as np
import pytest

from control.kinematics import LITTLEDOG, forward
from control.standup import REST_Q
from firmware_iface.messages import JointCommand, RobotState
from runtime import app, config
from runtime.walk import GatedMapSource, WalkThenSit


class Map:
    ready = True

    def latest(self):
        return "snapshot"


class FakeCrawl:
    """Scripted phases; it walks only while its map source is ready (as the crawl does)."""

    def __init__(self, gate, phases):
        self.geo = LITTLEDOG
        self.map_source = gate
        self.phases = list(phases)
        self.walking = True
        self.steps = 0
        self.stop_reason, self.reached_goal = "", False
        self.q = REST_Q.copy()
        self.q[1::3] = [0.9, 0.9, -0.9, -0.9]       # a standing-ish pose
        self.q[2::3] = [-1.6, -1.6, 1.6, 1.6]
        self.phase, self.stable = "load", False
        self.steps_after_gate = 0

    def pose_estimate(self):
        return np.eye(4)

    def step(self, state, t_s):
        ph, stable, step = self.phases.pop(0) if self.phases else (self.phase, self.stable, False)
        if step:
            self.steps += 1
            if not self.map_source.ready:
                self.steps_after_gate += 1
        self.phase, self.stable = ph, stable
        return JointCommand(q=self.q.copy(), qd=np.zeros(12), kp=np.ones(12), kd=np.ones(12),
                            tau_ff=np.zeros(12))


def make(phases):
    gate = GatedMapSource(Map())
    crawl = FakeCrawl(gate, phases)
    cfg = config.override(config.load(None), control__sit_s=0.2)
    return WalkThenSit(crawl, gate, app.build_standup(cfg, hold_s=0.0)), crawl, gate


def state(t):
    return RobotState(t_s=t, q=REST_Q.copy(), foot_contact=np.ones(4, bool))


def test_stop_mid_swing_finishes_the_step_settles_then_sits_keeping_the_footprint():
    # swing (step 3 touches down at the end of it), load ramp, then held for want of a map
    phases = [("swing", False, False)] * 3 + [("reach", False, False), ("load", False, True)] + \
        [("load", False, False)] * 3 + [("load", True, False)]
    w, crawl, gate = make([("swing", False, False)] + phases)
    t = 0.0
    w.step(state(t), t)
    assert w.phase == "swing" and gate.ready
    w.request_sit()
    while w.phase != "sit":
        t += 0.002
        w.step(state(t), t)
        assert t < 1.0
    assert not gate.ready and crawl.steps_after_gate == 1 and not crawl.phases   # settled last
    assert w.stop_phase == "swing" and w.steps_at_sit - w.steps_at_stop == 1
    assert w.contacts_at_sit == [True] * 4
    feet = forward(crawl.q, LITTLEDOG)
    first = w.step(state(t + 0.002), t + 0.002)
    np.testing.assert_allclose(forward(first.q, LITTLEDOG), feet, atol=2e-3)   # no jump
    while not w.done:
        t += 0.002
        last = w.step(state(t), t)
    end = forward(last.q, LITTLEDOG)
    np.testing.assert_allclose(end[:, :2], feet[:, :2], atol=1e-6)          # footprint kept
    np.testing.assert_allclose(end[:, 2] - feet[:, 2], (end - feet)[0, 2], atol=1e-6)  # all down alike
    rest_z = forward(REST_Q, LITTLEDOG)[:, 2].max()
    assert abs(end[:, 2].max() - rest_z) < 1e-6 and w.phase == "done"


def test_stop_while_standing_up_sits_at_once_and_a_stop_at_the_goal_too():
    w, crawl, gate = make([])
    crawl.walking = False                  # still rising: nothing to finish
    w.step(state(0.0), 0.0)
    w.request_sit()
    w.step(state(0.002), 0.002)
    assert w.phase == "sit" and w.steps_at_sit == w.steps_at_stop == 0
    w, crawl, gate = make([("stop", False, False)])
    w.step(state(0.0), 0.0)
    w.request_sit()
    w.step(state(0.002), 0.002)
    assert w.phase == "sit"


def test_the_onboard_map_extent_is_configuration_and_covers_the_simulated_course():
    import subprocess
    import sys

    from runtime import config
    from runtime.onboard import map_spec_for_course
    from sim_backend.terrain import COURSE_X_M, COURSE_Y_M
    spec = map_spec_for_course(config.load(None))
    assert spec.origin_xy == (COURSE_X_M[0], COURSE_Y_M[0])
    assert spec.shape == (481, 201)
    # the robot's process builds it without loading the simulator
    code = ("import sys; from runtime import config; from runtime.onboard import map_spec_for_course; "
            "map_spec_for_course(config.load(None)); print('pybullet' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
    with pytest.raises(config.ConfigError, match="map_x_m"):     # reversed: the config refuses it
        config.override(config.load(None), perception__map_x_m=(1.0, 0.5))
    short = config.override(config.load(None), perception__map_x_m=(-0.4, 1.0))
    with pytest.raises(config.ConfigError, match="goal_x_m"):
        map_spec_for_course(short)
