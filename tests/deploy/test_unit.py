"""deploy/rockstep.service and deploy/99-rockstep.rules: directives parsed, and systemd's own check."""
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from runtime import config

ROOT = Path(__file__).resolve().parents[2]
UNIT = ROOT / "deploy" / "rockstep.service"
RULES = ROOT / "deploy" / "99-rockstep.rules"


def parse_unit(text: str) -> dict[str, dict[str, list[str]]]:
    """systemd unit syntax: [Section], Key=value (repeatable), '#' and ';' comments."""
    sections: dict[str, dict[str, list[str]]] = {}
    current = None
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        m = re.fullmatch(r"\[(\w+)\]", line)
        if m:
            current = sections.setdefault(m.group(1), {})
            continue
        assert current is not None and "=" in line, f"not a directive: {raw!r}"
        key, value = line.split("=", 1)
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


def seconds(value: str) -> float:
    m = re.fullmatch(r"(\d+(?:\.\d+)?)\s*(ms|s|min)?", value)
    assert m, value
    return float(m.group(1)) * {"ms": 1e-3, "s": 1.0, "min": 60.0, None: 1.0}[m.group(2)]


@pytest.fixture(scope="module")
def unit():
    return parse_unit(UNIT.read_text())


def test_service_is_notify_with_watchdog_and_restart_limits(unit):
    s, u = unit["Service"], unit["Unit"]
    assert s["Type"] == ["notify"]
    assert seconds(s["WatchdogSec"][0]) > 0
    assert s["Restart"] == ["on-failure"]
    assert "StartLimitBurst" in u and "StartLimitIntervalSec" in u
    assert "2" in s["RestartPreventExitStatus"][0].split()   # a bad config is not retried
    assert "serve" in s["ExecStart"][0] and "--config /etc/rockstep/rockstep.toml" in s["ExecStart"][0]
    assert unit["Install"]["WantedBy"] == ["multi-user.target"]


def test_runs_as_a_dedicated_user_with_rt_limits_instead_of_root(unit):
    s = unit["Service"]
    assert s["User"] == ["rockstep"] and s["User"] != ["root"]
    prio = config.load(None).service.rt_priority
    assert int(s["LimitRTPRIO"][0]) >= prio
    assert s["LimitMEMLOCK"] == ["infinity"]   # mlockall(MCL_FUTURE) under a finite limit fails later
    assert "CPUSchedulingPolicy" not in s      # SCHED_FIFO is for the control thread alone


def test_hardening(unit):
    s = unit["Service"]
    for key, value in [("NoNewPrivileges", "yes"), ("ProtectSystem", "strict"), ("ProtectHome", "yes"),
                       ("PrivateTmp", "yes"), ("DevicePolicy", "closed"), ("StateDirectory", "rockstep")]:
        assert s.get(key) == [value], key
    assert "/dev/rockstep-hub rw" in s["DeviceAllow"]
    assert set(s["RestrictAddressFamilies"][0].split()) == {"AF_UNIX", "AF_CAN", "AF_NETLINK"}
    for key in ("RestrictRealtime", "PrivateDevices", "PrivateNetwork", "MemoryDenyWriteExecute"):
        assert key not in s, f"{key} breaks the robot"


def test_the_unit_says_why_the_robot_breaking_options_are_off():
    text = UNIT.read_text()
    for key in ("RestrictRealtime", "PrivateDevices", "PrivateNetwork"):
        (comment,) = [line for line in text.splitlines() if line.lstrip().startswith("#") and key in line]
        assert len(comment) > len(key) + 20, comment


def test_stop_timeout_covers_sitting_down(unit):
    cfg = config.load(None)
    stop = seconds(unit["Service"]["TimeoutStopSec"][0])
    assert cfg.control.sit_s < cfg.service.stop_timeout_s < stop


def test_udev_rule_symlink_group_mode_and_modemmanager():
    rules = [line for line in RULES.read_text().splitlines() if line.strip() and not line.startswith("#")]
    assert len(rules) == 1
    rule = rules[0]
    assert 'SUBSYSTEM=="tty"' in rule
    assert 'SYMLINK+="rockstep-hub"' in rule
    assert 'GROUP="rockstep"' in rule and 'MODE="0660"' in rule
    assert 'ENV{ID_MM_DEVICE_IGNORE}="1"' in rule
    assert 'TAG+="systemd"' in rule
    assert config.load(None).driver.port == "/dev/rockstep-hub"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_verify(tmp_path):
    # verify checks that ExecStart exists: point it at this checkout's rockstep
    exe = Path(sys.executable).with_name("rockstep")
    if not exe.exists():
        pytest.skip("rockstep entry point not installed next to the interpreter")
    text = UNIT.read_text().replace("/opt/rockstep/venv/bin/rockstep", str(exe))
    (tmp_path / "rockstep.service").write_text(text)
    r = subprocess.run(["systemd-analyze", "verify", "--man=no", str(tmp_path / "rockstep.service")],
                       capture_output=True, text=True, timeout=60)
    problems = [line for line in (r.stdout + r.stderr).splitlines() if "rockstep.service" in line]
    assert r.returncode == 0 and not problems, r.stdout + r.stderr
