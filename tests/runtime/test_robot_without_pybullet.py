"""The robot's process without the simulator: `serve --check` and the service's start-up on the
serial driver run with pybullet made unimportable and load no sim_backend module; the
Fill-Terrain library comes from a built file ([fill] library_path)."""
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from runtime import config
from runtime.assembly import generated_library, library_file
from tests.runtime.test_config_check import calibration_file

ROOT = Path(__file__).resolve().parents[2]

# pybullet unimportable (an ImportError on `import pybullet`, as where it is not installed); at
# exit the sim_backend modules that were loaded are written to the file in argv[1]
NO_PYBULLET = """
import atexit, sys
sys.modules["pybullet"] = None
out = sys.argv.pop(1)
atexit.register(lambda: open(out, "w").write(
    "\\n".join(sorted(m for m in sys.modules if m.partition(".")[0] == "sim_backend"))))
from runtime.cli import main
sys.exit(main())
"""


def without_pybullet(tmp_path, *args, **kw):
    loaded = tmp_path / "sim_modules.txt"
    r = subprocess.run([sys.executable, "-c", NO_PYBULLET, str(loaded), *args], cwd=ROOT,
                       capture_output=True, text=True, timeout=120, **kw)
    return r, loaded


def test_the_shim_makes_pybullet_unimportable(tmp_path):
    r, loaded = without_pybullet(tmp_path, "terrain", "gen", "--seed", "0",
                                 "--out", str(tmp_path / "t.npz"))
    assert r.returncode != 0 and "pybullet" in r.stderr


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    """The default library, built once into a file by the command the robot's owner runs."""
    out = tmp_path_factory.mktemp("lib") / "library.npz"
    r = subprocess.run([sys.executable, "-m", "runtime.cli", "terrain", "library", "--out",
                        str(out)], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert f"wrote {out}: 10 terrains (seeds 1000..1009" in r.stdout
    return out


def test_the_built_library_is_the_generated_one(library):
    cfg = config.load(None)
    with np.load(library) as a, np.load(generated_library(cfg)) as b:
        assert a.files == b.files and len(a.files) == cfg.fill.library_terrains
        assert all(np.array_equal(a[k], b[k]) for k in a.files)
    cfg = config.override(cfg, fill__library_path=str(library))
    assert library_file(cfg) == library


def walk_config(tmp_path, library_path: str | None) -> Path:
    cal = calibration_file(tmp_path)
    cfg = tmp_path / "robot.toml"
    cfg.write_text("[driver]\nkind = 'serial'\n[camera]\nkind = 'opencv'\n"
                   f"calibration = '{cal}'\ndevice = '0'\nwidth = 320\nheight = 240\n"
                   "[perception]\nmode = 'onboard'\n[service]\nbehaviour = 'walk'\n"
                   + (f"[fill]\nlibrary_path = '{library_path}'\n" if library_path else ""))
    return cfg


def test_serve_check_of_a_walking_serial_robot_without_pybullet(tmp_path, library):
    cfg = walk_config(tmp_path, str(library))
    r, loaded = without_pybullet(tmp_path, "serve", "--check", "--config", str(cfg))
    assert r.returncode == 0 and "ok for rockstep serve" in r.stdout, r.stderr
    assert loaded.read_text() == ""
    r, _ = without_pybullet(tmp_path, "serve", "--check", "--config",
                            str(ROOT / "deploy" / "rockstep.toml"))
    assert r.returncode == 0, r.stderr


@pytest.mark.parametrize("library_path, words", [
    (None, "[fill] library_path: onboard perception on the robot needs a built"),
    ("/nonexistent/rockstep-library.npz", "[fill] library_path: /nonexistent/rockstep-library.npz "
                                          "is not a terrain library file"),
])
def test_a_walking_robot_without_a_library_file_is_a_config_error(tmp_path, library_path, words):
    r, loaded = without_pybullet(tmp_path, "serve", "--check", "--config",
                                 str(walk_config(tmp_path, library_path)))
    assert r.returncode == 2 and words in r.stderr, r.stderr
    assert loaded.read_text() == ""


def test_serial_serve_starts_and_stops_without_pybullet(tmp_path):
    """The service on the emulated hub (pybullet in this process only): ready, standing, SIGTERM,
    a clean exit, and no sim_backend module loaded in the service's process."""
    from tests.integration.test_hil_serial import SERVE_SERIAL, HubThread
    from tests.runtime.test_serve import NotifySocket

    hub = HubThread(tmp_path)
    cfg = tmp_path / "serve.toml"
    cfg.write_text(SERVE_SERIAL.format(port=hub.link, state=tmp_path / "state"))
    loaded = tmp_path / "sim_modules.txt"
    err = open(tmp_path / "stderr.txt", "w+")
    notify = NotifySocket(tmp_path / "notify")
    try:
        p = subprocess.Popen([sys.executable, "-c", NO_PYBULLET, str(loaded), "serve", "--config",
                              str(cfg)], cwd=ROOT, env={**os.environ, "NOTIFY_SOCKET": notify.path},
                             stdout=subprocess.DEVNULL, stderr=err, text=True)
        try:
            notify.collect(90.0, until=lambda m: "READY=1" in m.split("\n"))
            assert notify.times("READY=1"), Path(err.name).read_text()
            notify.collect(0.5)
            p.send_signal(signal.SIGTERM)
            rc = p.wait(timeout=30)
        finally:
            if p.poll() is None:
                p.kill()
                p.wait(10)
    finally:
        notify.close()
        hub.close()
    assert rc == 0, Path(err.name).read_text()
    assert "pybullet" not in Path(err.name).read_text()
    assert loaded.read_text() == ""


def test_pybullet_is_the_sim_extra_only():
    import tomllib
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert not [d for d in project["dependencies"] if d.startswith("pybullet")]
    assert [d for d in project["optional-dependencies"]["sim"] if d.startswith("pybullet")]
    import re
    installs = re.search(r"'\.\[([a-z,]+)\]'", (ROOT / "Makefile").read_text()).group(1)
    assert {"test", "sim", "viz", "cluster"} <= set(installs.split(","))       # make test installs them
    # the viewer is optional too: the robot's base install has no foxglove-sdk
    assert not [d for d in project["dependencies"] if d.startswith("foxglove")]
    # Ray (cluster sweeps) is an extra of the lab, never of the robot's install
    assert not [d for d in project["dependencies"] if d.startswith("ray")]
    assert [d for d in project["optional-dependencies"]["cluster"] if d.startswith("ray")]
