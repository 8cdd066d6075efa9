import numpy as np
import pytest

from control.gait import Phase, Sequencer, leg_indices


def test_leg_order_names_to_indices():
    assert leg_indices(("HR", "FR", "HL", "FL")) == (3, 1, 2, 0)
    with pytest.raises(ValueError):
        leg_indices(("HR", "FR", "HL", "HL"))


def test_stable_phases_are_four_feet_down_after_the_shift():
    seq = Sequencer(("HR", "FR", "HL", "FL"), unload_s=0.1, swing_s=0.4, wait_max_s=1.0,
                    reach_max_s=0.5)
    seq._enter(Phase.LOAD, 0.0)
    seen = []
    t = 0.0
    legs = []
    while seq.steps < 8 and t < 30:
        if seq.ready_for_step(t):
            seq.begin_step(t, 0.3)
        seq.update(t, margin_ok=t > 0, contact=seq.swinging and seq.elapsed(t) > 0.35,
                   swing_descending=True)
        seen.append((seq.phase, seq.stable, seq.stance_mask().sum()))
        if seq.phase == Phase.SWING and (not legs or legs[-1] != seq.leg):
            legs.append(seq.leg)
        t += 0.002
    assert legs[:4] == [3, 1, 2, 0]
    for phase, stable, n_stance in seen:
        assert stable == (phase in (Phase.UNLOAD, Phase.WAIT))
        if stable:
            assert n_stance == 4
        if phase in (Phase.SWING, Phase.REACH):
            assert n_stance == 3
    # a stable phase precedes every swing
    phases = [p for p, _, _ in seen]
    for i in range(1, len(phases)):
        if phases[i] == Phase.SWING and phases[i - 1] != Phase.SWING:
            assert phases[i - 1] == Phase.WAIT


def test_lift_off_waits_for_the_margin_and_a_late_foot_reaches_down():
    seq = Sequencer(("HR", "FR", "HL", "FL"), 0.05, 0.3, 0.5, 0.4)
    seq.begin_step(0.0, 0.1)
    seq.update(0.1)
    assert seq.phase == Phase.UNLOAD
    seq.update(0.16)
    assert seq.phase == Phase.WAIT
    seq.update(0.3, margin_ok=False)
    assert seq.phase == Phase.WAIT
    seq.update(0.31, margin_ok=True)
    assert seq.phase == Phase.SWING
    seq.update(0.62, contact=False)
    assert seq.phase == Phase.REACH and seq.late_touchdowns == 1
    seq.update(0.7, contact=True)
    assert seq.phase == Phase.LOAD and seq.steps == 1 and seq.last_leg == 3


def test_no_margin_no_lift_off():
    seq = Sequencer(("HR", "FR", "HL", "FL"), 0.05, 0.3, 0.5, 0.4)
    seq.begin_step(0.0, 0.1)
    for t in np.arange(0.0, 3.0, 0.002):
        seq.update(t, margin_ok=False)
    # two more shifts deeper into the triangle, then it stops, never lifting the leg
    assert seq.reshifts_total == 2
    assert seq.phase == Phase.STOP and "margin" in seq.reason


def test_a_reflex_step_goes_out_of_the_order_and_the_order_resumes():
    seq = Sequencer(("HR", "FR", "HL", "FL"), 0.05, 0.3, 0.5, 0.4)
    seq.index = 0                                 # HR is due
    seq.begin_step(0.0, 0.1)
    seq.update(0.1)
    seq.update(0.16)
    assert seq.phase == Phase.WAIT and seq.leg == 3
    seq.begin_reflex(1, 0.2)                      # FR lost its ground
    # HR reloads first, then FR takes the step
    assert seq.phase == Phase.LOAD and seq.last_leg == 3 and seq.leg == 1
    assert not seq.ready_for_step(0.24) and seq.ready_for_step(0.26)
    seq.begin_step(0.26, 0.1)
    seq.update(0.37)
    seq.update(0.43)
    seq.update(0.44, margin_ok=True)
    assert seq.phase == Phase.SWING and seq.stance_mask().tolist() == [True, False, True, True]
    seq.update(0.74, contact=True)
    assert seq.phase == Phase.LOAD and seq.last_leg == 1 and seq.reflex_leg is None
    assert seq.leg == 3 and seq.index == 0 and seq.steps == 1 and seq.reflex_steps == 1


def test_the_time_budget_adds_up_per_phase():
    # 8 steps of load 0.1 + shift 0.3 + unload 0.1 + swing until contact at 0.35 s (the swing's
    # early touch-down): where the walk's time went, phase by phase, and nothing lost between
    seq = Sequencer(("HR", "FR", "HL", "FL"), unload_s=0.1, swing_s=0.4, wait_max_s=1.0,
                    reach_max_s=0.5)
    seq._enter(Phase.LOAD, 0.0)
    t, dt = 0.0, 0.002
    while seq.steps < 8:
        if seq.ready_for_step(t):
            seq.begin_step(t, 0.3)
        seq.update(t, margin_ok=True, contact=seq.swinging and seq.elapsed(t) > 0.35 - 1e-9,
                   swing_descending=True)
        t += dt
    b = seq.phase_time_s
    assert sum(b.values()) == pytest.approx(t - dt - seq.elapsed(t - dt), abs=1e-9)
    assert b["shift"] == pytest.approx(8 * 0.3, abs=8 * dt)
    assert b["unload"] == pytest.approx(8 * 0.1, abs=8 * dt)
    assert b["swing"] == pytest.approx(8 * 0.35, abs=8 * dt)
    assert b["load"] == pytest.approx(7 * 0.1 + 0.1, abs=8 * dt)
    assert seq.load_extra_s < 8 * dt                 # never held beyond its ramp
    assert b.get("reach", 0.0) == 0.0 and b["wait"] < 8 * dt
