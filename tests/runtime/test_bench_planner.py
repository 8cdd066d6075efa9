import argparse

import numpy as np
import pytest

from runtime import config
from runtime.lab.benches import planner as bench
from sim_backend.terrain import build_course

STAND = np.array([[0.1, 0.075], [0.1, -0.075], [-0.1, 0.075], [-0.1, -0.075]])


def test_bench_planner_times_each_variant_on_recorded_replans_and_checks_the_plans(tmp_path, monkeypatch,
                                                                                 capsys):
    monkeypatch.setenv("ROCKSTEP_CACHE", str(tmp_path))
    (tmp_path / "c.toml").write_text('[sim]\nterrain = "rocks"\n')
    # a recording of four replans with the robot on the procedural board (what a crossing stores)
    course = build_course("rocks", 2, 0.12)
    feet = []
    for x in (0.3, 0.45, 0.6, 0.75):
        f = np.zeros((4, 3))
        f[:, :2] = STAND + [x, 0.0]
        ix = np.rint((f[:, 0] - course.origin_xy[0]) / course.cell_m).astype(int)
        iy = np.rint((f[:, 1] - course.origin_xy[1]) / course.cell_m).astype(int)
        f[:, 2] = course.heights[ix, iy] + 0.01
        feet.append(f)
    (tmp_path / "replans").mkdir()
    np.savez(tmp_path / "replans" / "oracle-rocks-12cm-seed2.npz", feet=np.array(feet),
             index=np.arange(4), stride=np.array([0.08, np.nan, 0.06, 0.08]),
             route=np.array([0.0, np.nan, 0.02, -0.02]))
    args = argparse.Namespace(config=str(tmp_path / "c.toml"), terrain_height_m=0.12, terrain_seed=2,
                              rounds=1, variants="kernels,numpy")
    assert bench.run(args) == 0
    out = capsys.readouterr().out
    assert "4 replans" in out and "numpy reference" in out and "identical plans 4/4" in out
    with pytest.raises(config.ConfigError, match="--variants"):
        bench.run(argparse.Namespace(**{**vars(args), "variants": "kernels,fast"}))
