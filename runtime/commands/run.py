"""`rockstep run`: bring the robot up under the fixed-rate control loop and report on it."""
from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

from firmware_iface.errors import DriverError
from runtime import app, config
from runtime.loop import ControlLoop

log = logging.getLogger(__name__)


def register(sub) -> None:
    p = sub.add_parser("run", help="run the controller (stand up, hold, sit down)")
    p.add_argument("--sim", action="store_true", help="drive the pybullet simulated robot")
    p.add_argument("--config", help="TOML configuration file")
    p.add_argument("--clock", choices=("sim", "wall"), help="override [loop] clock")
    p.add_argument("--duration", type=float, metavar="S",
                   help="stop after S seconds (default: when the behaviour finishes)")
    p.add_argument("--report", metavar="DIR", help="write DIR/summary.json")
    p.add_argument("--driver", choices=("sim", "serial", "can"),
                   help="override [driver] kind (sim is the same as --sim)")
    p.add_argument("--port", metavar="PATH", help="override [driver] port (serial)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    cfg = config.load(args.config)
    if args.sim and args.driver not in (None, "sim"):
        raise config.ConfigError(f"--sim and --driver {args.driver} contradict each other")
    if args.driver or args.sim:
        cfg = config.override(cfg, driver__kind="sim" if args.sim else args.driver)
        args.sim = cfg.driver.kind == "sim"
    if args.port:
        cfg = config.override(cfg, driver__port=args.port)
    if args.clock:
        cfg = config.override(cfg, loop__clock=args.clock)
    if args.duration is not None and not args.duration > 0:
        raise config.ConfigError(f"--duration: must be > 0 seconds, got {args.duration}")
    if not args.sim and cfg.driver.kind == "sim":
        raise config.ConfigError("[driver] kind: 'sim' needs --sim (or choose serial or can)")
    if not args.sim:
        if args.clock == "sim":
            raise config.ConfigError("--clock sim: lockstep needs the simulated robot (--sim)")
        cfg = config.override(cfg, loop__clock="wall")
    try:
        summary = run_standup(cfg, duration_s=args.duration)
    except DriverError as e:
        print(f"rockstep: driver: {e}", file=sys.stderr)
        return 1
    print_summary(summary)
    if args.report:
        out = Path(args.report)
        out.mkdir(parents=True, exist_ok=True)
        (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        print(f"report: {out / 'summary.json'}")
    return 0 if summary["standup"]["stood"] else 1


def run_standup(cfg: config.Config, duration_s: float | None = None) -> dict:
    hardware = cfg.driver.kind != "sim"
    rig = app.build_hw_rig(cfg) if hardware else app.build_sim_rig(cfg)
    world = rig.world
    try:
        rig.driver.open()
        if hardware:
            rig.driver.arm()      # the operator started the run: the one explicit arm
        controller = app.build_standup(cfg)
        sup = app.build_supervisor(cfg, rig.driver)
        hold_err = []
        hold_height = []

        def on_tick(i, state, cmd):
            # evaluation only: joint tracking and the true body height while holding the stand
            if controller.phase == "hold" and state is not None:
                hold_err.append(float(np.abs(state.q - cmd.q).max()))
                hold_height.append(float(world.base_pose().pos[2]) if world is not None
                                   else _height_from_legs(state.q))

        loop = ControlLoop(rig.clock, rig.driver, controller, sup, cfg.loop.rate_hz,
                           cfg.loop.stats_capacity, on_tick=on_tick)
        sim_t0, wall0 = (world.t if world is not None else 0.0), time.perf_counter()
        loop.run(duration_s if duration_s is not None else controller.duration_s + 0.1)
        wall = time.perf_counter() - wall0
        sim_time = world.t - sim_t0 if world is not None else wall
        stats = loop.stats.summary()
        err = np.array(hold_err) if hold_err else np.array([np.nan])
        height = np.array(hold_height) if hold_height else np.array([np.nan])
        stood = bool(hold_err) and float(np.median(height)) > 0.8 * cfg.gait.body_height_m
        out = {
            "loop": {"period_s": loop.period_s, "rate_hz": cfg.loop.rate_hz, "clock": cfg.loop.clock,
                     **stats},
            "driver": rig.driver.health.as_dict(),
            "safety": {"mode": sup.mode.value, "reason": sup.reason, "faults": sup.faults},
            "standup": {"stood": stood, "phase": controller.phase,
                        "hold_joint_error_max_rad": float(np.nanmax(err)),
                        "hold_joint_error_p50_rad": float(np.nanmedian(err)),
                        "hold_body_height_m": float(np.nanmedian(height)),
                        "unreachable_targets": controller.unreachable,
                        "height_from": "sim truth" if world is not None else "leg kinematics"},
        }
        if world is not None:
            out["sim"] = {"realtime_factor": sim_time / wall if wall > 0 else float("inf"),
                          "sim_time_s": sim_time, "wall_s": wall, "physics_hz": cfg.sim.physics_hz,
                          "torque_saturated_steps": int(world.saturated_steps.sum())}
        else:
            out["transport"] = rig.driver.stats()
        return out
    finally:
        rig.close()


def _height_from_legs(q: np.ndarray) -> float:
    """Hip height above the stance feet from joint angles alone (no ground truth on hardware)."""
    from control.kinematics import LITTLEDOG, forward
    return float(-forward(q, LITTLEDOG)[:, 2].mean() + LITTLEDOG.foot_radius_m)


def print_summary(s: dict) -> None:
    lp, sim, st = s["loop"], s.get("sim"), s["standup"]
    us = 1e6
    print(f"loop    {lp['rate_hz']:.0f} Hz ({lp['clock']} clock), {lp['ticks']} ticks, "
          f"{lp['missed']} missed deadlines")
    print(f"        lateness p50 {lp['lateness_p50_s'] * us:.0f} µs  p99 {lp['lateness_p99_s'] * us:.0f} µs"
          f"  max {lp['lateness_max_s'] * us:.0f} µs")
    print(f"        compute  p50 {lp['compute_p50_s'] * us:.0f} µs  p99 {lp['compute_p99_s'] * us:.0f} µs"
          f"  max {lp['compute_max_s'] * us:.0f} µs   (controller)")
    print(f"        driver   p50 {lp['io_p50_s'] * us:.0f} µs  p99 {lp['io_p99_s'] * us:.0f} µs   (read + write)")
    if sim is not None:
        print(f"sim     {sim['sim_time_s']:.2f} s simulated in {sim['wall_s']:.2f} s wall "
              f"({sim['realtime_factor']:.1f}x real time), {sim['torque_saturated_steps']} saturated joint-steps")
    else:
        print(f"driver  {s['driver']}")
    print(f"stand   {'stood' if st['stood'] else 'FAILED to stand'}: body height "
          f"{st['hold_body_height_m'] * 100:.1f} cm, hold joint error max "
          f"{st['hold_joint_error_max_rad']:.4f} rad; safety {s['safety']['mode']}")
