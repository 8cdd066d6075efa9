"""Report figures (matplotlib, Agg): every map figure is written with axes in metres and a colour
bar, the histogram shows the tail beyond p99.9 apart, and `run --report` writes a compact
summary.json with the raw paths in paths.npz."""
import json
import struct

import numpy as np
import pytest

pytest.importorskip("matplotlib")
from runtime.cli import main  # noqa: E402
from runtime.lab import figures  # noqa: E402
from sim_backend.terrain import Terrain  # noqa: E402


def png_size(path):
    """(width, height) from the PNG's IHDR chunk."""
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", head[16:24])


@pytest.fixture
def board():
    rng = np.random.default_rng(0)
    H = np.clip(rng.normal(0.02, 0.01, (200, 200)), 0, 0.06)
    return Terrain(H, 0.005, (0.25, -0.5))


def test_map_figures_are_written_with_sane_sizes(tmp_path, board):
    cell, origin, shape = 0.005, (-0.4, -0.5), (481, 201)
    X, Y = np.meshgrid(origin[0] + cell * np.arange(shape[0]), origin[1] + cell * np.arange(shape[1]),
                       indexing="ij")
    truth = board.height_at(X, Y)
    heights = truth + 0.002
    heights[:100] = np.nan
    measured = heights.copy()
    measured[200:260] = np.nan
    files = [figures.map_vs_truth(tmp_path / "m.png", heights, measured, board, cell, origin),
             figures.path_figure(tmp_path / "p.png", board, np.c_[np.linspace(0, 1, 50), np.zeros(50)],
                                 np.c_[np.linspace(0, 1, 50), np.full(50, 0.01)], cell, origin, shape),
             figures.footholds_on_cost(tmp_path / "f.png", np.clip(heights * 20, 0, 1),
                                       np.array([[0.3, 0.1], [0.5, -0.1]]), cell, origin),
             figures.terrain_png(tmp_path / "t.png", board.heights, 0.005, (0.0025, 0.0025), 0.06,
                                 "board"),
             figures.stage_bars(tmp_path / "s.png", {"stereo": {"p50_s": 0.01, "p95_s": 0.02},
                                                     "fill": {"p50_s": 0.3, "p95_s": 0.5}}, "stages")]
    for f in files:
        w, h = png_size(f)
        assert 400 <= w <= 1600 and 150 <= h <= 1800, (f.name, w, h)
        assert 10_000 < f.stat().st_size < 1_000_000, f.name


def test_fill_panels_mark_values_beyond_the_scale(tmp_path):
    """eval-terrain's Fig. 7: four maps on one scale, +inf (no bound) white, NaN grey, values
    below the scale's 0 mm marked by the colour bar's triangle rather than folded into its end."""
    rng = np.random.default_rng(1)
    truth = np.clip(rng.normal(0.05, 0.03, (200, 170)), 0, 0.12)
    bound = np.minimum(truth + 0.01, 0.12)
    bound[:40, :30] = np.inf
    bound[150:, 140:] = np.nan
    fill = truth.copy()
    fill[100:110, 20:30] = -0.01
    occ = np.zeros(truth.shape, bool)
    occ[60:90, 50:80] = True
    assert figures._extend([truth, bound], 0.0, 0.12) == "neither"
    assert figures._extend([truth, fill], 0.0, 0.12) == "min"
    png = figures.fill_panels([(truth, "true"), (bound, "bound"), (fill, "fill"), (truth, "x")],
                              0.005, (0.25, -0.42), 0.0, 0.12, outline=occ, title="seed 0",
                              outline_label="occluded")
    f = tmp_path / "fig7.png"
    f.write_bytes(png)
    w, h = png_size(f)
    assert 800 <= w <= 1600 and 600 <= h <= 1400 and 50_000 < len(png) < 2_000_000


def test_the_histogram_tail_is_counted_apart(tmp_path):
    rng = np.random.default_rng(2)
    v = np.r_[rng.exponential(200e-6, 9990), np.full(10, 0.05)]      # ten 50 ms outliers
    counts, edges, tail = figures.tail_bins(v * 1e6, 40)
    assert counts.sum() + tail.size == v.size
    assert tail.size == 10 and tail.min() > edges[-1]
    # the last bin holds only values up to p99.9, not the outliers
    assert counts[-1] < 50
    f = figures.histogram(tmp_path / "h.png", v, "compute")
    assert png_size(f)[0] >= 600 and f.stat().st_size > 10_000


def test_run_report_writes_a_compact_summary_and_the_paths_apart(tmp_path):
    out = tmp_path / "rep"
    rc = main(["run", "--sim", "--clock", "sim", "--perception", "oracle", "--duration", "3",
               "--report", str(out)])
    assert rc in (0, 1)             # 3 s does not reach the goal: the run says FAILED, exit 1
    raw = (out / "summary.json").read_text()
    s = json.loads(raw)
    assert len(raw) < 8000
    assert s["summary_version"] == 1 and "paths" not in s
    assert {"loop", "sim", "driver", "safety", "crossing", "figures", "files"} <= set(s)
    assert s["files"] == {"paths": "paths.npz"}

    def longest_list(o):
        if isinstance(o, dict):
            return max([longest_list(v) for v in o.values()] + [0])
        if isinstance(o, list):
            return max([len(o)] + [longest_list(v) for v in o])
        return 0
    assert longest_list(s) <= 16                 # no raw arrays
    with np.load(out / "paths.npz") as z:
        est, true = z["estimated"], z["true"]
    assert est.shape == true.shape and est.shape[1] == 3 and est.shape[0] >= 2
    assert np.abs(est[:, :2] - true[:, :2]).max() < 0.05
    assert (out / "path.png").stat().st_size > 20_000
