"""`rockstep serve` against the simulated robot, with a notify socket the test owns."""
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from firmware_iface.driver import RobotDriver
from firmware_iface.messages import Fault, RobotState
from runtime import app, config
from runtime.commands.serve import NotReady, wait_for_joints
from runtime.telemetry import read_log
from tests.runtime.test_logfiles import chronological

ROOT = Path(__file__).resolve().parents[2]

FAST = """
[control]
stand_s = 0.4
sit_s = 0.4
[service]
rt_priority = 0       # a shared test machine: no SCHED_FIFO, no locked memory
mlock = false
stop_timeout_s = 3.0
# Other jobs share this machine's two cores and make the loop miss deadlines at random; here the
# watchdog checks liveness only (test_sdnotify covers withholding on missed deadlines).
watchdog_max_miss_ratio = 1.0
telemetry_dir = "{state}"
telemetry_max_bytes = 16384
telemetry_keep = 3
"""


class NotifySocket:
    def __init__(self, path: Path):
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.messages: list[tuple[float, str]] = []

    def collect(self, seconds: float, until=None) -> None:
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            self.sock.settimeout(max(0.001, t_end - time.monotonic()))
            try:
                msg = self.sock.recv(4096).decode()
            except socket.timeout:
                break
            self.messages.append((time.monotonic(), msg))
            if until is not None and until(msg):
                return

    def times(self, field: str) -> list[float]:
        return [t for t, m in self.messages if field in m.split("\n")]

    def close(self):
        self.sock.close()


def start(cfg_path, env_extra, stderr):
    env = {**os.environ, **env_extra}
    return subprocess.Popen([sys.executable, "-m", "runtime.cli", "serve", "--config", str(cfg_path)],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=stderr, text=True)


@pytest.fixture(autouse=True)
def restore_switch_interval():
    # the in-process service shortens the GIL hand-over for the whole process
    before = sys.getswitchinterval()
    yield
    sys.setswitchinterval(before)


@pytest.fixture
def notify(tmp_path):
    n = NotifySocket(tmp_path / "notify")
    yield n
    n.close()


def test_serve_ready_watchdog_and_clean_stop_on_sigterm(tmp_path, notify):
    state = tmp_path / "state"
    cfg = tmp_path / "serve.toml"
    cfg.write_text(FAST.format(state=state))
    log = open(tmp_path / "stderr.txt", "w+")
    p = start(cfg, {"NOTIFY_SOCKET": notify.path, "WATCHDOG_USEC": "1000000"}, log)
    try:
        notify.collect(60.0, until=lambda m: "READY=1" in m.split("\n"))
        assert notify.times("READY=1"), "no READY=1; stderr:\n" + Path(log.name).read_text()
        t_ready = notify.times("READY=1")[0]
        notify.collect(2.2)              # standing up and holding
        p.send_signal(signal.SIGTERM)
        t_term = time.monotonic()
        rc = p.wait(timeout=10)
        t_exit = time.monotonic()
        notify.collect(0.2)
    finally:
        if p.poll() is None:
            p.kill()
    err = Path(log.name).read_text()
    assert rc == 0, err
    assert t_exit - t_term < 3.0 + 1.0, "stop took longer than stop_timeout_s"
    pings = [t for t in notify.times("WATCHDOG=1") if t < t_term]
    # WatchdogSec 1 s x watchdog_fraction 0.5 -> one ping per 0.5 s over 2.2 s
    assert len(pings) >= 3, notify.messages
    assert all(t > t_ready for t in notify.times("WATCHDOG=1")), "WATCHDOG=1 before READY=1"
    assert max(np.diff(pings)) < 1.0, "a gap longer than WatchdogSec would have fired systemd's watchdog"
    assert np.median(np.diff(pings)) == pytest.approx(0.5, abs=0.05)
    status = [m for _, m in notify.messages if m.startswith("STATUS=") and "ticks" in m]
    assert status and "missed" in status[-1] and "read_timeouts" in status[-1]
    assert notify.times("STOPPING=1") and notify.times("STOPPING=1")[0] >= t_term
    assert "sitting down" in err and "limp" in err
    last = json.loads((state / "last-run.json").read_text())
    assert last["phase"] == "done" and last["safety"]["mode"] == "run"
    assert last["realtime"]["SCHED_FIFO"] == "off" and last["watchdog"]["pings"] >= len(pings)
    # the telemetry shows the sequence: rise, hold, then sitting down after the signal
    files = chronological(state)
    assert 2 <= len(files) <= 4 and all(f.stat().st_size <= 16384 + 4096 for f in files)
    records = [r for f in files for r in read_log(f).records]
    phases = [r["phase"] for r in records]
    assert "hold" in phases and "sit" in phases
    assert phases.index("sit") > phases.index("hold")
    hold = [r for r in records if r["phase"] == "hold" and "q" in r]
    err_rad = max(np.abs(np.array(r["q"]) - np.array(r["q_cmd"])).max() for r in hold[5:])
    assert err_rad < 0.05, f"not holding the stand: joint error {err_rad:.3f} rad"


