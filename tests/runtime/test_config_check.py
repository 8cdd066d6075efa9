"""`config check` and `serve --check` reject what the robot would fail on after start-up (issue
17, item 10), naming the key, exit 2; and a file with several errors reports them all at once."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from perception.stereo import StereoCalibration
from runtime import config, rt
from runtime.cli import main
from runtime.commands.serve import load_config
from runtime.config import ConfigError

ROOT = Path(__file__).resolve().parents[2]
K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])


def calibration_file(tmp_path, R=np.eye(3), T=(-0.06, 0.0, 0.0)) -> Path:
    """A calibration file as `rockstep calibrate` writes it, with R and T as given (the
    constructor's checks bypassed, as a hand-edited or foreign file would)."""
    good = StereoCalibration(K, np.zeros(5), K, np.zeros(5), np.eye(3), np.array([-0.06, 0, 0]),
                             (320, 240))
    good.R, good.T = np.asarray(R, float), np.asarray(T, float).reshape(3, 1)
    path = tmp_path / "stereo.yaml"
    good.save(path)
    return path


def camera(path) -> str:
    return (f"[driver]\nkind = 'serial'\n[camera]\nkind = 'opencv'\ncalibration = '{path}'\n"
            "device = '0'\nwidth = 320\nheight = 240\n")


CASES = {
    "kp negative": ("[control]\nkp = [-1.0, 7.5, 6.7]\n", "[control] kp"),
    "kp 1e6": ("[control]\nkp = [1e6, 7.5, 6.7]\n", "[control] kp"),
    "kd negative": ("[control]\nkd = [0.32, -0.32, 0.32]\n", "[control] kd"),
    "kd 1e6": ("[control]\nkd = [0.32, 0.32, 1e6]\n", "[control] kd"),
    "duplicate can_joint_ids": ("[driver]\nkind = 'can'\ncan_joint_ids = [1, 2, 3, 4, 5, 6, 7, 8, "
                                "9, 10, 11, 1]\n", "[driver] can_joint_ids: CAN id 1 (0x1) appears twice"),
    "joint id on the imu": ("[driver]\ncan_joint_ids = [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 49]\n",
                            "[driver] can_imu_id: CAN id 49 (0x31) appears also in [driver] can_joint_ids"),
    "reversed map_x_m": ("[perception]\nmap_x_m = [1.95, -0.45]\n", "[perception] map_x_m"),
    "stop_timeout_s beyond TimeoutStopSec": ("[service]\nstop_timeout_s = 9.5\n",
                                             "[service] stop_timeout_s: 9.5 s"),
    "500 Hz at 1 Mbaud": ("[driver]\nkind = 'serial'\nbaud = 1000000\n", "[driver] baud: 1000000"),
    "2 kHz at 115200 baud": ("[loop]\nrate_hz = 2000.0\n[sim]\nphysics_hz = 2000.0\n[driver]\n"
                             "kind = 'serial'\nbaud = 115200\n", "[driver] baud: 115200"),
    "R diag(2, 0.5, 1)": ("R", "R is not a rotation"),
    "T in millimetres": ("T", "T must be in metres"),
}


def case_file(tmp_path, name) -> tuple[Path, str]:
    text, needle = CASES[name]
    if text == "R":
        text = camera(calibration_file(tmp_path, R=np.diag([2.0, 0.5, 1.0])))
    elif text == "T":
        text = camera(calibration_file(tmp_path, T=(-60.0, 0.0, 0.0)))
    p = tmp_path / "c.toml"
    p.write_text(text)
    return p, needle


@pytest.mark.parametrize("name", list(CASES))
def test_config_check_and_serve_check_reject(tmp_path, capsys, name):
    path, needle = case_file(tmp_path, name)
    assert main(["config", "check", str(path)]) == 2
    err = capsys.readouterr().err
    assert needle in err and len(err.strip().splitlines()) == 1, err
    with pytest.raises(ConfigError, match=".*".join(map(__import__("re").escape, needle.split()))):
        load_config(str(path))             # what `serve --check` runs


def test_sensible_values_pass(tmp_path, capsys):
    ok = [("[control]\nkp = [0.5, 20.0, 50.0]\nkd = [0.01, 0.32, 2.0]\n"),
          ("[driver]\nkind = 'serial'\n"),                  # 500 Hz at the default 2 Mbaud
          ("[loop]\nrate_hz = 100.0\n[driver]\nkind = 'serial'\nbaud = 1000000\ntelemetry_hz = 100.0\n"),
          ("[service]\nstop_timeout_s = 9.0\n"),
          (camera(calibration_file(tmp_path)))]
    for text in ok:
        p = tmp_path / "ok.toml"
        p.write_text(text)
        assert main(["config", "check", str(p)]) == 0, capsys.readouterr().err
        load_config(str(p))


def test_serve_check_cli_names_the_key_and_exits_2(tmp_path):
    path, needle = case_file(tmp_path, "500 Hz at 1 Mbaud")
    r = subprocess.run([sys.executable, "-m", "runtime.cli", "serve", "--check", "--config", str(path)],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_the_stop_timeout_follows_the_installed_unit_and_its_drop_ins(tmp_path):
    unit = tmp_path / "rockstep.service"
    unit.write_text("[Service]\nType=notify\nTimeoutStopSec=1min 30s\n")
    svc = config.override(config.load(None), service__stop_timeout_s=60.0).service
    rt.check_config(svc, unit_paths=[unit])
    (tmp_path / "rockstep.service.d").mkdir()
    (tmp_path / "rockstep.service.d" / "short.conf").write_text("[Service]\nTimeoutStopSec=20s\n")
    with pytest.raises(ConfigError, match=r"TimeoutStopSec=20s"):
        rt.check_config(svc, unit_paths=[unit])
    rt.check_config(svc, unit_paths=[tmp_path / "none.service"])     # no unit: nothing to compare


def test_several_errors_are_reported_at_once(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("[loop]\nrate_hz = 5\n[control]\nkp = [1e6, 7.5, 6.7]\n[sim]\nfriction = 9\n")
    with pytest.raises(ConfigError) as e:
        config.load(p)
    msg = str(e.value)
    assert msg.count("\n") == 0 and "3 errors" in msg
    for key in ("[loop] rate_hz", "[control] kp", "[sim] friction"):
        assert key in msg
    p.write_text("[perception]\nmap_x_m = [1.0, 0.0]\nmap_y_m = [0.5, -0.5]\n")
    with pytest.raises(ConfigError, match=r"2 errors.*map_x_m.*map_y_m"):
        config.load(p)


def test_link_budget_frame_sizes_match_the_protocol():
    from cobs import cobs

    from firmware_iface import protocol
    from firmware_iface.messages import Fault, JointCommand, RobotState

    def worst(msg):
        n = len(protocol.encode_payload(msg)) + protocol.TRAILER.size
        assert len(protocol.encode(msg, 0)) <= cobs.max_encoded_length(n) + 1
        return cobs.max_encoded_length(n) + 1
    assert config.COMMAND_FRAME_B == worst(JointCommand.limp(np.zeros(12)))
    state = RobotState(t_s=1e6, imu_quat_xyzw=np.array([0, 0, 0, 1.0]), faults=Fault(0xFE))
    assert config.STATE_FRAME_B == worst(state)
