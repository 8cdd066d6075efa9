import numpy as np
import pytest

from sim_backend import rockgen
from sim_backend.terrain import build_course

# Small terrains: 12 rocks sampled at 1 cm simulate in about a second.
SMALL = dict(n_bodies=12, sample_m=0.01)


def test_generator_is_deterministic_per_seed():
    a = rockgen.generate_raw(5, **SMALL)
    b = rockgen.generate_raw(5, **SMALL)
    c = rockgen.generate_raw(6, **SMALL)
    assert a.shape == (100, 100)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 0.01
    assert a.max() > 0.02          # rocks are there, not only the floor


def test_cache_is_used_and_boards_are_scaled(tmp_path, monkeypatch):
    calls = []
    real = rockgen.generate_raw

    def counting(seed, **kw):
        calls.append(seed)
        return real(seed, **kw)

    monkeypatch.setattr(rockgen, "generate_raw", counting)
    b1 = rockgen.rock_board(7, 0.06, 0.02, cache_dir=tmp_path, **SMALL)
    b2 = rockgen.rock_board(7, 0.12, 0.02, cache_dir=tmp_path, **SMALL)
    assert calls == [7]
    assert list((tmp_path / "terrains").glob("*.npz"))
    assert b1.shape == (50, 50)
    assert b1.min() == 0.0 and b1.max() == pytest.approx(0.06)
    np.testing.assert_allclose(b2, 2 * b1)


def test_resample_is_block_mean():
    H = np.arange(16.0).reshape(4, 4)
    np.testing.assert_allclose(rockgen.resample(H, 0.001, 0.002), [[2.5, 4.5], [10.5, 12.5]])
    with pytest.raises(ValueError, match="finer"):
        rockgen.resample(H, 0.002, 0.001)


def test_paper_course_places_the_board(tmp_path, monkeypatch):
    monkeypatch.setenv("ROCKSTEP_CACHE", str(tmp_path))
    board = rockgen.rock_board(3, 0.06, 0.01, cache_dir=tmp_path, **SMALL)
    monkeypatch.setattr(rockgen, "rock_board", lambda seed, h, cell: board)
    t = build_course("paper", 3, 0.06, 0.01)
    assert t.name.startswith("paper")
    assert t.heights.max() == pytest.approx(0.06)
    assert t.height_at(0.0, 0.0) == 0.0 and t.height_at(1.7, 0.0) == 0.0   # start and goal pads