def test_broken_notify_socket_journal_levels_and_a_second_signal(tmp_path):
    """A NOTIFY_SOCKET nobody listens on costs one warning; under journald (JOURNAL_STREAM names
    stderr) lines carry syslog priorities; a second SIGINT goes limp without sitting down."""
    cfg = tmp_path / "serve.toml"
    cfg.write_text(FAST.format(state=tmp_path / "state").replace("sit_s = 0.4", "sit_s = 2.5"))
    log_path = tmp_path / "stderr.txt"
    with open(log_path, "w") as log:
        st = os.fstat(log.fileno())
        p = start(cfg, {"NOTIFY_SOCKET": str(tmp_path / "nobody" / "listens"),
                        "WATCHDOG_USEC": "400000", "JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"}, log)
        try:
            t_end = time.monotonic() + 60
            while "ready:" not in log_path.read_text() and time.monotonic() < t_end and p.poll() is None:
                time.sleep(0.05)
            time.sleep(0.3)
            p.send_signal(signal.SIGINT)
            time.sleep(0.1)
            p.send_signal(signal.SIGINT)
            t_sig = time.monotonic()
            rc = p.wait(timeout=10)
            stop_s = time.monotonic() - t_sig
        finally:
            if p.poll() is None:
                p.kill()
    err = log_path.read_text()
    assert rc == 0, err
    assert "ready:" in err and err.count("sd_notify") == 1
    # a sit would take 2.5 s; a limp stop takes ~1.1 s quiet and 1.7 s at load 10
    assert "going limp now" in err and stop_s < 2.2
    lines = [line for line in err.splitlines() if line.startswith("<")]
    assert any(line.startswith("<6>runtime.commands.serve: ready:") for line in lines)
    assert any(line.startswith("<4>runtime.sdnotify:") for line in lines)


@pytest.mark.parametrize("body, code, words", [
    (None, 2, "no such configuration file"),
    ("[service]\nrt_priority = 200\n", 2, "[service] rt_priority"),
    ("[service]\nloop_cpu = 1\nworker_cpu = 1\n", 2, "worker_cpu"),
    ("[driver]\nkind = 'serial'\nport = '/dev/rockstep-test-no-such-hub'\n", 3, "does not exist"),
    ("[driver]\nkind = 'can'\ncan_interface = 'virtual'\ncan_channel = 'rockstep-test-silent'\n"
     "[service]\nready_timeout_s = 0.5\n", 5, "did not report every joint"),
    ("[service]\nbehaviour = 'walk'\n[perception]\nmode = 'off'\n", 2, "'walk' needs a map"),
    ("[service]\nbehaviour = 'walk'\n[driver]\nkind = 'serial'\n[camera]\nkind = 'opencv'\n", 2,
     "[camera] calibration: kind = 'opencv' needs the stereo calibration YAML"),
    ("[service]\nbehaviour = 'walk'\n[driver]\nkind = 'serial'\n", 2,
     "real robot needs the 'opencv' stereo camera"),
])
def test_bad_input_exits_non_zero_without_ready(tmp_path, notify, body, code, words):
    cfg = tmp_path / "serve.toml"
    if body is not None:
        cfg.write_text(body)
    r = subprocess.run([sys.executable, "-m", "runtime.cli", "serve", "--config", str(cfg)], cwd=ROOT,
                       env={**os.environ, "NOTIFY_SOCKET": notify.path}, capture_output=True,
                       text=True, timeout=60)
    notify.collect(0.1)
    assert r.returncode == code, r.stderr
    assert words in r.stderr
    assert not notify.times("READY=1")


