import math

import numpy as np

from control.body import (BodyMove, balance_point, body_pose_from_feet, cog_target, inradius,
                          inset_triangle, shift_duration, support_margin, vertical_load_split)

TRI = np.array([[0.10, 0.075], [0.10, -0.075], [-0.10, 0.075]])


def test_support_margin_is_signed_distance_to_the_nearest_edge():
    assert np.isclose(support_margin([0.05, 0.0], TRI), min(0.05, 0.075 - 0.0, ), atol=0.03)
    assert support_margin([0.5, 0.0], TRI) < 0
    assert np.isclose(support_margin([0.1, 0.0], TRI), 0.0, atol=1e-12)
    # orientation does not matter
    assert np.isclose(support_margin([0.05, 0.03], TRI), support_margin([0.05, 0.03], TRI[::-1]))


def test_inset_triangle_edges_are_the_margin_inside():
    m = 0.02
    inner = inset_triangle(TRI, m)
    for p in inner:
        assert np.isclose(support_margin(p, TRI), m, atol=1e-12)
    assert inset_triangle(TRI, inradius(TRI) + 1e-3) is None


def test_cog_targets_and_planned_moves_keep_the_margin():
    rng = np.random.default_rng(3)
    m = 0.02
    worst = np.inf
    for _ in range(200):
        tri = TRI + rng.normal(0, 0.01, TRI.shape)
        a = cog_target(tri, rng.uniform(-0.15, 0.15, 2), m)
        b = cog_target(tri, rng.uniform(-0.15, 0.15, 2), m)
        move = BodyMove(np.r_[a, 0.14, 0, 0], np.r_[b, 0.14, 0, 0], 0.0, 0.4)
        for t in np.linspace(0.0, 0.4, 41):
            p, _ = move.eval(t)
            worst = min(worst, support_margin(p[:2], tri))
    assert worst >= m - 1e-9


def test_load_split_balances_force_and_moment():
    feet = np.array([[0.1, 0.075], [0.1, -0.075], [-0.1, 0.075], [-0.1, -0.075]])
    com = np.array([0.02, 0.01])
    f = vertical_load_split(com, feet, np.ones(4), 27.0)
    assert np.isclose(f.sum(), 27.0)
    assert np.allclose(f @ feet, 27.0 * com, atol=1e-9)
    # a swing leg (weight 0) carries nothing; the other three balance the COG in their triangle
    c3 = cog_target(feet[[0, 1, 2]], com, 0.02)
    f3 = vertical_load_split(c3, feet, np.array([1, 1, 1, 0.0]), 27.0)
    assert f3[3] < 1e-3 and np.allclose(f3 @ feet, 27.0 * c3, atol=1e-3)


def test_body_height_and_pitch_follow_the_feet():
    feet = np.array([[0.1, 0.07, 0.06], [0.1, -0.07, 0.06], [-0.1, 0.07, 0.01], [-0.1, -0.07, 0.01]])
    z, pitch, roll = body_pose_from_feet(feet, 0.14, 0.01)
    assert roll == 0.0           # level side to side (and roll is off by default)
    assert pitch < -0.2          # front higher: nose up (negative pitch about +y)
    # pitched along the slope, every hip rides about 14 cm over its own foot
    hips_z = z - np.array([0.101, 0.101, -0.101, -0.101]) * np.sin(pitch)
    assert np.allclose(hips_z - (feet[:, 2] - 0.01), 0.14, atol=0.002)
    # one foot in a hole: the body comes down so that foot stays within reach (15 cm)
    hole = feet.copy()
    hole[:, 2] = [0.07, 0.07, 0.07, 0.02]
    z, pitch, _ = body_pose_from_feet(hole, 0.14, 0.01)
    hips_z = z - np.array([0.101, 0.101, -0.101, -0.101]) * np.sin(pitch)
    assert hips_z[3] - (hole[3, 2] - 0.01) <= 0.15 + 1e-9
    assert np.all(hips_z - (hole[:, 2] - 0.01) >= 0.085 - 1e-9)


