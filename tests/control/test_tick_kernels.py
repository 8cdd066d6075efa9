"""The step-start work the crawl does in a tick, in kernels or whole-array numpy, against the plain
per-leg / per-shift reference loops it replaced, bit for bit (the crawl's commands stay the same)."""
import numpy as np
import pytest

from control.planner import FootstepPlanner, PlannerParams
from control.planner import warmup as planner_warmup
from test_candidates import _rocks         # the same rock fields the candidate kernels are held to

ORDER = (3, 1, 2, 0)
STAND = np.array([[0.1, 0.075, 0.0], [0.1, -0.075, 0.0], [-0.1, 0.075, 0.0], [-0.1, -0.075, 0.0]])


@pytest.fixture(scope="module")
def grids():
    return [_rocks(seed) for seed in (1, 2, 3)] + [_rocks(4, unknown=0.05)]


def clear_legs_z_reference(planner, grid, feet_world, body_xy, pitch, z0, z_max, step_m=0.005,
                           rise_m=0.03, roll=0.0):
    """FootstepPlanner.clear_legs_z as plain numpy: _legs_clear leg by leg over all heights."""
    hi = max(z0, min(z_max, z0 + rise_m))
    zs = z0 + np.arange(0.0, hi - z0 + 1e-9, step_m)
    ok = np.ones(len(zs), dtype=bool)
    bxy = np.asarray(body_xy, float)
    for leg in range(len(feet_world)):
        f = feet_world[leg]
        ok &= planner._legs_clear(grid, leg, np.repeat(f[None, :2], len(zs), 0),
                                  np.full(len(zs), f[2]), bxy, zs, np.full(len(zs), pitch),
                                  np.full(len(zs), roll))
        if not ok.any():
            return z0
    return float(zs[np.argmax(ok)])


def test_clear_legs_z_is_the_per_leg_numpy_loop_bit_for_bit(grids):
    planner_warmup()
    planner = FootstepPlanner(PlannerParams(), ORDER)
    rng = np.random.default_rng(11)
    n = raised = 0
    for grid in grids:
        for _ in range(150):
            feet = STAND.copy()
            feet[:, 0] += rng.uniform(0.0, 0.2) + rng.uniform(-0.03, 0.03, 4)
            feet[:, 1] += rng.uniform(-0.02, 0.02, 4)
            h = grid.foot_height_at(feet[:, 0], feet[:, 1])
            feet[:, 2] = np.nan_to_num(h, nan=0.0) + 0.01
            body_xy = feet[:, :2].mean(axis=0) + rng.uniform(-0.03, 0.03, 2)
            pitch, roll = rng.uniform(-0.3, 0.3), rng.uniform(-0.25, 0.25)
            z0 = float(feet[:, 2].mean() + rng.uniform(0.08, 0.16))
            z_max = z0 + rng.choice([0.0, 0.01, 0.05])
            got = planner.clear_legs_z(grid, feet, body_xy, pitch, z0, z_max, roll=roll)
            want = clear_legs_z_reference(planner, grid, feet, body_xy, pitch, z0, z_max, roll=roll)
            assert got == want, (got, want)
            n += 1
            raised += got > z0
    assert n == 600 and 20 <= raised < n     # some bodies rise off a shank, most need not


def max_height_along_reference(grid, a_xy, b_xy, radius_m):
    """FootholdGrid.max_height_along as a running maximum over the disc's shifts."""
    from control.footholds import _shifts
    L = float(np.hypot(b_xy[0] - a_xy[0], b_xy[1] - a_xy[1]))
    n = max(2, int(np.ceil(L / grid.cell_m)) + 1)
    s = np.linspace(0.0, 1.0, n)
    ix, iy = grid.index(a_xy[0] + s * (b_xy[0] - a_xy[0]), a_xy[1] + s * (b_xy[1] - a_xy[1]))
    nx, ny = grid.heights.shape
    best = -np.inf
    for dx, dy in _shifts(int(np.ceil(radius_m / grid.cell_m))):
        jx, jy = np.clip(ix + dx, 0, nx - 1), np.clip(iy + dy, 0, ny - 1)
        best = max(best, float(grid.heights[jx, jy].max()))
    return best


def test_max_height_along_is_the_running_maximum_over_the_shifts(grids):
    import copy
    rng = np.random.default_rng(5)
    # foothold_grid fills unknown cells high; a grid with NaN heights left in is checked too
    holed = copy.copy(grids[0])
    holed.heights = grids[0].heights.copy()
    holed.heights[rng.random(holed.heights.shape) < 0.02] = np.nan
    nan_paths = 0
    for grid in grids + [holed]:
        for _ in range(200):
            a = rng.uniform([-0.35, -0.3], [0.5, 0.3])      # some paths leave the map
            b = a + rng.uniform(-0.15, 0.15, 2)
            r = float(rng.choice([0.0, 0.01, 0.02, 0.03]))
            got = grid.max_height_along(a, b, r)
            want = max_height_along_reference(grid, a, b, r)
            assert got == want, (got, want)
        nan_paths += np.isnan(grid.heights).any()
    assert nan_paths == 1     # the grid with unknown cells was one of them


def peak_accel_reference(m):
    """BodyMove.peak_accel_xy in plain Python (per axis c1 s + c2 s² + c3 s³ at 21 phases)."""
    import math
    c = []
    for k in (0, 1):
        d = float(m.delta[k])
        u = 0.0 if m.m0 is None else float(m.m0[k])
        w = 0.0 if m.m1 is None else float(m.m1[k])
        c.append((60 * d - 36 * u - 24 * w, -180 * d + 96 * u + 84 * w, 120 * d - 60 * u - 60 * w))
    (x1, x2, x3), (y1, y2, y3) = c
    best = 0.0
    for i in range(21):
        s = i / 20
        ax = s * (x1 + s * (x2 + s * x3))
        ay = s * (y1 + s * (y2 + s * y3))
        best = max(best, ax * ax + ay * ay)
    return math.sqrt(best) / m.duration ** 2


