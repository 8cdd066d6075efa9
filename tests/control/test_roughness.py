"""The gait's terrain span: firm cells where the map marks them, the whole window otherwise."""
import numpy as np

from control.footholds import MapSnapshot, foothold_grid
from control.plan_thread import PlanThread

CELL, ORIGIN = 0.01, (-0.5, -0.5)
FEET = np.array([[0.1, 0.08, 0.0], [0.1, -0.08, 0.0], [-0.1, 0.08, 0.0], [-0.1, -0.08, 0.0]])


def _board(shape=(100, 100), seed=0):
    """Rock-like heights 0-5 cm, and a mask of single-view (not firm) cells, 30 % of them."""
    rng = np.random.default_rng(seed)
    H = 0.05 * rng.random(shape)
    loose = rng.random(shape) < 0.3
    return H, loose


def test_the_span_is_the_firm_cells_when_the_map_marks_them():
    H, loose = _board()
    shown = H.copy()
    shown[loose] += 0.03          # filled / single-view cells standing out by 3 cm
    measured = np.where(loose, np.nan, shown)
    grid = foothold_grid(MapSnapshot(shown, CELL, ORIGIN, measured=measured))
    span = PlanThread._roughness(grid, FEET)
    assert 0.045 < span <= 0.05 + 1e-9           # the firm cells' 0-5 cm, not 8 cm
    # the same map with every cell firm (the oracle's true map): the whole window
    grid_all = foothold_grid(MapSnapshot(shown, CELL, ORIGIN))
    assert PlanThread._roughness(grid_all, FEET) > 0.075


def test_with_too_few_firm_cells_the_whole_window_counts():
    H, _ = _board()
    shown = H.copy()
    measured = np.full(H.shape, np.nan)
    measured[50, 50] = shown[50, 50]     # one firm cell in the window: not a measure of it
    grid = foothold_grid(MapSnapshot(shown, CELL, ORIGIN, measured=measured))
    assert PlanThread._roughness(grid, FEET) > 0.045
