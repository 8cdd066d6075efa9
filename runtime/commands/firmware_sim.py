"""`rockstep firmware-sim`: the emulated motor hub in front of the pybullet robot.

`--pty` prints the pty path; `rockstep run --driver serial --port PATH` then drives the
simulated robot through the real serial path (the hardware-in-loop bench). Link faults can be
injected; the emulator's safety events and link counters go to stdout (and --report) at exit.
"""
from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
from pathlib import Path

from runtime import app, config

log = logging.getLogger(__name__)


def register(sub) -> None:
    p = sub.add_parser("firmware-sim", help="emulated robot firmware on a pty (hardware-in-loop bench)")
    p.add_argument("--pty", action="store_true", help="serve the serial protocol on a new pty")
    p.add_argument("--can", metavar="CHANNEL",
                   help="also serve the MIT-mode actuator nodes on this CAN channel "
                        "([driver] can_interface; socketcan vcan0 for a cross-process bench)")
    p.add_argument("--link", metavar="PATH",
                   help="also keep a symlink at PATH to the current pty (stable across --unplug)")
    p.add_argument("--config", help="TOML configuration file ([driver] watchdog_s, fault_action ...)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("--report", metavar="FILE", help="write the emulator summary as JSON at exit")
    p.add_argument("--drop", type=float, default=0.0, metavar="P", help="drop frames with probability P")
    p.add_argument("--duplicate", type=float, default=0.0, metavar="P", help="send frames twice")
    p.add_argument("--corrupt", type=float, default=0.0, metavar="P", help="flip bits in frames")
    p.add_argument("--delay-ms", type=float, default=0.0, metavar="MS", help="hold outgoing frames")
    p.add_argument("--unplug-at", type=float, metavar="S", help="close the pty S seconds after start")
    p.add_argument("--unplug-s", type=float, default=1.0, metavar="S", help="... for this long")
    p.add_argument("--seed", type=int, default=0, help="fault injection random seed")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if not args.pty and not args.can:
        raise config.ConfigError("firmware-sim: choose a transport (--pty and/or --can CHANNEL)")
    from sim_backend.firmware_emu import FaultInjection

    if args.duration is not None and not args.duration > 0:
        raise config.ConfigError(f"--duration: must be > 0 seconds, got {args.duration}")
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
