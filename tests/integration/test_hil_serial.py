"""Hardware-in-loop over the serial path: `rockstep firmware-sim --pty` (emulated hub + pybullet)
and `rockstep run --driver serial --port PTY`, as separate processes on a real pty."""
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import serial

from firmware_iface import protocol as P
from firmware_iface.messages import Fault, JointCommand
from firmware_iface.serial_driver import SerialDriver
from runtime import app, config

ROOT = Path(__file__).resolve().parents[2]
SHORT = "[control]\nstand_s = 1.5\nhold_s = 0.5\nsit_s = 1.0\n"


def rockstep(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "runtime.cli", "--log-level", "WARNING", *args],
                            cwd=ROOT, text=True, **kw)


def test_stand_up_through_serial_driver_and_emulated_firmware(tmp_path):
    cfg_file = tmp_path / "short.toml"
    cfg_file.write_text(SHORT)
    emu_report = tmp_path / "emu.json"
    # This test is about standing up through the wire, not the watchdog (tested below): a 0.5 s
    # watchdog keeps a controller that a loaded machine starves for 100 ms from tripping it.
    emu_cfg = tmp_path / "emu.toml"
    emu_cfg.write_text("[driver]\nwatchdog_s = 0.5\n")
    emu = rockstep("firmware-sim", "--pty", "--config", str(emu_cfg), "--report", str(emu_report),
                   "--duration", "90",
                   stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        line = emu.stdout.readline()
        assert line.startswith("pty: "), line + emu.stderr.read()
        pty = line.split()[1]
        run = subprocess.run([sys.executable, "-m", "runtime.cli", "--log-level", "WARNING", "run",
                              "--driver", "serial", "--port", pty, "--config", str(cfg_file),
                              # a tick budget long enough for a slow emulator; the run ends
                              # when the stand-up does
                              "--duration", "40", "--report", str(tmp_path / "run")],
                             cwd=ROOT, capture_output=True, text=True, timeout=120)
    finally:
        emu.send_signal(signal.SIGTERM)
        emu.wait(30)
    assert run.returncode == 0, run.stdout + run.stderr
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    e = json.loads(emu_report.read_text())
    assert s["standup"]["stood"] and s["standup"]["phase"] == "done", e["late_cycles"]
    assert s["standup"]["height_from"] == "leg kinematics"
    assert s["loop"]["clock"] == "wall" and s["driver"]["rejected_commands"] == 0
    dec = s["transport"]["decoder"]
    # the port is opened while the hub streams: at most the one frame cut by the open is bad
    assert dec["ok"] > 1000 and dec["crc_errors"] + dec["cobs_errors"] <= 1, dec
    assert dec["schema_errors"] == 0
    assert s["transport"]["link"]["stale_states"] == 0
    # The emulator's ground truth (evaluation only): the simulated body really stood up.
    assert e["true_body_height_m"]["max"] > 0.8 * 0.14
    assert e["commands"] > 1000 and e["serial"]["decoder"]["crc_errors"] == 0
    assert e["watchdog_trips"] == []          # the run ended with a Disarm, not a dead host
    assert e["faults"] & int(Fault.DISARMED)


def test_cli_errors_name_the_problem(tmp_path):
    def cli(*args):
        return subprocess.run([sys.executable, "-m", "runtime.cli", *args], cwd=ROOT,
                              capture_output=True, text=True, timeout=120)

    r = cli("firmware-sim")
    assert r.returncode == 2 and "--pty" in r.stderr
    r = cli("firmware-sim", "--pty", "--drop", "1.5")
    assert r.returncode == 2 and "drop_p" in r.stderr
    r = cli("run", "--sim", "--driver", "serial")
    assert r.returncode == 2 and "contradict" in r.stderr
    r = cli("run", "--driver", "serial", "--port", str(tmp_path / "no-such-port"))
    assert r.returncode == 1 and "cannot open" in r.stderr
    r = cli("run", "--driver", "serial", "--port", "x", "--clock", "sim")
    assert r.returncode == 2 and "lockstep" in r.stderr


class HubThread:
    def __init__(self, tmp_path, **driver_keys):
        cfg = config.override(config.load(None), **{f"driver__{k}": v for k, v in driver_keys.items()})
        self.emu = app.build_emulator(cfg, pty_link=str(tmp_path / "hub"))
        self.link = str(tmp_path / "hub")
        self.t = threading.Thread(target=self.emu.run, daemon=True)
        self.t.start()

    def close(self):
        self.emu.stop()
        self.t.join(5)
        self.emu.close()


def wait_for(cond, timeout_s):
    t_end = time.perf_counter() + timeout_s
    while time.perf_counter() < t_end:
        if cond():
            return True
        time.sleep(0.01)
    return False


def _start_and_kill(tmp_path):
    """Hub in this process, controller in its own; kill -9 the controller mid-stand. None when
    the watchdog already tripped before the kill (a controller starved for 100 ms by a
    loaded machine: the firmware did its job, but this attempt cannot test the kill)."""
    tmp_path.mkdir()
    cfg_file = tmp_path / "long.toml"
    cfg_file.write_text("[control]\nhold_s = 30.0\n")
    hub = HubThread(tmp_path)
    core = hub.emu.core
    ctl = rockstep("run", "--driver", "serial", "--port", hub.link, "--config", str(cfg_file),
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        assert wait_for(lambda: core.commands > 600 or core.trips, 30), "controller never commanded"
        if core.trips or not core.armed.all():
            hub.close()
            return None
        os.kill(ctl.pid, signal.SIGKILL)
        ctl.wait(10)
        return hub
    except BaseException:
        hub.close()
        raise
    finally:
        if ctl.poll() is None:
            ctl.kill()
            ctl.wait(10)


def test_controller_kill_9_torque_off_within_watchdog_and_latched_until_rearm(tmp_path):
    for attempt in range(3):
        hub = _start_and_kill(tmp_path / f"attempt{attempt}")
        if hub is not None:
            break
        print(f"attempt {attempt}: watchdog tripped before the kill (machine too loaded)")
    else:
        pytest.fail("the controller could not keep the 100 ms watchdog fed in 3 attempts")
    core, world = hub.emu.core, hub.emu.world
    try:
        assert wait_for(lambda: core.trips, 2.0)
        time.sleep(0.3)
        trip, = core.trips
        cycle = hub.emu.cycle_s
        # It tripped in the first firmware cycle past the deadline, watchdog + one cycle at most
        # (plus whatever the scheduler made that cycle late by, reported below).
        assert trip["previous_cycle_t_s"] < trip["last_command_t_s"] + core.watchdog_s
        assert core.watchdog_s <= trip["latency_s"]
        late = trip["t_s"] - trip["previous_cycle_t_s"] - cycle
        assert trip["latency_s"] <= core.watchdog_s + cycle + max(late, 0.0) + 1e-6
        print(f"watchdog trip {trip['latency_s'] * 1e3:.2f} ms after the last command "
              f"(watchdog {core.watchdog_s * 1e3:.0f} ms, cycle {cycle * 1e3:.1f} ms)")
        assert not core.armed.any() and core.faults & Fault.WATCHDOG
        assert np.all(world.kp == 0) and np.all(world.tau_ff == 0)
        assert np.allclose(world.kd, core.damping_kd)
        # A new host: commands without an Arm are ignored, the fault stays latched.
        d = SerialDriver(hub.link, read_timeout_s=0.1).open()
        try:
            s = d.read()
            assert s.faults & Fault.WATCHDOG and s.faults & Fault.DISARMED
            raw = serial.Serial(hub.link, timeout=0)
            n = core.commands
            cmd = JointCommand(q=np.clip(s.q, d.limits.q_min, d.limits.q_max),
                               kp=np.full(12, 7.5), kd=np.full(12, 0.3))
            for k in range(50):
                raw.write(P.encode(cmd, 1000 + k))
                time.sleep(0.004)
            raw.close()
            assert wait_for(lambda: core.commands >= n + 50, 2.0)
            assert not core.armed.any() and np.all(world.kp == 0)
            assert d.read().faults & Fault.WATCHDOG
            d.arm()
            s = d.read()
            # (COMMS may be set: opening the second port flushed a partial frame.)
            assert not s.faults & (Fault.WATCHDOG | Fault.DISARMED) and core.armed.all()
        finally:
            d.close()
    finally:
        hub.close()


SERVE_SERIAL = """
[driver]
kind = "serial"
port = "{port}"
[control]
stand_s = 0.5
sit_s = 0.5
[service]
rt_priority = 0
mlock = false
loop_cpu = -1
worker_cpu = -1
stop_timeout_s = 3.0
watchdog_max_miss_ratio = 1.0
telemetry_hz = 0
telemetry_dir = "{state}"
"""


def _serve_then_stall(tmp_path, notify):
    """`rockstep serve` on the emulated hub; SIGSTOP it for 0.3 s once it stands, then SIGCONT
    and SIGTERM at once. None when the test is inconclusive: the hub's watchdog tripped before
    the stall (a controller starved by a loaded machine), or never during it (a starved hub)."""
    tmp_path.mkdir()
    hub = HubThread(tmp_path)
    state = tmp_path / "state"
    cfg = tmp_path / "serve.toml"
    cfg.write_text(SERVE_SERIAL.format(port=hub.link, state=state))
    err = open(tmp_path / "stderr.txt", "w+")
    env = {**os.environ, "NOTIFY_SOCKET": notify.path, "WATCHDOG_USEC": "2000000"}
    p = subprocess.Popen([sys.executable, "-m", "runtime.cli", "serve", "--config", str(cfg)],
                         cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=err, text=True)
    try:
        notify.collect(90.0, until=lambda m: "READY=1" in m.split("\n"))
        assert notify.times("READY=1"), Path(err.name).read_text()
        notify.collect(1.0)                     # standing up
        if hub.emu.core.trips or p.poll() is not None:
            return None
        n_before = len(notify.messages)
        os.kill(p.pid, signal.SIGSTOP)
        time.sleep(0.3)
        os.kill(p.pid, signal.SIGCONT)
        os.kill(p.pid, signal.SIGTERM)          # an operator's stop right after: still no exit 0
        t_cont = time.monotonic()
        rc = p.wait(timeout=15)
        exit_s = time.monotonic() - t_cont
        notify.collect(0.3)
        if not hub.emu.core.trips:
            # The hub's own thread was starved through the whole stall and read the resumed
            # commands before it looked at its watchdog: no trip, nothing for the host to see.
            print(f"no watchdog trip during the stall (hub thread starved); serve exited {rc}")
            return None
        return hub, rc, exit_s, notify.messages[n_before:], state, Path(err.name).read_text()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(10)
        hub.close()


def test_serve_stalled_past_the_hub_watchdog_goes_limp_records_the_fault_and_exits_6(tmp_path):
    """Before: the supervisor stayed in run, STATUS said 'safety run', WATCHDOG=1 kept flowing,
    SIGTERM exited 0 and last-run.json said run, while the hub ignored every command."""
    from tests.runtime.test_serve import NotifySocket
    from runtime.commands.serve import EXIT_FIRMWARE_FAULT
    for attempt in range(3):
        notify = NotifySocket(tmp_path / f"notify{attempt}")
        try:
            out = _serve_then_stall(tmp_path / f"attempt{attempt}", notify)
        finally:
            notify.close()
        if out is not None:
            break
        print(f"attempt {attempt}: inconclusive (machine too loaded), again")
    else:
        pytest.fail("in 3 attempts serve could not keep the 100 ms watchdog fed up to the stall, "
                    "or the hub never tripped during it")
    hub, rc, exit_s, after, state, err = out
    core = hub.emu.core
    assert rc == EXIT_FIRMWARE_FAULT, err[-3000:]
    assert len(core.trips) == 1 and core.trips[0]["latency_s"] >= core.watchdog_s
    # nothing the host sent after the trip reached the servo as a command (before: 2 500+); the
    # stall's backlog is decoded P.FEED_FRAMES frames a read, so a tick or two pass before the
    # report is read
    assert core.ignored_disarmed <= 3, core.ignored_disarmed
    fields = [f for _, m in after for f in m.split("\n")]
    assert "WATCHDOG=1" not in fields                     # systemd is never told all is well
    status = [f for f in fields if f.startswith("STATUS=FIRMWARE FAULT WATCHDOG")]
    assert status and "a restart re-arms" in status[-1], fields
    last = json.loads((state / "last-run.json").read_text())
    assert last["safety"]["mode"] == "limp", last["safety"]
    assert last["safety"]["firmware_fault"].startswith("WATCHDOG|DISARMED")
    assert last["driver"]["firmware_faults"] == 1
    assert "firmware fault" in err and exit_s < 5.0
    print(f"exit {rc} {exit_s:.2f} s after SIGCONT; trip {core.trips[0]['latency_s'] * 1e3:.0f} ms "
          f"after the last command; {core.ignored_disarmed} commands ignored by the hub")


def test_ctrl_c_on_run_driver_serial_sits_down_goes_limp_and_exits_0(tmp_path):
    """Before: SIGINT raised KeyboardInterrupt in the loop; the driver closed with a Disarm at
    once (the robot dropped) and a traceback was printed."""
    hub = HubThread(tmp_path, watchdog_s=0.5)     # the sit, not a starved loop, is tested here
    hub.emu.truth_every = 10
    cfg_file = tmp_path / "long.toml"
    cfg_file.write_text("[control]\nstand_s = 1.0\nhold_s = 30.0\nsit_s = 1.0\n")
    core = hub.emu.core
    ctl = subprocess.Popen([sys.executable, "-m", "runtime.cli", "run", "--driver", "serial",
                            "--port", hub.link, "--config", str(cfg_file)], cwd=ROOT, text=True,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        # standing: the true body height (evaluation only) near the target
        assert wait_for(lambda: hub.emu.truth and hub.emu.truth[-1][1] > 0.8 * 0.14, 60), \
            "never stood up"
        time.sleep(0.3)
        n0 = core.commands
        t_int, t_sim = time.perf_counter(), hub.emu.world.t
        ctl.send_signal(signal.SIGINT)
        out, err = ctl.communicate(timeout=20)
    finally:
        if ctl.poll() is None:
            ctl.kill()
            ctl.wait(10)
        hub.close()
    assert ctl.returncode == 0, out + err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert "SIGINT: sitting down" in err and "stop    SIGINT: sat down, then limp" in out
    disarm = [e for e in core.events if e.what == "disarm"]
    assert disarm and disarm[-1].t_s - t_int >= 0.8, "disarmed before sitting down"
    assert core.commands - n0 >= 0.8 * 500 * 1.0          # it kept commanding through the sit
    assert core.trips == [] and np.all(core.kp == 0)      # the last command was limp
    late = [z for t, z in hub.emu.truth if t_sim + 0.2 <= t <= t_sim + 0.3]
    assert late and min(late) > 0.1, late                 # not dropped: lowered
