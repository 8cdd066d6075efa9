import os
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]


def _cli(args, tmp_path):
    env = dict(os.environ, ROCKSTEP_CACHE=str(tmp_path / "cache"))
    return subprocess.run([sys.executable, "-m", "runtime.cli", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=120)


def test_terrain_gen_writes_npz_and_png_and_uses_the_cache(tmp_path):
    args = ["terrain", "gen", "--seed", "3", "--bodies", "8", "--sample-m", "0.01",
            "--cell-m", "0.01", "--height-m", "0.06", "--out", str(tmp_path / "t.npz")]
    r = _cli(args, tmp_path)
    assert r.returncode == 0, r.stderr
    z = np.load(tmp_path / "t.npz")
    assert z["heights"].shape == (100, 100)
    assert abs(z["heights"].max() - 0.06) < 1e-9 and z["heights"].min() == 0.0
    assert (tmp_path / "t.png").stat().st_size > 1000
    again = _cli(args, tmp_path)
    assert again.returncode == 0 and "[cached]" in again.stdout


def test_bad_arguments_exit_2_naming_the_flag(tmp_path):
    r = _cli(["terrain", "gen", "--height-m", "-1", "--out", str(tmp_path / "x.npz")], tmp_path)
    assert r.returncode == 2 and "--height-m" in r.stderr
    r = _cli(["eval-terrain", "--eval", "1", "--out", str(tmp_path / "e")], tmp_path)
    assert r.returncode == 2 and "--eval" in r.stderr
    r = _cli(["eval-terrain", "--eval-seed", "1000", "--out", str(tmp_path / "e")], tmp_path)
    assert r.returncode == 2 and "overlap" in r.stderr