def test_body_rolls_toward_the_low_side_only_as_far_as_the_legs_need():
    from control.body import ROLL_SPAN_M, rotation
    # left feet 7 cm above the right ones: a level body cannot both clear the high knees
    # (8.5 cm) and reach the low feet (15 cm), a rolled one can
    feet = np.array([[0.1, 0.075, 0.08], [0.1, -0.075, 0.01], [-0.1, 0.075, 0.08], [-0.1, -0.075, 0.01]])
    _, _, level = body_pose_from_feet(feet, 0.14, 0.01)
    assert level == 0.0
    z, pitch, roll = body_pose_from_feet(feet, 0.14, 0.01, max_roll_rad=0.6)
    assert abs(pitch) < 1e-9
    assert 0.05 < roll < math.atan2(0.07, 0.15)        # left side up, less than the slope
    # down the rolled body's axis the legs now span at most ROLL_SPAN_M, within their range
    ground = feet - [0.0, 0.0, 0.01]
    drop = -((ground - [0.0, 0.0, z]) @ rotation(pitch, 0.0, roll))[:, 2]
    assert np.ptp(drop) <= ROLL_SPAN_M + 0.002
    assert drop.max() <= 0.15 + 1e-9 and drop.min() >= 0.085 * math.cos(roll) - 1e-9
    # within the legs' span the body stays level
    mild = feet.copy()
    mild[[0, 2], 2] = 0.05
    assert body_pose_from_feet(mild, 0.14, 0.01, max_roll_rad=0.6)[2] == 0.0
    # the limit holds
    assert body_pose_from_feet(feet, 0.14, 0.01, max_roll_rad=0.1)[2] == 0.1


def test_rotation_is_yaw_then_pitch_then_roll():
    from control.body import rotation
    def rz(a):
        return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    def ry(a):
        return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    def rx(a):
        return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    assert np.allclose(rotation(0.3, 0.7, -0.2), rz(0.7) @ ry(0.3) @ rx(-0.2), atol=1e-12)


def test_load_split_kernel_agrees_with_the_numpy_reference():
    from control.body import load_split_kernel
    rng = np.random.default_rng(5)
    out = np.zeros(4)
    for _ in range(200):
        feet = np.array([[0.1, 0.075], [0.1, -0.075], [-0.1, 0.075], [-0.1, -0.075]]) + rng.normal(0, 0.02, (4, 2))
        w = rng.uniform(0, 1, 4)
        w[rng.integers(4)] = 0.0
        com = rng.uniform(-0.03, 0.03, 2)
        load_split_kernel(com[0], com[1], feet, w, 27.0, out)
        assert np.allclose(out, vertical_load_split(com, feet, w, 27.0), atol=1e-9)


def test_a_body_that_pitches_or_rolls_moves_as_slowly_as_its_hips_climb():
    from firmware_iface.robot import LITTLEDOG
    hips = LITTLEDOG.hips[:, :2]
    start = np.array([0.0, 0.0, 0.20, 0.0, 0.0, 0.0])
    climb = 0.05
    # height alone: the old rule, hips or not
    up = start.copy()
    up[2] += 0.01
    assert math.isclose(shift_duration(start, up, 0.1, 0.2, climb, hips_xy=hips), 0.2)
    assert math.isclose(shift_duration(start, up, 0.1, 0.2, climb), 0.2)
    # a 0.3 rad nose-down pitch moves the front hips 0.101 · sin 0.3 = 3.0 cm: 0.6 s at 5 cm/s
    nose = start.copy()
    nose[3] = 0.3
    assert shift_duration(start, nose, 0.1, 0.2, climb) == 0.1
    assert math.isclose(shift_duration(start, nose, 0.1, 0.2, climb, hips_xy=hips),
                        0.101 * math.sin(0.3) / climb, rel_tol=1e-9)
    # a 14° roll moves the hips 0.036 · sin 14° = 0.87 cm
    rolled = start.copy()
    rolled[5] = math.radians(14.0)
    assert math.isclose(shift_duration(start, rolled, 0.1, 0.2, climb, hips_xy=hips),
                        max(0.1, 0.036 * math.sin(math.radians(14.0)) / climb), rel_tol=1e-9)
    # a climb the pitch cancels at the hind hips still lifts the front ones
    both = nose.copy()
    both[2] += 0.03
    assert shift_duration(start, both, 0.1, 0.2, climb, hips_xy=hips) >= 0.03 / climb


