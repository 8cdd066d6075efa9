import math

import numpy as np

from control.footholds import (FootholdWeights, MapSnapshot, ball_surface, foothold_grid,
                               slide_slope)

CELL = 0.005
R = 0.01


def _xy(n=60):
    x = (np.arange(n) - n // 2) * CELL
    return np.meshgrid(x, x, indexing="ij")


def test_the_ball_rests_on_a_plane_and_slides_at_its_slope():
    X, Y = _xy()
    for s in (0.0, 0.2, 0.5, 1.0):
        H = s * X
        B = ball_surface(H, CELL, R)
        inner = (slice(10, -10), slice(10, -10))
        # on a plane the ball's lowest point is the plane under its centre, lifted by
        # R (1/cos - 1) where the ball touches uphill of its centre (its bottom point is no
        # longer the contact); the grid's discrete offsets see a little less of that lift
        lift = R * (math.sqrt(1 + s * s) - 1)
        assert np.all(B[inner] - H[inner] >= -1e-12)
        assert np.all(B[inner] - H[inner] <= lift + 1e-9)
        k = slide_slope(B, CELL, 0.015)[inner]
        assert np.allclose(k, s, atol=1e-9)


def test_a_pocket_holds_the_ball_and_a_rim_does_not():
    X, Y = _xy()
    flank = 1.0                                   # 45° rock faces
    pocket = flank * np.abs(X)                    # a V groove along y
    ridge = -flank * np.abs(X)                    # a rock's rim along y
    Bp = ball_surface(pocket, CELL, R)
    # the ball sits on both faces above the groove's bottom: R (√2 − 1) for 45° faces
    assert abs(Bp[30, 30] - R * (math.sqrt(2) - 1)) < 1.5e-3
    assert slide_slope(Bp, CELL, 0.015)[30, 30] < 0.05
    kr = slide_slope(ball_surface(ridge, CELL, R), CELL, 0.015)[30, 30]
    assert kr > 0.5
    # on the groove both measures differ: the steepest cell within the foot rejects the
    # pocket, the ball's slide keeps it
    w_old = FootholdWeights(ball_slope=False)
    snap = MapSnapshot(pocket, CELL, (0.0, 0.0))
    assert np.isinf(foothold_grid(snap, w_old).cost[30, 30])
    g = foothold_grid(snap)
    assert np.isfinite(g.cost[30, 30])
    # the planner's foothold height is where the ball rests, not the groove's bottom
    x0, y0 = g.origin_xy[0] + 30 * CELL, g.origin_xy[1] + 30 * CELL
    assert abs(g.foot_height_at(np.array([x0]), np.array([y0]))[0] - Bp[30, 30]) < 1e-12
    assert g.height_at(np.array([x0]), np.array([y0]))[0] == 0.0
