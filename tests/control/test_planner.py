import numpy as np

from control.footholds import MapSnapshot, foothold_grid
from control.planner import FootstepPlanner, PlannerParams

ORDER = (3, 1, 2, 0)      # HR FR HL FL


def _stand_feet():
    return np.array([[0.1, 0.075, 0.01], [0.1, -0.075, 0.01], [-0.1, 0.075, 0.01], [-0.1, -0.075, 0.01]])


def _flat(cell=0.005):
    H = np.zeros((160, 100))
    return H, cell, (-0.3, -0.25)


def test_planner_avoids_a_hand_made_crack():
    H, cell, origin = _flat()
    p = PlannerParams()
    planner = FootstepPlanner(p, ORDER)
    snap = MapSnapshot(H, cell, origin, version=1)
    free = planner.plan(foothold_grid(snap), _stand_feet(), 0)
    assert free.ok
    hr = free.steps[0]
    assert hr.leg == 3
    # a 1 cm wide, 5 cm deep crack across the nominal HR foothold
    x_crack = hr.nominal[0]
    xs = origin[0] + cell * np.arange(H.shape[0])
    Hc = H.copy()
    Hc[np.abs(xs - x_crack) < 0.005, :] = -0.05
    plan = planner.plan(foothold_grid(MapSnapshot(Hc, cell, origin, version=2)), _stand_feet(), 0)
    assert plan.ok
    for s in plan.steps:
        assert abs(s.target[0] - x_crack) > 0.015, s
        assert abs(s.target[2] - 0.01) < 1e-9         # on the flat, not in the crack
    assert plan.compute_s < 0.5


def test_planner_steps_follow_the_order_and_advance():
    H, cell, origin = _flat()
    # a 12 cm stride: from the standing stance a 15 cm one reaches two steps ahead, not four
    planner = FootstepPlanner(PlannerParams(horizon_steps=4, stride_m=0.12), ORDER)
    plan = planner.plan(foothold_grid(MapSnapshot(H, cell, origin)), _stand_feet(), 0)
    assert [s.leg for s in plan.steps] == list(ORDER)
    feet = _stand_feet()
    for s in plan.steps:
        assert s.target[0] > feet[s.leg, 0] + 0.02


def test_planner_says_so_when_no_foothold_is_reachable():
    H, cell, origin = _flat()
    H = H.copy()
    H[:, :] = np.nan                   # nothing known: nowhere to step
    planner = FootstepPlanner(PlannerParams(), ORDER)
    plan = planner.plan(foothold_grid(MapSnapshot(H, cell, origin)), _stand_feet(), 0)
    assert not plan.ok and "no reachable" in plan.reason


def test_unknown_cells_are_never_footholds_and_count_high_for_clearance():
    H, cell, origin = _flat()
    H = H.copy()
    H[60:70, :] = np.nan
    ub = np.full_like(H, np.inf)
    ub[60:65, :] = 0.02                      # seen from above: at most 2 cm there
    H[0, 0] = 0.05                           # the highest known point
    g = foothold_grid(MapSnapshot(H, cell, origin, upper_bound=ub))
    assert np.isinf(g.cost[60:70]).all()
    assert np.allclose(g.heights[60:65], 0.02) and np.allclose(g.heights[65:70], 0.05)


def test_the_route_leaves_a_corridor_of_crevices_for_firm_ground_beside_it():
    from control.planner import choose_route_y
    H, cell, origin = _flat()
    xs = origin[0] + cell * np.arange(H.shape[0])
    ys = origin[1] + cell * np.arange(H.shape[1])
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    # crevices every 3 cm ahead of the robot, where its left feet would go on the centre line
    Hc = H.copy()
    Hc[(X > 0.1) & (np.mod(X, 0.03) < 0.01) & (Y > 0.0) & (Y < 0.12)] = -0.05
    grid = foothold_grid(MapSnapshot(Hc, cell, origin, version=1))
    y, cost = choose_route_y(grid, np.array([0.0, 0.0]), 0.0)
    assert y < -0.04 and np.isfinite(cost)     # the corridor moves right, off the crevices
    # on open flat ground it keeps to the centre line
    y0, _ = choose_route_y(foothold_grid(MapSnapshot(H, cell, origin, version=2)), np.array([0.0, 0.0]), 0.0)
    assert y0 == 0.0