def test_a_move_with_end_rates_starts_and_ends_at_them_and_its_peak_acceleration_is_the_sampled_one():
    from control.body import BodyMove
    a = np.zeros(6)
    b = np.array([0.05, 0.02, 0.01, 0.02, 0.0, 0.01])
    v0 = np.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.0])
    v1 = np.array([0.0, 0.2, 0.0, 0.0, 0.0, 0.0])
    m = BodyMove(a, b, 1.0, 0.4, v0, v1)
    p0, r0 = m.eval(1.0)
    p1, r1 = m.eval(1.4 - 1e-9)
    assert np.allclose(p0, a) and np.allclose(r0, v0)
    assert np.allclose(p1, b, atol=1e-9) and np.allclose(r1, v1, atol=1e-6)
    assert np.allclose(m.eval(2.0)[0], b)                  # it stays at its end after it
    ts = np.linspace(1.0, 1.4, 4001)
    P = np.array([m.eval(t)[0] for t in ts])
    dt = ts[1] - ts[0]
    assert np.allclose(np.gradient(P, dt, axis=0)[5:-5], np.array([m.eval(t)[1] for t in ts])[5:-5],
                       atol=1e-4)
    acc = np.diff(P[:, :2], 2, axis=0) / dt ** 2
    assert abs(np.hypot(*acc.T).max() - m.peak_accel_xy()) < 0.01 * m.peak_accel_xy()
    # from rest to rest it is the minimum-jerk blend
    r = BodyMove(a, b, 0.0, 0.4)
    z = BodyMove(a, b, 0.0, 0.4, np.zeros(6), np.zeros(6))
    for t in (0.05, 0.2, 0.33):
        assert np.allclose(r.eval(t)[0], z.eval(t)[0]) and np.allclose(r.eval(t)[1], z.eval(t)[1])


def test_a_move_that_starts_at_the_rate_toward_its_goal_is_shorter_within_the_same_acceleration():
    from control.body import BodyMove, moving_duration
    a = np.zeros(6)
    b = np.array([0.07, 0.0, 0.0, 0.0, 0.0, 0.0])
    rest = shift_duration(a, b, 0.1, 0.3, 0.05, 1.5)
    v = np.array([0.15, 0.0, 0.0, 0.0, 0.0, 0.0])
    on = moving_duration(a, b, v, None, 0.1, 0.3, 0.05, 1.5)
    back = moving_duration(a, b, -v, None, 0.1, 0.3, 0.05, 1.5)
    assert on < 0.95 * rest < rest < back
    assert BodyMove(a, b, 0.0, on, v).peak_accel_xy() <= 1.5 * 1.001
    assert math.isclose(moving_duration(a, b, None, None, 0.1, 0.3, 0.05, 1.5), rest, rel_tol=0.15)


def test_clipping_two_triangles_and_the_nearest_point_of_the_overlap():
    from control.body import clip_convex, nearest_in_polygon, support_margins
    tri = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    other = np.array([[0.5, 0.5], [-1.0, 0.5], [0.5, -1.0]])     # the other winding
    both = clip_convex(tri, other)
    area = 0.5 * abs(np.sum(both[:, 0] * np.roll(both[:, 1], -1) - np.roll(both[:, 0], -1) * both[:, 1]))
    assert math.isclose(area, 0.25)                               # the square [0, 0.5]²
    assert len(clip_convex(tri, tri + 5.0)) == 0
    assert np.allclose(nearest_in_polygon([1.0, 1.0], tri), [0.5, 0.5])
    assert np.allclose(nearest_in_polygon([0.1, 0.2], tri), [0.1, 0.2])
    rng = np.random.default_rng(3)
    pts = rng.uniform(-0.5, 1.5, (50, 2))
    assert np.allclose(support_margins(pts, tri), [support_margin(p, tri) for p in pts])


def test_the_feet_balance_the_weight_beyond_the_measured_com_and_push_it_back_toward_the_plan():
    # three stance feet (a swing), the body sagged 8 mm toward the left edge of its plan
    feet = np.array([[0.10, 0.075, 0.0], [0.10, -0.075, 0.0], [-0.10, 0.075, 0.0], [-0.10, -0.075, 0.0]])
    w = np.array([1.0, 1.0, 1.0, 0.0])
    planned = np.array([0.03, 0.03])
    measured = planned + np.array([0.0, 0.008])
    mg = 2.75 * 9.81
    for gain, cop_want in ((0.0, planned), (1.0, measured), (2.0, measured + (measured - planned))):
        b = balance_point(planned, measured, gain)
        f = vertical_load_split(np.array(b), feet[:, :2], w, mg)
        cop = (f[:, None] * feet[:, :2]).sum(axis=0) / f.sum()
        assert np.allclose(cop, cop_want, atol=1e-9)
        # the net moment about the measured COM, as a lever: (gain - 1) m g times the error
        assert np.allclose(mg * (cop - measured), (gain - 1) * mg * (measured - planned), atol=1e-9)
    assert f[3] < 1e-4 * mg and f[0] + f[2] > f[1]    # gain 2: the left feet carry more