def test_check_validates_like_serve_without_starting(tmp_path):
    good, bad = tmp_path / "good.toml", tmp_path / "bad.toml"
    good.write_text("[driver]\nkind = 'serial'\nport = '/dev/rockstep-test-no-such-hub'\n")
    bad.write_text("[service]\nstop_timeout_s = 1.0\n[control]\nsit_s = 2.0\n")
    cmd = [sys.executable, "-m", "runtime.cli", "serve", "--check", "--config"]
    r = subprocess.run(cmd + [str(good)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "ok for rockstep serve" in r.stdout, r.stderr   # no device needed
    r = subprocess.run(cmd + [str(bad)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "stop_timeout_s" in r.stderr


class SilentJointDriver(RobotDriver):
    """Reports, but the knee of the hind-right leg never answers."""

    def _open(self):
        pass

    def _close(self):
        pass

    def _read(self, timeout_s):
        s = RobotState()
        s.q = 0.5 * (self.limits.q_min + self.limits.q_max)
        s.q[11] = np.nan
        return s

    def _write(self, cmd):
        pass


def test_joints_that_never_report_are_named():
    d = SilentJointDriver().open()
    with pytest.raises(NotReady, match="HR_knee"):
        wait_for_joints(d, timeout_s=0.1)


def test_standup_holds_until_asked_then_sits():
    cfg = config.load(None)
    c = app.build_standup(cfg, hold_s=math.inf)
    assert c.duration_s == math.inf
    period = 0.01
    t = 0.0
    for _ in range(int(10.0 / period)):          # ten seconds, well past a finite hold: still holding
        c.step(None, t)
        t += period
    assert c.phase == "hold" and not c.done
    c.request_sit()
    c.step(None, t)
    assert c.phase == "sit"
    t_sit = t
    while not c.done:
        t += period
        c.step(None, t)
    assert t - t_sit == pytest.approx(cfg.control.sit_s, abs=2 * period)


def test_sit_requested_while_rising_starts_from_the_current_feet():
    cfg = config.load(None)
    c = app.build_standup(cfg, hold_s=math.inf)
    t_mid = c.SETTLE_S + 0.5 * cfg.control.stand_s
    c.step(None, 0.0)
    rising = c.step(None, t_mid).q
    assert c.phase == "rise"
    c.request_sit()
    first = c.step(None, t_mid + 1e-9).q
    assert c.phase == "sit"
    assert np.abs(first - rising).max() < 1e-3      # no jump in the setpoints


def test_sit_requested_at_rest_is_done_at_once():
    c = app.build_standup(config.load(None), hold_s=math.inf)
    c.step(None, 0.0)
    c.request_sit()
    c.step(None, 0.01)
    assert c.done


def test_finite_hold_is_unchanged():
    cfg = config.load(None)
    c = app.build_standup(cfg)
    assert c.duration_s == pytest.approx(c.SETTLE_S + cfg.control.stand_s + cfg.control.hold_s
                                         + cfg.control.sit_s)


# -- the service in-process, against a scripted robot (no simulator) ------------------------------
class ScriptedRobot(RobotDriver):
    """Follows its commands exactly (q = commanded q); `tilt` tips the IMU over (a fall)."""

    def __init__(self):
        super().__init__(read_timeout_s=0.01)
        from control.standup import REST_Q
        self.q = REST_Q.copy()
        self.tilt = False
        self.faults = Fault.NONE
        self.sent: list = []

    def _open(self):
        pass

    def _close(self):
        pass

    def _read(self, timeout_s):
        s = RobotState(t_s=time.perf_counter(), q=self.q.copy(), faults=self.faults)
        if self.tilt:
            s.imu_quat_xyzw = np.array([np.sin(0.5), 0.0, 0.0, np.cos(0.5)])   # 57° roll
        return s

    def _write(self, cmd):
        self.sent.append(cmd)
        self.q = np.array(cmd.q, float)


def run_service(tmp_path, monkeypatch, robot, body="", act=None):
    from runtime.clock import WallClock
    from runtime.commands.serve import Service
    from runtime.sdnotify import Notifier
    monkeypatch.setattr(app, "build_rig", lambda cfg: app.Rig(WallClock(), robot, None))
    cfg = tmp_path / "c.toml"
    cfg.write_text("[control]\nstand_s = 0.3\nsit_s = 2.0\n[service]\nrt_priority = 0\nmlock = false\n"
                   f"loop_cpu = -1\nworker_cpu = -1\ntelemetry_hz = 0\ntelemetry_dir = '{tmp_path}'\n"
                   + body)
    service = Service(Notifier(None))
    box = {}

    def main():
        box["rc"] = service.run(str(cfg))
    t = threading.Thread(target=main)
    t.start()
    assert service.first_tick.wait(10) or not t.is_alive()
    if act is not None:
        act(service)
    t.join(15)
    assert not t.is_alive()
    return box["rc"], service


def test_a_fallen_robot_goes_limp_at_once_on_stop(tmp_path, monkeypatch):
    robot = ScriptedRobot()

    def fall_then_stop(service):
        time.sleep(0.3)
        robot.tilt = True
        time.sleep(0.2)
        assert service.supervisor.mode.value == "limp"
        service.t_stop = time.monotonic()
        service.on_signal(signal.SIGTERM, None)

    rc, service = run_service(tmp_path, monkeypatch, robot, act=fall_then_stop)
    assert rc == 0
    assert time.monotonic() - service.t_stop < 1.0          # no 2 s sit for a robot on its side
    last = robot.sent[-1]
    assert not last.kp.any() and not last.tau_ff.any()     # limp: no stiffness, no torque


def test_a_firmware_fault_ends_the_run_limp_with_exit_6_even_after_a_sigterm(tmp_path, monkeypatch):
    """The hub latches its watchdog: the service leaves run on that tick, sends only limp
    commands, stops pinging systemd's watchdog, records the fault and exits 6 (Restart=on-failure
    re-arms through a fresh start-up), though a SIGTERM came too."""
    from runtime.commands.serve import EXIT_FIRMWARE_FAULT
    from runtime.sdnotify import Heartbeat
    robot = ScriptedRobot()

    def trip(service):
        time.sleep(0.4)
        service.heartbeat = Heartbeat(service.notifier, 1e-3, service.loop.period_s, 1.0)
        time.sleep(0.05)
        pings = service.heartbeat.pings + service.heartbeat.withheld
        service.n_before = len(robot.sent)
        robot.faults = Fault.WATCHDOG | Fault.DISARMED
        service.on_signal(signal.SIGTERM, None)
        time.sleep(0.3)
        service.checks = (pings, service.heartbeat.pings + service.heartbeat.withheld)

    rc, service = run_service(tmp_path, monkeypatch, robot, act=trip)
    assert rc == EXIT_FIRMWARE_FAULT
    sup = service.supervisor
    assert sup.mode.value == "limp" and sup.latched == Fault.WATCHDOG | Fault.DISARMED
    after = robot.sent[service.n_before + 1:]         # one tick may have read before the trip
    assert after and all(not c.kp.any() and not c.tau_ff.any() for c in after)
    before, later = service.checks
    assert later - before <= 1                         # no heartbeat after the fault's tick
    last = json.loads((tmp_path / "last-run.json").read_text())
    assert last["safety"]["mode"] == "limp" and last["safety"]["firmware_fault"] == "WATCHDOG|DISARMED"
    assert "FIRMWARE FAULT WATCHDOG|DISARMED" in service.status_line()


def test_stop_sits_down_then_limp_and_records_the_run(tmp_path, monkeypatch):
    robot = ScriptedRobot()

    def stop(service):
        time.sleep(0.8)
        assert service.controller.phase == "hold"
        service.on_signal(signal.SIGTERM, None)

    rc, service = run_service(tmp_path, monkeypatch, robot, act=stop)
    assert rc == 0 and service.controller.phase == "done"
    from control.standup import REST_Q
    kp = np.array([c.kp.any() for c in robot.sent])
    assert kp[:-1].any() and not robot.sent[-1].kp.any()
    sat = [c for c in robot.sent if c.kp.any()][-1]         # the last stiff command: back at rest
    assert np.abs(sat.q - REST_Q).max() < 0.05
    last = json.loads((tmp_path / "last-run.json").read_text())
    assert last["phase"] == "done" and last["loop"]["ticks"] > 500    # ~1400 at 500 Hz, fewer under load


def test_joints_that_never_report_exit_5_without_moving(tmp_path, monkeypatch):
    from runtime.commands.serve import EXIT_NOT_READY, Service
    from runtime.clock import WallClock
    from runtime.sdnotify import Notifier
    robot = SilentJointDriver()
    monkeypatch.setattr(app, "build_rig", lambda cfg: app.Rig(WallClock(), robot, None))
    cfg = tmp_path / "c.toml"
    cfg.write_text("[service]\nready_timeout_s = 0.2\nrt_priority = 0\nmlock = false\n"
                   "loop_cpu = -1\nworker_cpu = -1\n")
    assert Service(Notifier(None)).run(str(cfg)) == EXIT_NOT_READY
    assert not robot.is_open


WALK = FAST.replace("[service]\n", """[perception]
mode = "onboard"
[camera]
stereo = "ideal"
[fill]
library_terrains = 3
[planner]
goal_x_m = 0.5
[service]
behaviour = "walk"
loop_cpu = -1
worker_cpu = -1
status_period_s = 0.2
""").replace("stop_timeout_s = 3.0", "stop_timeout_s = 8.0").replace("telemetry_max_bytes = 16384",
                                                                     "telemetry_max_bytes = 1048576")


def test_serve_walks_with_the_worker_and_a_stop_mid_walk_settles_then_sits(tmp_path, notify):
    """behaviour = walk: the service crawls with the perception worker; SIGTERM during a swing
    finishes that step, holds loaded on four feet, sits down, goes limp, exits 0."""
    state = tmp_path / "state"
    cfg = tmp_path / "walk.toml"
    cfg.write_text(WALK.format(state=state))
    log = open(tmp_path / "stderr.txt", "w+")
    p = start(cfg, {"NOTIFY_SOCKET": notify.path, "WATCHDOG_USEC": "2000000"}, log)

    def swinging_after_two_steps(msg):
        for line in msg.split("\n"):
            if line.startswith("STATUS=swing, steps "):
                return int(line.split()[2]) >= 2
        return False
    try:
        notify.collect(90.0, until=lambda m: "READY=1" in m.split("\n"))
        assert notify.times("READY=1"), "no READY=1; stderr:\n" + Path(log.name).read_text()
        notify.collect(60.0, until=swinging_after_two_steps)
        assert swinging_after_two_steps(notify.messages[-1][1]), (
            [m for _, m in notify.messages[-5:]], Path(log.name).read_text()[-3000:])
        p.send_signal(signal.SIGTERM)
        t_term = time.monotonic()
        rc = p.wait(timeout=15)
        t_exit = time.monotonic()
    finally:
        if p.poll() is None:
            p.kill()
    err = Path(log.name).read_text()
    assert rc == 0, err[-3000:]
    assert t_exit - t_term < 8.0 + 1.0, "stop took longer than stop_timeout_s"
    assert "finishing the step" in err and "sitting down" in err and "limp" in err
    last = json.loads((state / "last-run.json").read_text())
    w = last["walk"]
    assert last["phase"] == "done" and last["safety"]["mode"] == "run", last
    assert w["stop_phase"] == "swing" and w["steps_at_stop"] >= 2
    assert w["steps_at_sit"] - w["steps_at_stop"] <= 1           # the swing finished, no new step
    assert w["contacts_at_sit"] == [True] * 4                    # settled on four feet
    assert w["perception"]["frames"] >= 2 and w["perception"]["worker_failures"] == 0
    assert w["jit_compiled"] == [] and w["perception"]["worker_jit_compiled"] == []   # warm before the loop
    assert w["estimated_x_m"] > 0.03
    # the telemetry shows the sequence: walking, settling after the signal, sitting, done
    records = [r for f in chronological(state) for r in read_log(f).records]
    phases = [r["phase"] for r in records]
    first = {ph: phases.index(ph) for ph in ("swing", "settle", "sit") if ph in phases}
    assert {"swing", "sit"} <= first.keys() and first["swing"] < first["sit"], set(phases)
    # telemetry is decimated and sheds records when its writer falls behind (a loaded machine):
    # the settle, from last-run.json above, shows in it only when a record fell inside it
    if "settle" in first:
        assert first["swing"] < first["settle"] < first["sit"], set(phases)
        assert set(phases[first["settle"]:first["sit"]]) == {"settle"}
    stiff = [r for r in records if r["phase"] == "sit" and "q" in r]
    assert stiff and max(np.abs(np.array(r["q"]) - np.array(r["q_cmd"])).max() for r in stiff) < 0.3


def test_an_estop_latch_exits_7_which_systemd_does_not_restart(tmp_path, monkeypatch):
    """An e-stop is not re-armed by an unattended restart: exit 7, in the unit's
    RestartPreventExitStatus, where a watchdog latch exits 6 and is restarted."""
    from runtime.commands.serve import EXIT_OPERATOR_FAULT
    robot = ScriptedRobot()

    def estop(service):
        time.sleep(0.4)
        robot.faults = Fault.ESTOP | Fault.DISARMED
        time.sleep(0.3)

    rc, service = run_service(tmp_path, monkeypatch, robot, act=estop)
    assert rc == EXIT_OPERATOR_FAULT == 7
    assert service.supervisor.latched & Fault.ESTOP
    last = json.loads((tmp_path / "last-run.json").read_text())
    assert last["safety"]["firmware_fault"] == "ESTOP|DISARMED"
    unit = (ROOT / "deploy" / "rockstep.service").read_text()
    prevent = next(l for l in unit.splitlines() if l.startswith("RestartPreventExitStatus="))
    assert "7" in prevent.split("=", 1)[1].split() and "6" not in prevent.split("=", 1)[1].split()