def test_the_no_fill_grid_ignores_unknown_cells_but_never_steps_on_them():
    from control.footholds import FootholdWeights
    rng = np.random.default_rng(5)
    H = np.cumsum(np.cumsum(rng.normal(0, 0.0004, (80, 60)), 0), 1) * 0.3
    snap = MapSnapshot(H, 0.005, (0.0, 0.0), version=1)
    full = foothold_grid(snap)
    ign = foothold_grid(snap, FootholdWeights(ignore_missing=True))
    # with nothing unknown both are the same grid
    assert np.array_equal(np.isfinite(full.cost), np.isfinite(ign.cost))
    fin = np.isfinite(full.cost)
    assert np.allclose(full.cost[fin], ign.cost[fin], atol=1e-9)
    assert np.allclose(full.heights, ign.heights) and np.allclose(full.heights_dilated, ign.heights_dilated)
    # an occluded strip (unknown) across flat ground
    Hf = np.zeros((80, 60))
    Hf[40:43, :] = np.nan
    flat = MapSnapshot(Hf, 0.005, (0.0, 0.0), version=2)
    aware = foothold_grid(flat)
    blind = foothold_grid(flat, FootholdWeights(ignore_missing=True))
    assert np.isinf(aware.cost[38:45, 30]).all()          # unknown: kept clear of, with the foot radius
    assert np.isinf(blind.cost[40:43, 30]).all()          # never a foothold itself ...
    assert np.isfinite(blind.cost[[38, 39, 43, 44], 30]).all()   # ... but its edge looks like firm ground


def test_the_leg_clearance_check_sees_the_knee_where_a_pitched_body_puts_it():
    from control.body import rotation
    from control.kinematics import knee_positions
    p = PlannerParams()
    planner = FootstepPlanner(p, ORDER)
    leg, pitch = 0, -0.25                      # front left, nose up as when climbing onto a rock
    body_xy, body_z = np.array([0.0, 0.0]), 0.135
    foot_w = np.array([0.12, 0.075, 0.01])
    R = rotation(pitch, 0.0)
    foot_b = R.T @ (foot_w - np.array([*body_xy, body_z]))
    knee_b, ok = knee_positions(leg, foot_b[None])
    assert ok[0]
    knee_w = np.array([*body_xy, body_z]) + R @ knee_b[0]
    level_knee_w = np.array([*body_xy, body_z]) + knee_positions(leg, (foot_w - [*body_xy, body_z])[None])[0][0]
    assert np.linalg.norm(knee_w - level_knee_w) > 0.015     # pitch moves the knee by centimetres
    # a one-cell rock post up to a knee: each check must see its own knee, not the other's
    def clear(post_w, pitch_rad):
        H, cell, origin = _flat()
        ix = int(round((post_w[0] - origin[0]) / cell))
        iy = int(round((post_w[1] - origin[1]) / cell))
        H[ix, iy] = post_w[2]
        grid = foothold_grid(MapSnapshot(H, cell, origin))
        return planner._legs_clear(grid, leg, foot_w[None, :2], np.array([foot_w[2]]), body_xy,
                                   np.array([body_z]), np.array([pitch_rad]))[0]
    assert not clear(knee_w, pitch) and not clear(level_knee_w, 0.0)
    assert clear(level_knee_w, pitch)          # the level knee's place is free for the pitched leg


