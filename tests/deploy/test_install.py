"""deploy/install.sh: dry run, a staged install into a temporary root, and idempotence."""
import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "deploy" / "install.sh"


def install(*args, env=None):
    return subprocess.run(["bash", str(SCRIPT), *args], capture_output=True, text=True, timeout=120,
                          env={**os.environ, **(env or {})})


def test_dry_run_prints_every_step_and_changes_nothing(tmp_path):
    r = install("--dry-run", "--root", str(tmp_path))
    assert r.returncode == 0, r.stderr
    assert list(tmp_path.iterdir()) == []
    out = r.stdout
    for what in ("sysusers.d/rockstep.conf", "-m venv", "pip install", "/etc/rockstep/rockstep.toml",
                 "/etc/systemd/system/rockstep.service", "/etc/udev/rules.d/99-rockstep.rules"):
        assert what in out, what
    assert str(tmp_path) + "/opt/rockstep/venv" in out
    # the robot's install: rockstep without extras (no simulator, so no pybullet)
    pip = [line for line in out.splitlines() if "pip install" in line]
    assert len(pip) == 1 and "[" not in pip[0] and pip[0].endswith("/src"), pip


def test_dry_run_on_this_machine_changes_nothing():
    r = install("--dry-run")
    assert r.returncode == 0, r.stderr
    assert "+ python3 -m venv /opt/rockstep/venv" in r.stdout or "venv /opt/rockstep/venv exists" in r.stdout
    assert "dry run" in r.stdout


def test_unknown_option_is_refused():
    r = install("--frobnicate")
    assert r.returncode == 2 and "unknown option" in r.stderr


@pytest.mark.skipif(shutil.which("systemd-sysusers") is None and shutil.which("useradd") is None,
                    reason="no systemd-sysusers or useradd")
@pytest.mark.skipif(os.geteuid() != 0, reason="creating a user, even in a staged root, needs root")
def test_staged_install_is_complete_and_idempotent(tmp_path):
    r = install("--root", str(tmp_path), "--skip-venv")
    assert r.returncode == 0, r.stdout + r.stderr
    for rel in ("etc/systemd/system/rockstep.service", "etc/udev/rules.d/99-rockstep.rules",
                "etc/rockstep/rockstep.toml", "etc/rockstep/rockstep.toml.example",
                "usr/lib/sysusers.d/rockstep.conf", "opt/rockstep/README.md"):
        assert (tmp_path / rel).is_file(), rel
    assert (tmp_path / "etc/systemd/system/rockstep.service").read_bytes() == \
        (ROOT / "deploy/rockstep.service").read_bytes()
    passwd = (tmp_path / "etc/passwd").read_text()
    assert passwd.startswith("rockstep:") and "nologin" in passwd
    # an edited live config survives a re-run; everything else is reported unchanged
    live = tmp_path / "etc/rockstep/rockstep.toml"
    live.write_text("[driver]\nkind = 'serial'\n")
    before = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*") if p.is_file()}
    r2 = install("--root", str(tmp_path), "--skip-venv")
    assert r2.returncode == 0, r2.stderr
    assert "+ " not in r2.stdout, "a second run must change nothing:\n" + r2.stdout
    assert r2.stdout.count("unchanged") == 5 and "user rockstep exists" in r2.stdout
    assert live.read_text() == "[driver]\nkind = 'serial'\n"
    assert before == {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*") if p.is_file()}
