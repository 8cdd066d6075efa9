import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_run_sim_writes_summary_with_loop_and_sim_keys(tmp_path):
    r = subprocess.run([sys.executable, "-m", "runtime.cli", "run", "--sim", "--clock", "sim", "--perception", "off",
                        "--report", str(tmp_path)], cwd=ROOT, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    s = json.loads((tmp_path / "summary.json").read_text())
    for key in ("period_s", "lateness_p50_s", "lateness_p99_s", "compute_p99_s", "missed"):
        assert key in s["loop"], key
    assert s["loop"]["period_s"] == 0.002
    assert s["loop"]["ticks"] > 2500 and s["loop"]["missed"] == 0
    assert s["sim"]["realtime_factor"] > 0
    assert s["standup"]["stood"] and s["standup"]["phase"] == "done"
    assert "lateness p50" in r.stdout and "real time" in r.stdout


def test_help_lists_only_existing_commands():
    r = subprocess.run([sys.executable, "-m", "runtime.cli", "--help"], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0
    assert "run" in r.stdout and "config" in r.stdout and "bench" in r.stdout