def moving_duration_reference(start, end, v_start, v_end, base_s, speed_m_s, climb_speed_m_s,
                              accel_m_s2, hips_xy=None):
    """moving_duration building each candidate BodyMove (the reference peak acceleration)."""
    import math
    from control.body import BodyMove, shift_duration
    rest = shift_duration(start, end, base_s, speed_m_s, climb_speed_m_s, math.inf, hips_xy)
    t_acc = shift_duration(start, end, base_s, speed_m_s, climb_speed_m_s, accel_m_s2, hips_xy)
    for f in (0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.2, 1.4, 1.7, 2.0):
        T = max(rest, f * t_acc)
        if peak_accel_reference(BodyMove(start, end, 0.0, T, v_start, v_end)) <= accel_m_s2 * 1.001:
            return T
    return max(rest, 2.0 * t_acc)


def test_peak_acceleration_and_move_durations_are_the_python_reference_bit_for_bit():
    from control.body import BodyMove, moving_duration
    from control.body import warmup as body_warmup
    from control.kinematics import LITTLEDOG
    body_warmup()
    rng = np.random.default_rng(2)
    hips = LITTLEDOG.hips[:, :2]
    durations = set()
    for i in range(20000):
        a = np.concatenate([rng.uniform(-0.1, 0.1, 3), rng.uniform(-0.3, 0.3, 3)])
        b = a + np.concatenate([rng.uniform(-0.06, 0.06, 3), rng.uniform(-0.1, 0.1, 3)])
        v0 = None if i % 3 == 0 else rng.uniform(-0.25, 0.25, 6)
        v1 = None if i % 4 == 0 else rng.uniform(-0.25, 0.25, 6)
        T = float(rng.choice([1e-7, rng.uniform(0.05, 1.5)]))
        m = BodyMove(a, b, 0.0, T, v0, v1)
        assert m.peak_accel_xy() == peak_accel_reference(m)
        if i % 10 == 0:
            args = (a, b, v0, v1, 0.15, 0.06, 0.03, float(rng.uniform(0.3, 1.5)), hips)
            got, want = moving_duration(*args), moving_duration_reference(*args)
            assert got == want
            durations.add(got)
    assert len(durations) > 1500              # of 2000 calls: the limits all took their turn


def test_the_crawls_body_pose_and_belly_height_are_body_mods_bit_for_bit(grids):
    """BodyPlanner._pose_for and BodyPlanner._belly_z (the planner's kernels) against
    body_pose_from_feet and belly_min_z, on stances up to 12 cm apart in height, pitched and rolled."""
    from types import SimpleNamespace

    from control.body import belly_min_z, body_pose_from_feet
    from control.body_planner import BodyPlanner
    from control.kinematics import LITTLEDOG
    planner_warmup()
    rng = np.random.default_rng(9)
    rolled = 0
    for grid in grids:
        for max_roll in (0.0, np.radians(14.0)):
            me = SimpleNamespace(p=SimpleNamespace(body_height_m=0.14, max_pitch_rad=0.35,
                                                   max_roll_rad=max_roll),
                                 geo=LITTLEDOG, start_yaw=float(rng.uniform(-0.2, 0.2)))
            for _ in range(300):
                feet = STAND.copy()
                feet[:, 0] += rng.uniform(0.0, 0.2) + rng.uniform(-0.03, 0.03, 4)
                feet[:, 2] = rng.uniform(0.0, 0.12, 4)
                got = BodyPlanner._pose_for(me, feet)
                want = body_pose_from_feet(feet, 0.14, LITTLEDOG.foot_radius_m, 0.35, max_roll)
                assert got == want
                rolled += got[2] != 0.0
                xy = feet[:, :2].mean(axis=0)
                z = BodyPlanner._belly_z(me, grid, xy, got[1], got[2])
                assert z == float(belly_min_z(grid, xy, me.start_yaw, got[1], roll=got[2])[0])
    assert rolled > 100


def _commands(monkeypatch, between_ticks):
    """Digests of every command a short flat lockstep crawl sends, its step geometry computed
    in the tick (False) or between ticks on a thread of its own (True)."""
    import hashlib

    from control.crawl import Crawl
    from runtime import config
    from runtime.commands.run import run_crossing
    from runtime.loop import ControlLoop
    sent = []
    send = ControlLoop.send

    def digest(self, cmd):
        sent.append(hashlib.blake2b(b"".join(np.asarray(a, float).tobytes() for a in
                                             (cmd.q, cmd.qd, cmd.kp, cmd.kd, cmd.tau_ff)),
                                    digest_size=8).digest())
        return send(self, cmd)
    monkeypatch.setattr(ControlLoop, "send", digest)
    monkeypatch.setattr(Crawl, "between_ticks", between_ticks)
    cfg = config.override(config.load(), perception__mode="oracle", sim__terrain="flat",
                          planner__goal_x_m=0.12)
    s = run_crossing(cfg, duration_s=12.0)
    monkeypatch.undo()
    return sent, s["crossing"]


def test_step_geometry_between_ticks_sends_the_same_commands_tick_for_tick(monkeypatch):
    here, c_here = _commands(monkeypatch, False)
    between, c_between = _commands(monkeypatch, True)
    assert c_here["success"] and c_here["steps"] >= 5
    assert len(here) == len(between) > 3000
    assert here == between
    assert c_here["steps"] == c_between["steps"] and c_here["time_s"] == c_between["time_s"]
