"""`rockstep firmware-sim`: the emulated motor hub in front of the pybullet robot.

`--pty` prints the pty path; `rockstep run --driver serial --port PATH` then drives the
simulated robot through the real serial path (the hardware-in-loop bench). Link faults can be
injected; the emulator's safety events and link counters go to stdout (and --report) at exit.

`--fuzz-s S` is the emulator's own endurance run: a host thread in this process opens the pty
with SerialDriver and streams random hostile commands for S seconds (every one clamped to the
joint limits, so the host's checks pass it; re-arming after each watchdog trip). The run passes
when the emulator never stopped; its saturation counters say how often the physics gave readings
beyond what the wire carries.
"""
from __future__ import annotations

import argparse
import collections
import json
import logging
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

from runtime import app, config

log = logging.getLogger(__name__)


def register(sub) -> None:
    p = sub.add_parser("firmware-sim", help="emulated robot firmware on a pty (hardware-in-loop bench)")
    p.add_argument("--pty", action="store_true", help="serve the serial protocol on a new pty")
    p.add_argument("--can", metavar="CHANNEL",
                   help="also serve the MIT-mode actuator nodes on this CAN channel "
                        "([driver] can_interface; socketcan vcan0 for a cross-process bench)")
    p.add_argument("--link", metavar="PATH",
                   help="also keep a symlink at PATH to the current pty (stable across --unplug); "
                        "PATH must be absent or a link an emulator made")
    p.add_argument("--config", help="TOML configuration file ([driver] watchdog_s, fault_action ...)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("--report", metavar="FILE", help="write the emulator summary as JSON at exit")
    p.add_argument("--drop", type=float, default=0.0, metavar="P", help="drop frames with probability P")
    p.add_argument("--duplicate", type=float, default=0.0, metavar="P", help="send frames twice")
    p.add_argument("--corrupt", type=float, default=0.0, metavar="P", help="flip bits in frames")
    p.add_argument("--delay-ms", type=float, default=0.0, metavar="MS", help="hold outgoing frames")
    p.add_argument("--unplug-at", type=float, metavar="S", help="close the pty S seconds after start")
    p.add_argument("--unplug-s", type=float, default=1.0, metavar="S", help="... for this long")
    p.add_argument("--seed", type=int, default=0, help="fault injection (and --fuzz-s) random seed")
    p.add_argument("--fuzz-s", type=float, metavar="S",
                   help="endurance run: drive the emulator (needs --pty) for S seconds with random "
                        "hostile commands clamped to the joint limits, from a SerialDriver in this "
                        "process; exit 1 if the emulator stops; saturation counts in the summary")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if not args.pty and not args.can:
        raise config.ConfigError("firmware-sim: choose a transport (--pty and/or --can CHANNEL)")
    from sim_backend.firmware_emu import FaultInjection, check_link_path

    if args.duration is not None and not args.duration > 0:
        raise config.ConfigError(f"--duration: must be > 0 seconds, got {args.duration}")
    if args.fuzz_s is not None:
        if not args.fuzz_s > 0:
            raise config.ConfigError(f"--fuzz-s: must be > 0 seconds, got {args.fuzz_s}")
        if not args.pty or args.duration is not None or args.unplug_at is not None:
            raise config.ConfigError("--fuzz-s: needs --pty, and takes neither --duration nor "
                                     "--unplug-at")
    if args.link:
        try:
            check_link_path(args.link)
        except FileExistsError as e:
            raise config.ConfigError(f"firmware-sim {e}") from None
    cfg = config.load(args.config)
    try:
        faults = FaultInjection(drop_p=args.drop, duplicate_p=args.duplicate,
                                corrupt_p=args.corrupt, delay_s=args.delay_ms * 1e-3,
                                seed=args.seed)
    except ValueError as e:
        raise config.ConfigError(f"firmware-sim: {e}") from None
    bus = None
    if args.can:
        try:
            import can
            bus = can.Bus(interface=cfg.driver.can_interface, channel=args.can,
                          receive_own_messages=False)
        except Exception as e:  # python-can raises backend-specific errors for a missing bus
            raise config.ConfigError(f"firmware-sim --can {args.can}: cannot open "
                                     f"{cfg.driver.can_interface} bus: {e}") from None
    emu = app.build_emulator(cfg, pty_link=args.link, serial=args.pty, can_bus=bus, faults=faults)
    emu.truth_every = 50

    def on_signal(signum, frame):
        emu.stop()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    if emu.serial is not None:
        print(f"pty: {emu.serial.link.path}", flush=True)
    if args.link:
        print(f"link: {args.link}", flush=True)
    if emu.can is not None:
        print(f"can: {cfg.driver.can_interface} {args.can}", flush=True)
    if args.fuzz_s is not None:
        return _fuzz_and_report(emu, args)
    try:
        emu.run(duration_s=args.duration, unplug_at=args.unplug_at, unplug_s=args.unplug_s)
    finally:
        emu.stop()
        summary = emu.summary()
        emu.close()
        text = json.dumps(summary, indent=2, default=float)
        if args.report:
            Path(args.report).parent.mkdir(parents=True, exist_ok=True)
            Path(args.report).write_text(text + "\n")
        print(f"firmware-sim: {summary['cycles']} cycles ({summary['late_cycles']} late), "
              f"{summary['commands']} commands, {len(summary['watchdog_trips'])} watchdog trips, "
              f"faults {summary['faults']:#x}", file=sys.stderr)
    return 0


def _fuzz_and_report(emu, args) -> int:
    try:
        result = fuzz(emu, args.fuzz_s, seed=args.seed)
    finally:
        summary = emu.summary()
        emu.close()
    summary["fuzz"] = result
    if args.report:
        Path(args.report).parent.mkdir(parents=True, exist_ok=True)
        Path(args.report).write_text(json.dumps(summary, indent=2, default=float) + "\n")
    sat = summary["serial"]["saturated"]
    print(f"firmware-sim fuzz: {result['elapsed_s']:.0f} s, emulator "
          f"{'DIED: ' + result['emulator_error'] if result['emulator_error'] else 'ran throughout'}"
          f"; {summary['cycles']} cycles ({summary['late_cycles']} late), {summary['commands']} "
          f"commands ({summary['clamped']} clamped by the hub), "
          f"{len(summary['watchdog_trips'])} watchdog trips, {result['arms']} arms; "
          f"saturated readings {sat['readings']} (values {sat['values']}, non-finite "
          f"{sat['non_finite']}); host reads {result['reads']}, timeouts: read "
          f"{result['read_timeouts']}, write {result['write_timeouts']}; robot put back "
          f"{result['robot_resets']} times",
          file=sys.stderr)
    return 1 if result["emulator_error"] else 0


class HostileCommands:
    """Random JointCommands inside the joint limits, chosen to hurt: bang-bang between the joint
    limits at full stiffness and torque, white noise over every range, a steady push at a limit,
    a velocity servo at full damping. A new pattern every 0.1-1 s."""

    PATTERNS = ("bang_bang", "noise", "push", "velocity")

    def __init__(self, limits, seed: int = 0):
        self.lim = limits
        self.rng = np.random.default_rng(seed)
        self.counts: collections.Counter = collections.Counter()
        self._left = 0
        self._k = 0

    def _new_pattern(self) -> None:
        r, lim = self.rng, self.lim
        self.pattern = self.PATTERNS[r.integers(len(self.PATTERNS))]
        self.counts[self.pattern] += 1
        self._left = int(r.integers(50, 500))           # ticks
        self._half = int(r.integers(2, 100))             # bang-bang half period, ticks
        self._side = r.random(12) < 0.5
        self._kp = np.where(r.random(12) < 0.7, lim.kp_max, r.uniform(0, lim.kp_max))
        self._kd = np.where(r.random(12) < 0.5, 0.0, r.uniform(0, lim.kd_max))
        self._k = 0

    def next(self):
        from firmware_iface.messages import JointCommand

        if self._left <= 0:
            self._new_pattern()
        self._left -= 1
        self._k += 1
        r, lim = self.rng, self.lim
        z = np.zeros(12)
        if self.pattern == "bang_bang":
            side = self._side ^ bool((self._k // self._half) % 2)
            q = np.where(side, lim.q_max, lim.q_min)
            cmd = JointCommand(q=q, qd=np.where(side, lim.qd_max, -lim.qd_max), kp=self._kp,
                               kd=self._kd, tau_ff=np.where(side, lim.tau_max, -lim.tau_max))
        elif self.pattern == "noise":
            cmd = JointCommand(q=r.uniform(lim.q_min, lim.q_max), qd=r.uniform(-lim.qd_max, lim.qd_max),
                               kp=r.uniform(0, lim.kp_max), kd=r.uniform(0, lim.kd_max),
                               tau_ff=r.uniform(-lim.tau_max, lim.tau_max))
        elif self.pattern == "push":
            cmd = JointCommand(q=np.where(self._side, lim.q_max, lim.q_min), qd=z, kp=lim.kp_max,
                               kd=z, tau_ff=np.where(self._side, lim.tau_max, -lim.tau_max))
        else:
            cmd = JointCommand(q=r.uniform(lim.q_min, lim.q_max), qd=np.where(self._side, lim.qd_max,
                               -lim.qd_max), kp=z, kd=lim.kd_max, tau_ff=z)
        # The hip differential can refuse what the per-joint limits allow: saturate like a host
        # would (tau_ff within each joint's own limit is what the driver checks).
        cmd.tau_ff = np.clip(cmd.tau_ff, -lim.tau_max, lim.tau_max)
        return cmd


def fuzz(emu, duration_s: float, seed: int = 0, rate_hz: float = 500.0,
         progress_s: float = 30.0) -> dict:
    """Run the emulator in real time in a thread and attack it from a SerialDriver on its pty
    for duration_s. Returns the host's counters and the emulator's error (None if it ran)."""
    from firmware_iface.errors import DriverDisconnected, DriverError, DriverTimeout
    from firmware_iface.messages import Fault
    from firmware_iface.serial_driver import SerialDriver

    error: list[str] = []

    def hub():
        try:
            emu.run()
        except BaseException as e:  # the failure this run exists to find: report it, don't hide it
            log.exception("emulator stopped")
            error.append(f"{type(e).__name__}: {e}")

    old_switch = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)      # two real-time loops in one process: hand the GIL over often
    thread = threading.Thread(target=hub, name="emulator", daemon=True)
    thread.start()
    out = collections.Counter()
    gen = None
    t0 = time.perf_counter()
    try:
        with SerialDriver(emu.serial.link.path, read_timeout_s=0.05, hello_timeout_s=2.0) as d:
            gen = HostileCommands(d.limits, seed)
            period = 1.0 / rate_hz
            next_t = t_print = next_check = time.perf_counter()
            while thread.is_alive() and time.perf_counter() - t0 < duration_s:
                step = "read"
                try:
                    s = d.read()
                    out["reads"] += 1
                    if s.faults & (Fault.WATCHDOG | Fault.DISARMED):
                        step = "arm"
                        d.arm()
                        out["arms"] += 1
                    step = "write"
                    d.write(gen.next())
                    out["commands"] += 1
                except DriverTimeout:         # a late hub: a read with no state, a write blocked
                    out[f"{step}_timeouts"] += 1
                except DriverDisconnected:
                    out["disconnects"] += 1
                except DriverError as e:      # an Arm refused while the hub is busy: try again
                    out[type(e).__name__] += 1
                now = time.perf_counter()
                if now >= next_check:
                    # Hostile commands can walk the robot off the terrain's edge into free fall,
                    # where nothing presses on a foot any more: put it back, as a bench would.
                    next_check = now + 1.0
                    if emu.world.base_pose().pos[2] < emu.world.terrain.heights.min() - 0.5:
                        emu.reset_robot()
                        out["robot_resets"] += 1
                if now - t_print >= progress_s:
                    t_print = now
                    sat = emu.serial.saturate
                    print(f"  fuzz {now - t0:5.0f}/{duration_s:.0f} s: {emu.cycles} cycles, "
                          f"{out['commands']} commands, {len(emu.core.trips)} trips, saturated "
                          f"readings {sat.readings}", file=sys.stderr, flush=True)
                next_t += period
                if next_t > now:
                    time.sleep(next_t - now)
                else:
                    next_t = now
    finally:
        emu.stop()
        thread.join(10)
        sys.setswitchinterval(old_switch)
    result = {"elapsed_s": time.perf_counter() - t0, "seed": seed,
              "emulator_error": error[0] if error else None,
              "patterns": dict(gen.counts) if gen else {}}
    for k in ("reads", "commands", "arms", "read_timeouts", "write_timeouts", "disconnects",
              "robot_resets"):
        result[k] = out.pop(k, 0)
    result["other_errors"] = dict(out)
    return result
