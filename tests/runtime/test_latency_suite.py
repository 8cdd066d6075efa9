import subprocess
import sys
from pathlib import Path

from runtime.lab.latency_suite import compare, run_suite

ROOT = Path(__file__).resolve().parents[2]


def test_suite_measures_every_figure():
    r = run_suite(rounds=1, scale=0.02)
    assert r["missing"] == {}
    for name in ("calibration", "control.ik", "control.supervised_tick"):
        f = r["figures"][name]
        assert f["median_s"] > 0 and f["p99_s"] >= f["median_s"] and f["normalised"] > 0


def test_compare_flags_a_slower_figure():
    ref = {"figures": {"a": {"median_s": 1e-4, "normalised": 1.0}, "b": {"median_s": 1e-4, "normalised": 1.0}}}
    cur = {"figures": {"calibration": {"median_s": 1e-4, "p99_s": 1e-4, "normalised": 1.0},
                       "a": {"median_s": 2e-4, "p99_s": 3e-4, "normalised": 2.0},
                       "b": {"median_s": 1e-4, "p99_s": 1e-4, "normalised": 1.1}}}
    rows = {r["figure"]: r for r in compare(cur, ref, threshold=1.25)}
    assert rows["a"]["slower"] and rows["a"]["ratio"] == 2.0
    assert not rows["b"]["slower"]


def test_smoke_command_runs():
    r = subprocess.run([sys.executable, "-m", "runtime.cli", "bench", "latency", "--smoke"], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "control.supervised_tick" in r.stdout and "calibration workload" in r.stdout
