import subprocess
import sys
from pathlib import Path

import pytest

from runtime import config
from runtime.config import ConfigError

ROOT = Path(__file__).resolve().parents[2]


def write(tmp_path, text):
    p = tmp_path / "c.toml"
    p.write_text(text)
    return p


def test_defaults_are_valid():
    cfg = config.load(None)
    assert cfg.loop.rate_hz == 500.0
    assert cfg.gait.leg_order == ("HR", "FR", "HL", "FL")


def test_example_file_lists_every_key_with_its_default():
    text = (ROOT / "deploy" / "rockstep.toml").read_text()
    cfg = config.load(ROOT / "deploy" / "rockstep.toml")
    assert cfg == config.load(None)
    for section, keys in config.to_dict(cfg).items():
        assert f"[{section}]" in text
        for key in keys:
            assert f"\n{key} = " in text, f"[{section}] {key} missing from deploy/rockstep.toml"


def test_good_file_overrides(tmp_path):
    cfg = config.load(write(tmp_path, "[loop]\nrate_hz = 250\nclock = 'wall'\n[gait]\nleg_order = ['FL','FR','HL','HR']\n"))
    assert cfg.loop.rate_hz == 250.0 and isinstance(cfg.loop.rate_hz, float)
    assert cfg.loop.clock == "wall"
    assert cfg.gait.leg_order == ("FL", "FR", "HL", "HR")


@pytest.mark.parametrize("text, needle", [
    ("[loop]\nrate_hz = 5\n", "[loop] rate_hz: 5.0 is out of range 50.0 .. 2000.0 Hz"),
    ("[loop]\nrate = 500\n", "[loop] rate: unknown key"),
    ("[loops]\nrate_hz = 500\n", "[loops]: unknown section"),
    ("[loop]\nrate_hz = 'fast'\n", "[loop] rate_hz: expected a number"),
    ("[loop]\nclock = 'gps'\n", "[loop] clock: 'gps' is not one of 'sim', 'wall'"),
    ("[fill]\nwindow = 2.5\n", "[fill] window: expected an integer"),
    ("[fill]\nwindow = 8\n", "[fill] window: 8 must be odd"),
    ("[control]\nkp = [1.0, 2.0]\n", "[control] kp: expected 3 values"),
    ("[sim]\ngui = 1\n", "[sim] gui: expected true or false"),
    ("[gait]\nleg_order = ['FL','FL','HL','HR']\n", "[gait] leg_order"),
    ("[sim]\nphysics_hz = 1200\n", "[sim] physics_hz: 1200.0 must be a whole multiple"),
    ("[loop\n", "not valid TOML"),
])
def test_bad_files_name_the_key(tmp_path, text, needle):
    with pytest.raises(ConfigError) as e:
        config.load(write(tmp_path, text))
    assert needle in str(e.value)


def test_missing_file():
    with pytest.raises(ConfigError, match="no such configuration file"):
        config.load("/nonexistent/rockstep.toml")


def test_override_validates():
    cfg = config.override(config.load(None), loop__clock="wall")
    assert cfg.loop.clock == "wall"
    with pytest.raises(ConfigError, match=r"\[loop\] clock"):
        config.override(cfg, loop__clock="moon")


def test_show_round_trips(tmp_path):
    cfg = config.load(write(tmp_path, "[sim]\nterrain = 'rocks'\nterrain_seed = 3\n"))
    again = config.from_dict(__import__("tomllib").loads(config.to_toml(cfg)))
    assert again == cfg


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "runtime.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)


def test_cli_check_exit_codes(tmp_path):
    good = run_cli("config", "check", str(ROOT / "deploy" / "rockstep.toml"))
    assert good.returncode == 0, good.stderr
    bad = run_cli("config", "check", str(write(tmp_path, "[loop]\nrate_hz = -1\n")))
    assert bad.returncode == 2
    assert "[loop] rate_hz" in bad.stderr


def test_cli_run_bad_config_exits_2_before_sim(tmp_path):
    r = run_cli("run", "--sim", "--config", str(write(tmp_path, "[sim]\nfriction = 9\n")))
    assert r.returncode == 2
    assert "[sim] friction" in r.stderr
    assert "pybullet build time" not in r.stdout + r.stderr   # the simulator was never loaded
