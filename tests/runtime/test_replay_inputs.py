"""`rockstep replay` / `report` on bad input: one line naming the problem and exit 2, never a
traceback (issue 17, item 5); and both read the service's own telemetry (item 11)."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from runtime import config
from runtime.cli import main
from runtime.logfiles import MsgpackTelemetry
from runtime.telemetry import TelemetryWriter, frame_record, pack

ROOT = Path(__file__).resolve().parents[2]
K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])


def crossing_log(path, rename=None, **frame_extra):
    """A small crossing log as `rockstep run --log` writes it: config, frames, results, ticks."""
    with TelemetryWriter(path) as w:
        w.put("config", 0.0, config=config.to_dict(config.load(None)), terrain="flat")
        for seq in range(3):
            frame = dict(seq=seq, depth=np.full((24, 32), 0.3, np.float32), left=None, right=None,
                         K=K, T_body_cam=np.eye(4), baseline_m=0.06, pose_guess=np.eye(4), prior=None)
            frame.update(frame_extra)
            if rename and seq == 1:
                frame[rename[1]] = frame.pop(rename[0])
            w.put("frame", 0.5 * seq, **frame)
            w.put("result", 0.5 * seq + 0.25, seq=seq, pose=np.eye(4), accepted=True, stats={})
        for i in range(10):
            w.put("tick", 0.02 * i, phase="stand", lateness_s=1e-5, compute_s=2e-4, est_pos=None,
                  feet=None, stance=None, true_pos=np.zeros(3))
    return path


def bad_inputs(tmp_path) -> dict:
    """Each case: the argv of a command on a bad path or file, and what its one line must name."""
    d = tmp_path
    (d / "c.toml").write_text("[loop]\nrate_hz = 500.0\n")
    (d / "empty.msgpack").write_bytes(b"")
    (d / "random.bin").write_bytes(np.random.default_rng(5).bytes(4096))
    crossing_log(d / "renamed.msgpack", rename=("pose_guess", "pose_gues"))
    (d / "nokind.msgpack").write_bytes(         # intact records (CRC right), one key renamed
        frame_record(0, pack({"kind": "header", "t_s": 0.0, "rockstep_log": 2})) +
        frame_record(1, pack({"kinx": "config", "t_s": 0.0, "config": {}})))
    crossing_log(d / "dtype.msgpack", depth={"__nd__": ["<q9", [2, 2], bytes(32)]})
    (d / "dtype_v1.msgpack").write_bytes(
        pack({"kind": "header", "t_s": 0.0, "rockstep_log": 1}) +
        pack({"kind": "config", "t_s": 0.0, "config": {}}) +
        pack({"kind": "frame", "t_s": 0.0, "depth": np.zeros(3)}).replace(b"<f8", b"<q9"))
    (d / "existing.txt").write_text("not a folder\n")
    (d / "latin1.toml").write_bytes("# tilt limit 35° (Latin-1)\n[control]\nmax_tilt_deg = 35.0\n"
                                    .encode("latin-1"))
    cal = calibration_text()
    for name, value in (("nan", ".nan"), ("quoted", '"320"')):
        (d / f"cal_{name}.yaml").write_text(cal.replace("image_width: 320", f"image_width: {value}"))
        (d / f"cam_{name}.toml").write_text(
            f"[camera]\nkind = 'opencv'\ncalibration = '{d / f'cal_{name}.yaml'}'\ndevice = '0'\n")
    return {
        "replay a missing file": (["replay", str(d / "nope.msgpack")], "no such file"),
        "replay a directory": (["replay", str(d)], "is a directory"),
        "replay a TOML file": (["replay", str(d / "c.toml")], "not a rockstep telemetry log"),
        "replay random bytes": (["replay", str(d / "random.bin")], "not a rockstep telemetry log"),
        "replay an empty file": (["replay", str(d / "empty.msgpack")], "empty telemetry log"),
        "replay a renamed key": (["replay", str(d / "renamed.msgpack")], "has no 'pose_guess'"),
        "replay a renamed kind": (["replay", str(d / "nokind.msgpack")], "has no 'kind'"),
        "replay an unknown dtype": (["replay", str(d / "dtype.msgpack")], "dtype '<q9'"),
        "replay an unknown dtype, version 1": (["replay", str(d / "dtype_v1.msgpack")], "dtype '<q9'"),
        "report on a missing file": (["report", str(d / "nope.msgpack"), "--out", str(d / "r")],
                                     "no such file"),
        "report --out an existing file": (["report", str(d / "renamed.msgpack"), "--out",
                                           str(d / "existing.txt")], "exists and is not a directory"),
        "config not UTF-8": (["config", "check", str(d / "latin1.toml")], "not UTF-8"),
        "calibration image_width .nan": (["config", "check", str(d / "cam_nan.toml")],
                                         "image_width must be a positive whole number"),
        "calibration image_width quoted": (["config", "check", str(d / "cam_quoted.toml")],
                                           "got a string"),
        "run --log a directory": (["run", "--sim", "--duration", "1", "--log", str(d)],
                                  "is a directory"),
        "run --report an existing file": (["run", "--sim", "--duration", "1", "--report",
                                           str(d / "existing.txt")], "exists and is not a directory"),
    }


def calibration_text() -> str:
    import tempfile
    from perception.stereo import StereoCalibration
    c = StereoCalibration(K, np.zeros(5), K, np.zeros(5), np.eye(3), np.array([-0.06, 0, 0]), (320, 240))
    with tempfile.TemporaryDirectory() as t:
        c.save(Path(t) / "c.yaml")
        return (Path(t) / "c.yaml").read_text()




@pytest.fixture
def cases(tmp_path):
    return bad_inputs(tmp_path)


NAMES = ["replay a missing file", "replay a directory", "replay a TOML file", "replay random bytes",
         "replay an empty file",
         "replay a renamed key", "replay a renamed kind", "replay an unknown dtype",
         "replay an unknown dtype, version 1", "report on a missing file",
         "report --out an existing file", "config not UTF-8", "calibration image_width .nan",
         "calibration image_width quoted", "run --log a directory", "run --report an existing file"]


@pytest.mark.parametrize("name", NAMES)
def test_bad_input_is_one_line_and_exit_2(cases, capsys, name):
    argv, needle = cases[name]
    assert main(argv) == 2
    out = capsys.readouterr()
    lines = out.err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in out.err, out.err


def test_bad_input_through_the_installed_command(tmp_path):
    """The same in a subprocess, as a user runs it: exit 2, one line, no traceback."""
    c = bad_inputs(tmp_path)
    for name in ("replay random bytes", "replay an unknown dtype", "config not UTF-8"):
        argv, needle = c[name]
        r = subprocess.run([sys.executable, "-m", "runtime.cli", *argv], cwd=ROOT,
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and needle in r.stderr


def service_log(directory, n=200, files_bytes=8192):
    """Records shaped as `rockstep serve` writes them (runtime/commands/serve.py _on_tick)."""
    t = MsgpackTelemetry(directory, max_bytes=files_bytes, keep=50)
    for i in range(n):
        q_cmd = np.full(12, 0.5)
        mode = "run" if i < n - 20 else "limp"
        t.put({"tick": 10 * i, "mode": mode, "phase": "hold", "q_cmd": q_cmd, "kp": np.full(12, 7.5),
               "tau_ff": np.zeros(12), "t_s": 0.02 * i, "q": q_cmd - (0.01 if i % 2 else 0.03),
               "qd": np.zeros(12), "tau": np.zeros(12), "faults": 0x40 if mode == "limp" else 0})
    t.close()
    return Path(directory) / "telemetry.msgpack"


def test_replay_and_report_read_the_services_telemetry(tmp_path, capsys):
    log = service_log(tmp_path / "state")
    assert len(list((tmp_path / "state").glob("telemetry*.msgpack"))) > 3    # rotated: parts
    assert main(["replay", str(log)]) == 0
    out = capsys.readouterr().out
    assert "200 tick records, ticks 0..1990" in out and "run 90%, limp 10%" in out
    assert "faults seen: DISARMED" in out and "p50 0.0200 rad, max 0.0300 rad" in out
    assert main(["report", str(log), "--out", str(tmp_path / "rep")]) == 0
    md = (tmp_path / "rep" / "summary.md").read_text()
    assert "200 tick records" in md and "| limp | 10.0% |" in md


def test_replay_reports_each_damaged_record_of_a_service_log(tmp_path, capsys):
    log = service_log(tmp_path / "state", n=50, files_bytes=1 << 20)
    data = bytearray(log.read_bytes())
    for k in (3000, 9000):
        data[k] ^= 0x10
    log.write_bytes(bytes(data))
    assert main(["replay", str(log)]) == 0
    out = capsys.readouterr().out
    assert out.count("failed its CRC") + out.count("held no record start") + \
        out.count("impossible length") == 2
    assert "48 tick records" in out


def test_run_log_twice_keeps_two_runs(tmp_path):
    cfg = tmp_path / "flat.toml"
    cfg.write_text("[sim]\nterrain = 'flat'\n[control]\nstand_s = 0.2\n")
    log = tmp_path / "x.msgpack"
    from runtime.telemetry import read_log
    runs = []
    for _ in range(2):
        r = subprocess.run([sys.executable, "-m", "runtime.cli", "run", "--sim", "--clock", "sim",
                            "--perception", "oracle", "--duration", "0.2", "--config", str(cfg),
                            "--log", str(log)], cwd=ROOT, capture_output=True, text=True, timeout=300)
        assert r.returncode in (0, 1), r.stderr
        runs.append(read_log(log).header["run"])
    newest, older = read_log(log), read_log(tmp_path / "x.1.msgpack")
    assert runs[0] != runs[1] and older.header["run"] == runs[0] and newest.header["run"] == runs[1]
    for contents in (newest, older):
        kinds = [r["kind"] for r in contents.records]
        assert kinds.count("config") == 1 and kinds.count("summary") == 1   # one run per file


def test_a_service_log_whose_header_is_damaged_still_reads(tmp_path, capsys):
    log = service_log(tmp_path / "state", n=30, files_bytes=1 << 20)
    data = bytearray(log.read_bytes())
    data[1] ^= 0x04                                     # inside the header's sync word
    log.write_bytes(bytes(data))
    assert main(["replay", str(log)]) == 0
    out = capsys.readouterr().out
    assert "record 0 lost" in out and "30 tick records" in out
