"""Only firm cells bear a foot: a filled or single-view cell of the onboard map is never a foothold
of the strict grid (the last-resort grid allows it at a price), and an incremental grid follows
the firm mask bit for bit."""
import numpy as np

from control.footholds import FootholdWeights, MapSnapshot, foothold_grid
from perception.heightmap import FusionParams, HeightMap

CELL, ORIGIN = 0.005, (-0.2, -0.3)


def _flat(shape=(120, 100)):
    H = np.zeros(shape)
    return H, H.copy()


def test_unconfirmed_cells_and_mostly_unconfirmed_squares_are_no_footholds():
    H, measured = _flat()
    measured[60:70, 40:50] = np.nan          # filled: heights known, not measured
    measured[20:40, 20:40][::2, ::2] = np.nan  # a quarter of the cells unconfirmed
    measured[80:100, 20:40][(np.add.outer(np.arange(20), np.arange(20)) % 3) > 0] = np.nan  # 2/3
    g = foothold_grid(MapSnapshot(H, CELL, ORIGIN, measured=measured))
    assert np.isinf(g.cost[60:70, 40:50]).all()
    assert np.isfinite(g.cost[59, 40:50]).all() and np.isfinite(g.cost[70, 40:50]).all()
    q = g.cost[22:38, 22:38]
    assert np.isinf(q[::2, ::2]).all() and np.isfinite(q[1::2, 1::2]).all()   # firm, 3/4 firm around
    assert np.isinf(g.cost[82:98, 22:38]).all()          # firm cells with 1/3 firm around
    # as a last resort at a price, and with the same features as a firm cell
    assert np.isfinite(g.cost_relaxed[60:70, 40:50]).all()
    full = foothold_grid(MapSnapshot(H, CELL, ORIGIN))
    np.testing.assert_allclose(g.cost_relaxed[60:70, 40:50],
                               full.cost[60:70, 40:50] + FootholdWeights().relaxed_penalty)
    assert np.isfinite(full.cost[60:70, 40:50]).all()
    # off: every known cell bears a foot as before
    off = foothold_grid(MapSnapshot(H, CELL, ORIGIN, measured=measured), FootholdWeights(firm_footholds=False))
    np.testing.assert_array_equal(off.cost, full.cost)


def test_incremental_grid_follows_the_firm_mask_bit_for_bit():
    rng = np.random.default_rng(3)
    H = rng.normal(0, 0.002, (150, 110))
    measured = np.full(H.shape, np.nan)
    snaps = []
    for k in range(5):
        win = (slice(20 * k, 20 * k + 40), slice(10, 100))
        measured[win] = H[win]
        measured[rng.random(H.shape) < 0.01] = np.nan       # a few cells lose their confirmation
        snaps.append(MapSnapshot(H.copy(), CELL, ORIGIN, measured=measured.copy(), version=k))
    grids = [foothold_grid(snaps[0])]
    for s in snaps[1:]:
        inc = foothold_grid(s, previous=grids[-1])
        ref = foothold_grid(s)
        for name in ("cost", "cost_relaxed", "heights", "foot_heights"):
            np.testing.assert_array_equal(getattr(inc, name), getattr(ref, name), err_msg=name)
        grids.append(inc)
    assert np.isfinite(grids[-1].cost).sum() > 3000


def test_a_single_view_outlier_never_becomes_a_foothold():
    """One frame sees a patch 4 cm too high; the map keeps it unconfirmed, so even where the map
    (filled, as the planner reads it) shows that height, no strict foothold lies on it."""
    m = HeightMap((80, 80), (0.0, 0.0), CELL)
    xy = np.stack(np.meshgrid(np.arange(80) * CELL, np.arange(80) * CELL, indexing="ij"), -1).reshape(-1, 2)
    ground = np.column_stack([xy, np.zeros(len(xy))])
    p = FusionParams()
    cam_a, cam_b = np.array([-0.3, 0.2, 0.3]), np.array([0.0, 0.2, 0.35])   # views > 8 deg apart
    m.fuse(ground, np.full(len(xy), 1e-6), p, cam_a)
    m.fuse(ground, np.full(len(xy), 1e-6), p, cam_b)
    assert m.firm.all()
    # a new patch seen once (a mismatch on previously unseen cells beside the map)
    m2 = HeightMap((80, 80), (0.0, 0.0), CELL)
    patch = (xy[:, 0] > 0.15) & (xy[:, 0] < 0.2) & (xy[:, 1] > 0.15) & (xy[:, 1] < 0.2)
    pts = ground.copy()
    pts[patch, 2] = 0.04
    m2.fuse(ground[~patch], np.full((~patch).sum(), 1e-6), p, cam_a)
    m2.fuse(ground[~patch], np.full((~patch).sum(), 1e-6), p, cam_b)
    m2.fuse(pts[patch], np.full(patch.sum(), 1e-6), p, cam_b)
    ip, jp = m2.cell_index(xy[patch])
    assert not m2.firm[ip, jp].any() and np.isfinite(m2.heights[ip, jp]).all()
    snap = MapSnapshot(np.where(np.isfinite(m2.heights), m2.heights, 0.0), CELL, (0.0, 0.0),
                       measured=m2.firm_heights())
    g = foothold_grid(snap)
    assert np.isinf(g.cost[ip, jp]).all()
    assert np.isfinite(g.cost).sum() > 3000
