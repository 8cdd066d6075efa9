"""Footing that survives the unexpected, in lockstep pybullet with a real height field: the ground
under a stance foot gives way while the map (the oracle's, built before) still shows it."""
import numpy as np
import pybullet as pb

from runtime import config
from runtime.commands.run import run_crossing
from sim_backend.terrain import Terrain


def _foot(world, leg: int) -> np.ndarray:
    """The foot centre's true position (world)."""
    return np.array(pb.getLinkState(world.robot, world.foot_links[leg],
                                    physicsClientId=world.client)[0])


def _lowered(terrain: Terrain, mask_fn, dz_m: float) -> Terrain:
    """The terrain with the cells where mask_fn(X, Y) holds lowered by dz_m."""
    xs, ys = terrain.cell_centres()
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    H = terrain.heights.copy()
    H[mask_fn(X, Y)] -= dz_m
    return Terrain(H, terrain.cell_m, terrain.origin_xy, terrain.name + "+fault")


def _fault_run(make_fault, goal_x_m: float = 0.45, after_steps: int = 4, phase: str = "wait",
               watch=None):
    """A short flat crossing; at the first `phase` tick after `after_steps` steps the ground under
    a stance foot is changed by make_fault(terrain, foot_xy): in a swing, under the foot with the
    longest stance ahead; on four feet, under the one the measured COM needs least. Returns the
    summary and (leg, true foot then, t, true foot at its next lift-off, the crawl's foot then,
    the time from the fault to that lift-off). watch(t_s, crawl), if given, sees every tick."""
    cfg = config.override(config.load(), perception__mode="oracle", sim__terrain="flat",
                          planner__goal_x_m=goal_x_m)
    box = {}
    done = []

    def setup(world):
        box["world"] = world

    def hook(t_s, crawl, onboard):
        if watch is not None:
            watch(t_s, crawl)
        if done and len(done[0]) == 3 and crawl.seq.swinging and crawl.seq.leg == done[0][0]:
            leg = done[0][0]       # its next lift-off: the true foot beside the crawl's idea of it
            done[0] += (_foot(box["world"], leg), crawl.est.feet_world[leg].copy(),
                        t_s - done[0][2])
        if done or crawl.est is None or crawl.seq.steps < after_steps or crawl.phase != phase:
            return
        w = box["world"]
        if crawl.seq.swinging:
            leg = crawl.seq.last_leg           # the stance foot with the longest stance ahead
        else:                                  # the triangle without it holds the COM best
            leg = max((j for j in range(4) if j != crawl.seq.leg), key=crawl.stance.measured_margin)
        p = _foot(w, leg)
        w.replace_terrain(make_fault(w.terrain, p[:2]))
        done.append((leg, p, t_s))
    s = run_crossing(cfg, duration_s=30.0, hook=hook, setup=setup)
    assert done, "the fault was never injected"
    return s, done[0]


def test_a_stance_foot_whose_ground_is_removed_is_re_placed_and_the_crawl_goes_on():
    # a round hole 8 cm across and 8 cm deep under the foot: deeper than the stance foot is
    # lowered (3 cm) looking for ground, so only another foothold will do
    def hole(terrain, xy):
        return _lowered(terrain, lambda X, Y: (X - xy[0]) ** 2 + (Y - xy[1]) ** 2 <= 0.04 ** 2, 0.08)
    unload = []        # the reflex leg's load share while it unloads for its swing over the hole
    held = []          # per held shift: was a foot other than the reflex leg without ground

    def watch(t_s, crawl):
        if crawl.seq.reflex_leg is not None and crawl.phase == "unload":
            unload.append(float(crawl.load[crawl.seq.reflex_leg]))
        if crawl.body.shifts_held > len(held):
            others = [j for j in range(4) if j != crawl.seq.leg]
            held.append(bool(crawl.stance.lost[others].any()))
    s, (leg, p0, t_fault, *_) = _fault_run(hole, phase="unload", watch=watch)
    c = s["crossing"]
    ctl = c["controller"]
    assert c["success"], c["reason"]
    assert ctl["reflex_steps"] == 1
    assert unload and max(unload) == 0.0        # nothing under it to carry weight
    assert ctl["shifts_held"] == len(held) and all(held)   # its own lost ground holds no shift
    assert ctl["lost_stance_feet"] >= 1
    assert c["max_tilt_deg"] < 12.0
    assert s["safety"]["mode"] == "run"


def test_a_foot_sliding_off_a_rim_mid_stance_is_caught_without_a_fall():
    # the ground ahead of the foot's centre drops 2 cm in a COG shift: the loaded ball sits on
    # the rim and slides off it, down the step, and the shift holds until the foot has ground
    # again; the crawl follows the foot onto the lower ground, with no reflex step and no fall
    def rim(terrain, xy):
        return _lowered(terrain, lambda X, Y: (X >= xy[0] - 0.006) & (X <= xy[0] + 0.06)
                        & (np.abs(Y - xy[1]) <= 0.04), 0.02)
    s, (leg, p0, t_fault, p1, est1, stance_s) = _fault_run(rim, phase="shift")
    c = s["crossing"]
    ctl = c["controller"]
    assert stance_s > 0.5                           # it stood on through a shift and more
    assert p0[2] - p1[2] > 0.015                    # the foot slid off the rim, down the step
    assert abs(est1[2] - p1[2]) < 0.005             # and the crawl knew where it stood
    assert c["success"], c["reason"]
    assert ctl["reflex_steps"] == 0
    assert ctl["shifts_held"] >= 1                  # the held shift caught it
    assert 0.0 < ctl["shift_held_s"] < 1.0          # held until it had ground, not for ever
    assert c["max_tilt_deg"] < 8.0
    assert c["min_stability_margin_m"] > 0.0        # the COM never left the support triangle
    assert s["safety"]["mode"] == "run"
