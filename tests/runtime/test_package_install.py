"""`pip install .` without extras gives a robot install: the package as pip builds it (from a copy
of the sources, into a directory of its own, with `--no-deps`: the dependencies are those of this
venv, so the test needs no index for them) runs `rockstep config check`, `rockstep serve --help`
and `rockstep serve --check` on a serial-driver configuration with pybullet unimportable, and
loads no simulator module.

A fresh venv with every dependency from the index would take minutes; pybullet made unimportable
in this venv stands for a venv without it. Building the package needs its build requirements
(setuptools, wheel) from the index: without the index the test is skipped, naming why."""
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("firmware_iface", "runtime", "perception", "control", "sim_backend")

# argv[1]: the install directory; argv[2]: a file for the modules loaded from it; the rest: the
# command line of the `rockstep` entry point ([project.scripts] rockstep = runtime.cli:main)
INSTALLED = """
import atexit, sys
site, out = sys.argv[1], sys.argv[2]
del sys.argv[1:3]
sys.path.insert(0, site)
sys.modules["pybullet"] = None          # as where it is not installed
def record():
    mods = {n: getattr(m, "__file__", None) or "" for n, m in list(sys.modules.items()) if m}
    ours = sorted(n for n in mods if n.partition(".")[0] in %r)
    with open(out, "w") as f:
        f.write("\\n".join(f"{n} {mods[n]}" for n in ours))
atexit.register(record)
from runtime.cli import main
sys.exit(main())
""" % (PACKAGES,)


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("install")
    src = tmp / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy2(ROOT / name, src / name)
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, src / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    site = tmp / "site"
    r = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--quiet",
                        "--disable-pip-version-check", "--target", str(site), str(src)],
                       capture_output=True, text=True, timeout=600)
    if r.returncode != 0:
        text = r.stderr + r.stdout
        if any(w in text for w in ("Could not find a version", "No matching distribution",
                                   "NewConnectionError", "Temporary failure in name resolution",
                                   "Network is unreachable")):
            pytest.skip("pip could not fetch the build requirements (setuptools, wheel) from "
                        "the index")
        pytest.fail(f"pip install . failed:\n{text[-3000:]}")
    return site


def rockstep(site: Path, tmp_path: Path, *args):
    loaded = tmp_path / "loaded.txt"
    r = subprocess.run([sys.executable, "-I", "-c", INSTALLED, str(site), str(loaded), *args],
                       cwd=tmp_path, capture_output=True, text=True, timeout=300)
    mods = dict(line.split(" ", 1) for line in loaded.read_text().splitlines()) \
        if loaded.exists() else {}
    return r, mods


def serial_config(tmp_path: Path) -> Path:
    text = (ROOT / "deploy" / "rockstep.toml").read_text()
    start = text.index("[driver]")
    end = text.index("\n[", start + 1)
    section = text[start:end]
    assert 'kind = "sim"' in section
    cfg = tmp_path / "robot.toml"
    cfg.write_text(text[:start] + section.replace('kind = "sim"', 'kind = "serial"', 1) + text[end:])
    return cfg


def test_the_install_holds_the_packages_and_no_extra(installed):
    assert all((installed / pkg / "__init__.py").exists() for pkg in PACKAGES)
    meta = next(installed.glob("rockstep-*.dist-info")) / "METADATA"
    requires = [line for line in meta.read_text().splitlines() if line.startswith("Requires-Dist")]
    plain = [r for r in requires if "extra ==" not in r]
    assert not any("pybullet" in r for r in plain), plain
    assert any("pybullet" in r and 'extra == "sim"' in r for r in requires), requires


def test_the_installed_robot_checks_its_config_without_pybullet(installed, tmp_path):
    cfg = serial_config(tmp_path)
    r, mods = rockstep(installed, tmp_path, "config", "check", str(cfg))
    assert r.returncode == 0, r.stderr
    assert mods and all(path.startswith(str(installed)) for path in mods.values() if path), mods
    r, mods = rockstep(installed, tmp_path, "serve", "--help")
    assert r.returncode == 0 and "--check" in r.stdout, r.stderr
    r, mods = rockstep(installed, tmp_path, "serve", "--check", "--config", str(cfg))
    assert r.returncode == 0, r.stderr
    assert "ok for rockstep serve" in r.stdout
    assert "runtime.commands.serve" in mods
    assert [m for m in mods if m.partition(".")[0] == "sim_backend"] == []
    assert [m for m in mods if ".lab" in m] == []