def test_the_body_rises_until_no_stance_shank_rests_on_a_rock():
    from control.kinematics import knee_positions
    planner = FootstepPlanner(PlannerParams(), ORDER)
    feet = _stand_feet()
    body_xy, z0 = np.array([0.0, 0.0]), 0.13
    H, cell, origin = _flat()
    # a rock just under the front-left knee of the body at z0
    knee = np.array([*body_xy, z0]) + knee_positions(0, (feet[0] - [*body_xy, z0])[None])[0][0]
    ix = int(round((knee[0] - origin[0]) / cell))
    iy = int(round((knee[1] - origin[1]) / cell))
    H[ix, iy] = knee[2] - 0.005
    grid = foothold_grid(MapSnapshot(H, cell, origin))
    z = planner.clear_legs_z(grid, feet, body_xy, 0.0, z0, z_max=0.16)
    assert z0 < z <= z0 + 0.03
    assert planner._legs_clear(grid, 0, feet[:1, :2], feet[:1, 2], body_xy, np.array([z]), np.zeros(1))[0]
    assert not planner._legs_clear(grid, 0, feet[:1, :2], feet[:1, 2], body_xy, np.array([z - 0.005]),
                                   np.zeros(1))[0]
    # the legs' reach caps the rise: then the body stays where it was sent
    assert planner.clear_legs_z(grid, feet, body_xy, 0.0, z0, z_max=z0) == z0


def _rocks(seed=3, cell=0.005):
    """A field of 3–9 cm blobs on flat ground, rough enough to need every planner tier."""
    rng = np.random.default_rng(seed)
    nx, ny = 160, 100
    X, Y = np.meshgrid(np.arange(nx) * cell - 0.3, np.arange(ny) * cell - 0.25, indexing="ij")
    H = np.zeros((nx, ny))
    for _ in range(60):
        cx, cy, r, h = rng.uniform(-0.3, 0.5), rng.uniform(-0.25, 0.25), rng.uniform(0.02, 0.05), rng.uniform(0.03, 0.09)
        H = np.maximum(H, h * np.clip(1 - ((X - cx) ** 2 + (Y - cy) ** 2) / r ** 2, 0, None))
    return H, cell, (-0.3, -0.25)


def test_the_batched_beam_plans_exactly_what_one_stance_at_a_time_plans():
    H, cell, origin = _rocks()
    grid = foothold_grid(MapSnapshot(H, cell, origin))
    planner = FootstepPlanner(PlannerParams(), ORDER)
    feet = _stand_feet()
    feet[:, 2] = grid.foot_height_at(feet[:, 0], feet[:, 1]) + 0.01
    compared = 0
    for index in range(4):
        for stride in (0.08, 0.12):
            plans = []
            for batched in (True, False):
                planner.batch_beam = batched
                plan = planner.plan(grid, feet, index, stride)
                plans.append((plan.ok, plan.tier, [(s.leg, s.target.tolist(), s.cost) for s in plan.steps]))
            assert plans[0] == plans[1]
            compared += len(plans[0][2])
    assert compared >= 16          # most of these found a whole horizon


def test_belly_height_ignores_only_trunk_points_that_can_never_be_highest():
    from control.body import _BELLY_XY, BELLY_CLEARANCE_M, BELLY_HALF_M, belly_min_z
    H, cell, origin = _rocks(seed=5)
    grid = foothold_grid(MapSnapshot(H, cell, origin))
    rng = np.random.default_rng(0)
    pitch, roll = rng.uniform(-0.35, 0.35, 500), rng.uniform(-0.25, 0.25, 500)
    for body_xy in ((0.0, 0.0), (0.12, -0.05), (0.25, 0.08)):
        h = grid.clearance_height_at(body_xy[0] + _BELLY_XY[:, 0], body_xy[1] + _BELLY_XY[:, 1])
        brute = (h[None] + _BELLY_XY[None, :, 0] * np.sin(pitch)[:, None]
                 - _BELLY_XY[None, :, 1] * (np.cos(pitch) * np.sin(roll))[:, None]).max(axis=1)
        fast = belly_min_z(grid, body_xy, 0.0, pitch, roll=roll)
        assert np.array_equal(fast, brute + BELLY_HALF_M[2] + BELLY_CLEARANCE_M)
