"""The start footprint's level-ground prior covers the cells whose centres lie in its box."""
from types import SimpleNamespace

import numpy as np

from runtime.onboard import OnboardMapSource


def test_the_footprint_prior_covers_only_cells_centred_inside_its_box():
    """Front feet at x = 0.0885 m and 0.16 m ahead: the box ends at 0.2485 m, so the cell
    centred at 0.25 m (a board's first row on the simulated course) is not level ground."""
    spec = SimpleNamespace(origin_xy=np.array([-0.45, -0.5]), cell_m=0.005, shape=(481, 201))
    feet = np.array([[0.0885, 0.075, 0.01], [0.0885, -0.075, 0.01],
                     [-0.1, 0.075, 0.01], [-0.1, -0.075, 0.01]])
    p = OnboardMapSource.footprint_prior(spec, feet)
    i0, i1, j0, j1 = p["cells"]
    x = spec.origin_xy[0] + spec.cell_m * np.arange(i0, i1)
    y = spec.origin_xy[1] + spec.cell_m * np.arange(j0, j1)
    assert x[-1] <= 0.0885 + 0.16 and x[-1] + spec.cell_m > 0.0885 + 0.16
    assert x[0] >= -0.1 - 0.06 - 1e-9 and x[0] - spec.cell_m < -0.1 - 0.06
    assert y[0] >= -0.075 - 0.06 - 1e-9 and y[-1] <= 0.075 + 0.06 + 1e-9
    assert np.allclose(p["plane"], (0.0, 0.0, 0.0), atol=1e-9)
