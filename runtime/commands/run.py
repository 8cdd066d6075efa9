"""`rockstep run`: bring the robot up under the fixed-rate control loop and report on it.

SIGINT (Ctrl-C) or SIGTERM during the stand-up or the walk is taken as `serve` takes SIGTERM:
the robot sits down, goes limp and the command exits 0 (limp at the latest after [service]
stop_timeout_s; a second signal: limp at once). A firmware fault (the hub's watchdog latched, a
disarm) ends the run limp, with the fault in the summary, and exits 1.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

from firmware_iface.errors import DriverError
from runtime import app, config
from runtime.assembly import build_stack
from runtime.commands import UsageError
from runtime.loop import ControlLoop

log = logging.getLogger(__name__)

SUMMARY_VERSION = 1         # of summary.json's layout (docs/telemetry.md)
PROGRESS_S = 5.0            # a crossing says where it is this often (wall time)


def register(sub) -> None:
    p = sub.add_parser("run", help="run the controller: stand-up demo, or crawl across the course")
    p.add_argument("--sim", action="store_true", help="drive the pybullet simulated robot")
    p.add_argument("--config", help="TOML configuration file")
    p.add_argument("--clock", choices=("sim", "wall"), help="override [loop] clock")
    p.add_argument("--perception", choices=("off", "onboard", "no-fill", "oracle"),
                   help="override [perception] mode: off = stand-up demo, oracle = crawl across "
                        "the course with the true map (never the true pose)")
    p.add_argument("--terrain-height-m", type=float, metavar="H",
                   help="override [sim] terrain_height_m; H > 0 on a flat config selects 'rocks'")
    p.add_argument("--terrain-seed", type=int, metavar="S", help="override [sim] terrain_seed")
    p.add_argument("--duration", type=float, metavar="S",
                   help="stop after S seconds (default: when the behaviour finishes)")
    p.add_argument("--report", metavar="DIR",
                   help="write DIR/summary.json, the PNGs and (crossing) DIR/telemetry.msgpack")
    p.add_argument("--log", metavar="FILE", help="crossing telemetry log (default DIR/telemetry.msgpack)")
    p.add_argument("--driver", choices=("sim", "serial", "can"),
                   help="override [driver] kind (sim is the same as --sim)")
    p.add_argument("--port", metavar="PATH", help="override [driver] port (serial)")
    p.add_argument("--viz", action="store_true",
                   help="serve a live Foxglove view of a crossing ([service] viz; the viz extra)")
    p.set_defaults(func=run)


def apply_overrides(cfg: config.Config, args: argparse.Namespace) -> config.Config:
    """Command-line flags as validated config overrides."""
    over = {}
    if args.sim and args.driver not in (None, "sim"):
        raise config.ConfigError(f"--sim and --driver {args.driver} contradict each other")
    if args.driver or args.sim:
        over["driver__kind"] = "sim" if args.sim else args.driver
    if args.port:
        over["driver__port"] = args.port
    if getattr(args, "viz", False):
        over["service__viz"] = True
    if args.clock:
        over["loop__clock"] = args.clock
    if args.perception:
        over["perception__mode"] = args.perception
    if args.terrain_seed is not None:
        over["sim__terrain_seed"] = args.terrain_seed
    if args.terrain_height_m is not None:
        over["sim__terrain_height_m"] = args.terrain_height_m
        if args.terrain_height_m > 0 and cfg.sim.terrain == "flat":
            over["sim__terrain"] = "rocks"
    return config.override(cfg, **over) if over else cfg


def run(args: argparse.Namespace) -> int:
    cfg = apply_overrides(config.load(args.config), args)
    args.sim = cfg.driver.kind == "sim"
    if args.duration is not None and not args.duration > 0:
        raise config.ConfigError(f"--duration: must be > 0 seconds, got {args.duration}")
    if args.log and Path(args.log).is_dir():
        raise UsageError(f"--log {args.log}: is a directory; name the log file")
    if args.report and Path(args.report).exists() and not Path(args.report).is_dir():
        raise UsageError(f"--report {args.report}: exists and is not a directory")
    if not args.sim:
        if args.clock == "sim":
            raise config.ConfigError("--clock sim: lockstep needs the simulated robot (--sim)")
        cfg = config.override(cfg, loop__clock="wall")
    mode = cfg.perception.mode
    walking = False
    if not args.sim:
        if args.perception == "oracle":
            raise config.ConfigError("--perception oracle: the true map exists in simulation only "
                                     "(--sim); on serial/CAN walk with onboard or no-fill")
        # serial/CAN walk with a real camera: [camera] kind = opencv, or --perception asked for it
        walking = mode in ("onboard", "no-fill") and \
            (args.perception is not None or cfg.camera.kind == "opencv")
        if walking:
            from runtime.walk import check_config
            check_config(cfg, simulated=False)
        else:
            log.info("driver %s: running the stand-up (walking needs [camera] kind = 'opencv')",
                     cfg.driver.kind)
            mode = "off"
    if args.sim and mode in ("onboard", "no-fill") and cfg.camera.kind != "sim":
        raise config.ConfigError(f"[camera] kind: onboard perception in simulation needs 'sim', "
                                 f"got {cfg.camera.kind!r}")
    if cfg.service.viz and (walking or mode == "off"):
        raise config.ConfigError("--viz / [service] viz: `run` serves the live view of a simulated "
                                 "crossing (--sim with --perception onboard, no-fill or oracle); "
                                 "`serve` serves it on the robot")
    try:
        if walking:
            summary = run_walk(cfg, duration_s=args.duration)
            print_walk(summary)
            ok = summary["walk"]["sat_down"] and summary["safety"]["mode"] != "limp"
            ok = ok and not summary["safety"]["firmware_fault"]
        elif mode != "off":
            summary = run_crossing(cfg, duration_s=args.duration, figures_dir=args.report,
                                   log_path=args.log or (Path(args.report) / "telemetry.msgpack"
                                                         if args.report else None))
            print_crossing(summary)
            ok = summary["crossing"]["success"]
        else:
            summary = run_standup(cfg, duration_s=args.duration)
            print_summary(summary)
            st = summary["standup"]
            # stopped by a signal: a clean stop is sitting down, whether or not it stood yet
            ok = (st["sat_down"] if summary.get("stopped_by") else st["stood"]) and \
                not summary["safety"]["firmware_fault"]
    except DriverError as e:
        print(f"rockstep: driver: {e}", file=sys.stderr)
        return 1
    if args.report:
        out = Path(args.report)
        out.mkdir(parents=True, exist_ok=True)
        # the raw estimated and true paths go beside it (docs/telemetry.md: summary.json)
        paths = summary.pop("paths", None)
        if paths is not None:
            np.savez_compressed(out / "paths.npz", **{k: np.asarray(v, float).reshape(-1, 3)
                                                      for k, v in paths.items()})
            summary["files"] = {**summary.get("files", {}), "paths": "paths.npz"}
        (out / "summary.json").write_text(json.dumps({"summary_version": SUMMARY_VERSION, **summary},
                                                     indent=2) + "\n")
        print(f"report: {out / 'summary.json'}")
    return 0 if ok else 1


class SignalStop:
    """SIGINT and SIGTERM while the robot moves, as `serve` takes them: the first asks the
    controller to sit down (limp after timeout_s at the latest, or at once when the supervisor
    is limp), a second goes limp at once. Installed only in the main thread (signal handlers
    live there); `poll` runs in the loop's tick hook."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, controller, timeout_s: float):
        self.controller = controller
        self.timeout_s = timeout_s
        self.loop: ControlLoop | None = None
        self.signal: str | None = None
        self.count = 0
        self.stop_at: float | None = None
        self._previous: dict = {}

    def __enter__(self) -> "SignalStop":
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._on_signal) for s in self.SIGNALS}
        return self

    def __exit__(self, *exc) -> None:
        for s, h in self._previous.items():
            signal.signal(s, h)

    def _on_signal(self, signum, frame) -> None:
        name = signal.Signals(signum).name
        self.count += 1
        if self.count == 1:
            self.signal = name
            self.stop_at = time.monotonic() + self.timeout_s
            log.warning("%s: sitting down, then limp (at most %.1f s)", name, self.timeout_s)
            self.controller.request_sit()
        else:
            log.warning("%s again: going limp now", name)
            if self.loop is not None:
                self.loop.stop()

    def poll(self, sup) -> None:
        from runtime.safety import Mode
        if self.stop_at is not None and self.loop is not None and \
                (sup.mode == Mode.LIMP or time.monotonic() > self.stop_at):
            self.loop.stop()


def _safety(sup) -> dict:
    from firmware_iface.messages import fault_names
    return {"mode": sup.mode.value, "reason": sup.reason, "faults": sup.faults,
            "firmware_fault": fault_names(sup.latched) if sup.latched else None}


def run_standup(cfg: config.Config, duration_s: float | None = None) -> dict:
    hardware = cfg.driver.kind != "sim"
    rig = app.build_hw_rig(cfg) if hardware else app.build_sim_rig(cfg)
    world = rig.world
    try:
        rig.driver.open()
        controller = app.build_standup(cfg)
        sup = app.build_supervisor(cfg, rig.driver)
        hold_err = []
        hold_height = []

        last_q = [None]
        stop = SignalStop(controller, cfg.service.stop_timeout_s)

        def on_tick(i, state, cmd):
            if state is not None:
                last_q[0] = state.q
            if sup.latched:
                loop.stop()             # the firmware takes no more commands: end the run limp
            stop.poll(sup)
            # evaluation only: joint tracking and the true body height while holding the stand
            if controller.phase == "hold" and state is not None:
                hold_err.append(float(np.abs(state.q - cmd.q).max()))
                hold_height.append(float(world.base_pose().pos[2]) if world is not None
                                   else _height_from_legs(state.q))

        loop = stop.loop = ControlLoop(rig.clock, rig.driver, controller, sup, cfg.loop.rate_hz,
                                       cfg.loop.stats_capacity, on_tick=on_tick)
        loop.prepare()
        with stop:
            # the operator started the run: the one explicit arm, just before the first command
            rig.driver.arm()
            sim_t0, wall0 = (world.t if world is not None else 0.0), time.perf_counter()
            loop.run(duration_s if duration_s is not None else controller.duration_s + 0.1)
            wall = time.perf_counter() - wall0
            if hardware:
                from runtime.commands.serve import send_limp
                send_limp(rig.driver, last_q[0], loop.period_s)
        sim_time = world.t - sim_t0 if world is not None else wall
        stats = loop.stats.summary()
        err = np.array(hold_err) if hold_err else np.array([np.nan])
        height = np.array(hold_height) if hold_height else np.array([np.nan])
        stood = bool(hold_err) and float(np.median(height)) > 0.8 * cfg.gait.body_height_m
        out = {
            "loop": {"period_s": loop.period_s, "rate_hz": cfg.loop.rate_hz, "clock": cfg.loop.clock,
                     **stats},
            "driver": rig.driver.health.as_dict(),
            "safety": _safety(sup),
            "stopped_by": stop.signal,
            "standup": {"stood": stood, "phase": controller.phase, "sat_down": bool(controller.done),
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


def run_walk(cfg: config.Config, duration_s: float | None = None) -> dict:
    """Serial/CAN: the walking service's crawl (runtime.walk) with onboard perception from the
    [camera] kind = opencv camera, for duration_s (default: time enough for the course), then the
    sit-down; the hardware-in-loop bench runs it against `rockstep firmware-sim`. No ground
    truth: the estimate and the perception counters are what it reports."""
    from runtime.safety import Mode
    from runtime.walk import Walk

    rig = app.build_hw_rig(cfg)
    walk = None
    try:
        rig.driver.open()
        walk = Walk(cfg, rig)
        ctl = walk.controller
        sup = app.build_supervisor(cfg, rig.driver)
        walk_s = duration_s if duration_s is not None else \
            cfg.control.stand_s + 5.0 + cfg.planner.goal_x_m / 0.01
        sit_tick = int(round(walk_s * cfg.loop.rate_hz))
        loop = None
        last_q = [None]
        stop = SignalStop(ctl, cfg.service.stop_timeout_s)

        def on_tick(i, state, cmd):
            if state is not None:
                walk.on_tick(state.t_s)
                last_q[0] = state.q
            if i == sit_tick:
                ctl.request_sit()
            if sup.mode == Mode.LIMP:
                loop.stop()
            stop.poll(sup)

        loop = stop.loop = ControlLoop(rig.clock, rig.driver, ctl, sup, cfg.loop.rate_hz,
                                       cfg.loop.stats_capacity, on_tick=on_tick)
        loop.prepare()
        with stop:
            rig.driver.arm()      # the operator started the run: the one explicit arm
            with on_cores(app.cpu_placement(cfg)[0], cfg.service.rt_priority):
                loop.run(walk_s + cfg.service.stop_timeout_s + 1.0)
            from runtime.commands.serve import send_limp
            send_limp(rig.driver, last_q[0], loop.period_s)
        rep = walk.report()
        rep["sat_down"] = bool(ctl.done)
        return {"loop": {"period_s": loop.period_s, "rate_hz": cfg.loop.rate_hz,
                         "clock": cfg.loop.clock, **loop.stats.summary()},
                "driver": rig.driver.health.as_dict(),
                "safety": _safety(sup), "stopped_by": stop.signal,
                "walk": rep, "transport": rig.driver.stats()}
    finally:
        if walk is not None:
            walk.close()
        rig.close()


def print_walk(s: dict) -> None:
    lp, w = s["loop"], s["walk"]
    p = w.get("perception", {})
    print(f"loop    {lp['rate_hz']:.0f} Hz ({lp['clock']} clock), {lp['ticks']} ticks, "
          f"{lp['missed']} missed deadlines")
    print(f"walk    {w['steps']} steps, estimated x {w['estimated_x_m']:.2f} m, "
          f"{'sat down' if w['sat_down'] else 'did NOT sit down'}; safety {_safety_text(s)}")
    print(f"camera  {p.get('frames', 0)} frames, {p.get('rejected', 0)} rejected, "
          f"{p.get('worker_failures', 0)} worker failures")


def _safety_text(s: dict) -> str:
    sf = s["safety"]
    if sf.get("firmware_fault"):
        return f"{sf['mode']}, FIRMWARE FAULT {sf['firmware_fault']} (the hub must be re-armed)"
    return sf["mode"] + (f" ({sf['reason']})" if sf["mode"] != "run" and sf.get("reason") else "")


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
    _print_tick_cpu(lp)
    if sim is not None:
        print(f"sim     {sim['sim_time_s']:.2f} s simulated in {sim['wall_s']:.2f} s wall "
              f"({sim['realtime_factor']:.1f}x real time), {sim['torque_saturated_steps']} saturated joint-steps")
    else:
        print(f"driver  {s['driver']}")
    print(f"stand   {'stood' if st['stood'] else 'FAILED to stand'}: body height "
          f"{st['hold_body_height_m'] * 100:.1f} cm, hold joint error max "
          f"{st['hold_joint_error_max_rad']:.4f} rad; safety {_safety_text(s)}")
    if s.get("stopped_by"):
        print(f"stop    {s['stopped_by']}: {'sat down, then limp' if st['sat_down'] else 'limp'}")


# -- crossing (perception oracle) ------------------------------------------------------------------
class CpuTimed:
    """Controller wrapper recording each step's thread CPU time: on a shared machine, wall-clock
    compute includes the time other processes held the core; CPU time is the tick's own cost."""

    def __init__(self, inner, capacity: int):
        self.inner = inner
        self.cpu_s = np.zeros(capacity)
        self.n = 0

    @property
    def done(self) -> bool:
        return self.inner.done

    def step(self, state, t_s):
        c0 = time.thread_time()
        cmd = self.inner.step(state, t_s)
        if self.n < self.cpu_s.size:
            self.cpu_s[self.n] = time.thread_time() - c0
            self.n += 1
        return cmd

    def summary(self) -> dict:
        c = self.cpu_s[:self.n] if self.n else np.zeros(1)
        return {"controller_cpu_p50_s": float(np.percentile(c, 50)),
                "controller_cpu_p99_s": float(np.percentile(c, 99)),
                "controller_cpu_max_s": float(c.max())}


@contextlib.contextmanager
def on_cores(cpus: set | None, fifo_priority: int = 0):
    """Run the block with this thread (and the threads it starts, the planner's) on `cpus`,
    apart from the perception helpers, and at SCHED_FIFO `fifo_priority` (0: not), as the
    service sets up its control thread; both are undone afterwards. Steps that are not
    permitted are skipped with a warning."""
    saved = os.sched_getaffinity(0) if cpus else None
    if cpus:
        try:
            os.sched_setaffinity(0, cpus)
        except OSError as e:
            log.warning("control loop not pinned to cores %s: %s", sorted(cpus), e.strerror)
            saved = None
    fifo = False
    if fifo_priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK,
                                  os.sched_param(fifo_priority))
            fifo = True
        except OSError as e:
            log.warning("control loop not SCHED_FIFO %d: %s", fifo_priority, e.strerror)
    try:
        yield
    finally:
        if fifo:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        if saved is not None:
            os.sched_setaffinity(0, saved)


def run_crossing(cfg: config.Config, duration_s: float | None = None, terrain=None,
                 hook=None, figures_dir: str | Path | None = None,
                 log_path: str | Path | None = None, setup=None) -> dict:
    """Stand up and crawl across the course, with the true map (oracle) or onboard perception;
    success, time, speed, margins, and the perception figures.

    hook(t_s, crawl, onboard), when given, is called after every tick (tests inject faults);
    setup(world), before the first tick (the simulated world, for faults in the terrain)."""
    from runtime.lab.crossing_monitor import CrossingMonitor, MapAheadMonitor, map_errors, write_figures
    from runtime.safety import Mode

    mode = cfg.perception.mode
    rig = app.build_sim_rig(cfg, terrain=terrain)
    world = rig.world
    stack = None
    try:
        if setup is not None:
            setup(world)
        stack = build_stack(cfg, rig, log_path=log_path, viz=cfg.service.viz)
        crawl, map_source, onboard, telemetry = stack.crawl, stack.maps, stack.onboard, stack.telemetry
        path_est, path_true = [], []
        rig.driver.open()
        sup = app.build_supervisor(cfg, rig.driver)
        mon = CrossingMonitor(world, crawl, rig.driver.limits.tau_max)
        ahead = MapAheadMonitor(world.terrain).prime(map_source) if onboard is not None else None
        loop = None

        def on_tick(i, state, cmd):
            if state is not None:
                stack.on_tick(state.t_s)
            else:
                stack.planner_thread.poll()
            if hook is not None and state is not None:
                hook(state.t_s, crawl, onboard)
            if i % 50 == 0 and crawl.walking:
                # evaluation only: the estimate beside the true path (Fig. 10)
                path_est.append(crawl.pose_estimate()[:3, 3].copy())
                path_true.append(world.base_pose().pos)
                if ahead is not None:
                    R = world.base_pose().matrix
                    ahead(map_source, path_true[-1], float(np.arctan2(R[1, 0], R[0, 0])))
            if telemetry is not None and i % 10 == 0 and state is not None:
                k = (loop.stats.n - 1) % loop.stats.capacity
                T = crawl.pose_estimate() if crawl.walking else None
                true = world.base_pose()
                telemetry.put("tick", state.t_s, phase=crawl.phase,
                              lateness_s=float(loop.stats.lateness_s[k]),
                              compute_s=float(loop.stats.compute_s[k]),
                              est_pos=T[:3, 3].copy() if T is not None else None,
                              est_R=T[:3, :3].copy() if T is not None else None,
                              feet=crawl.feet_estimate(),
                              stance=crawl.stance_mask().copy() if T is not None else None,
                              foothold=crawl.swing_target,
                              q=state.q.copy(), qd=state.qd.copy(), tau=state.tau.copy(),
                              mode=sup.mode.value,
                              # evaluation only (simulation): never read by the controller
                              true_pos=true.pos, true_quat=true.quat_xyzw)
            if i % 500 == 0 and time.perf_counter() - said[0] >= PROGRESS_S:
                said[0] = time.perf_counter()
                x = crawl.pose_estimate()[0, 3] if crawl.walking else 0.0
                log.info("crossing: %.0f s simulated, body at x = %.2f m (goal %.2f m), %s",
                         world.t, x, cfg.planner.goal_x_m, crawl.phase)
            if mon(i, state, cmd) or sup.mode == Mode.LIMP:
                loop.stop()

        said = [time.perf_counter()]          # progress: a line every PROGRESS_S of wall time
        timed = CpuTimed(crawl, cfg.loop.stats_capacity)
        loop = ControlLoop(rig.clock, rig.driver, timed, sup, cfg.loop.rate_hz,
                           cfg.loop.stats_capacity, on_tick=on_tick)
        if duration_s is None:
            # generous: the course at a quarter of the vendor crawl's speed, plus the stand-up
            duration_s = cfg.control.stand_s + 5.0 + cfg.planner.goal_x_m / 0.01
        sim_t0, wall0 = world.t, time.perf_counter()
        with on_cores(app.cpu_placement(cfg)[0],
                      cfg.service.rt_priority if cfg.loop.clock == "wall" else 0):
            loop.run(duration_s)
        wall = time.perf_counter() - wall0
        sim_time = world.t - sim_t0
        stats = loop.stats.summary()
        stats["jit_compiled"] = stack.jit.check()
        rep = crawl.report()
        fell = mon.body_contact or sup.mode == Mode.LIMP or \
            mon.max_tilt_rad > np.radians(cfg.control.max_tilt_deg)
        t_end = mon.t_stop if mon.t_stop is not None else world.t
        walk_s = (t_end - mon.t_walk0) if mon.t_walk0 is not None else 0.0
        dist = mon.x_end - (mon.x_walk0 if mon.x_walk0 is not None else 0.0)
        reached = mon.x_end >= cfg.planner.goal_x_m - 0.05
        success = bool(reached and not fell and rep["reached_goal_estimate"])
        if success:
            reason = "goal reached"
        elif fell:
            reason = ("body touched the terrain" if mon.body_contact else
                      f"fall: {sup.reason}" if sup.mode == Mode.LIMP else "body tilt beyond the limit")
        elif rep["stop_reason"]:
            reason = f"stopped: {rep['stop_reason']}"
        else:
            reason = "timeout before the goal"
        slips = np.array(mon.slips_m) if mon.slips_m else np.array([0.0])
        out = {
            "loop": {"period_s": loop.period_s, "rate_hz": cfg.loop.rate_hz, "clock": cfg.loop.clock,
                     **stats, **timed.summary()},
            "sim": {"realtime_factor": sim_time / wall if wall > 0 else float("inf"),
                    "sim_time_s": sim_time, "wall_s": wall, "physics_hz": cfg.sim.physics_hz,
                    "torque_saturated_steps": int(world.saturated_steps.sum()),
                    "terrain": world.terrain.name},
            "driver": rig.driver.health.as_dict(),
            "safety": {"mode": sup.mode.value, "reason": sup.reason, "faults": sup.faults},
            "crossing": {
                "success": success, "reason": reason,
                "terrain_height_m": cfg.sim.terrain_height_m if cfg.sim.terrain != "flat" else 0.0,
                "terrain_seed": cfg.sim.terrain_seed,
                "time_s": walk_s, "distance_m": dist,
                "speed_m_s": dist / walk_s if walk_s > 0 else 0.0,
                "min_stability_margin_m": float(mon.true_margin_min),
                "swing_ticks_below_margin_frac": mon.true_margin_ticks_below / max(mon.swing_ticks, 1),
                "slip_per_stance_p50_m": float(np.median(slips)),
                "slip_per_stance_max_m": float(slips.max()),
                "stances": len(mon.slips_m),
                "saturated_tick_frac": mon.saturated_ticks / max(mon.walk_ticks, 1),
                "swing_collisions": rep["swing_collisions"],
                "limb_contact_s": mon.limb_contact_ticks / cfg.loop.rate_hz,
                "steps": rep["steps"],
                "max_tilt_deg": float(np.degrees(mon.max_tilt_rad)),
                "controller": rep,
            },
        }
        out["crossing"]["final_position_error_m"] = float(
            np.linalg.norm(path_est[-1][:2] - path_true[-1][:2])) if path_est else float("nan")
        out["paths"] = {"estimated": np.array(path_est).tolist(), "true": np.array(path_true).tolist()}
        if onboard is not None:
            out["perception"] = {"mode": mode, **onboard.report(),
                                 **map_errors(map_source.latest(), world.terrain, map_source.measured),
                                 **ahead.report()}
        if figures_dir is not None:
            out["figures"] = write_figures(Path(figures_dir), world.terrain, map_source,
                                           onboard is not None, path_est, path_true)
        if telemetry is not None:
            snap = map_source.latest()
            telemetry.put("map", world.t, heights=snap.heights, cost=snap.cost,
                          bound=snap.upper_bound, measured=getattr(map_source, "measured", None),
                          cell_m=snap.cell_m, origin_xy=list(snap.origin_xy))
            telemetry.put("truth", world.t, heights=world.terrain.heights,
                          cell_m=world.terrain.cell_m, origin_xy=list(world.terrain.origin_xy))
            telemetry.put("summary", world.t, summary={k: v for k, v in out.items() if k != "paths"})
        return out
    finally:
        if stack is not None:
            stack.close()
        rig.close()


def _print_tick_cpu(lp: dict) -> None:
    """The whole tick's own CPU time (read, controller, write, per-tick hook) against one period."""
    if "tick_cpu_max_s" not in lp:
        return
    us = 1e6
    print(f"        tick cpu p50 {lp['tick_cpu_p50_s'] * us:.0f} µs  p99 {lp['tick_cpu_p99_s'] * us:.0f} µs"
          f"  max {lp['tick_cpu_max_s'] * us:.0f} µs, {lp['ticks_over_period']} of {lp['ticks']} ticks "
          f"over one period ({us / lp['rate_hz']:.0f} µs); {lp['gc_young']} young gc between ticks "
          f"(max {lp['gc_max_s'] * us:.0f} µs)")


def print_crossing(s: dict) -> None:
    lp, sim, c = s["loop"], s["sim"], s["crossing"]
    us = 1e6
    print(f"loop    {lp['rate_hz']:.0f} Hz ({lp['clock']} clock), {lp['ticks']} ticks, "
          f"{lp['missed']} missed deadlines")
    print(f"        compute  p50 {lp['compute_p50_s'] * us:.0f} µs  p99 {lp['compute_p99_s'] * us:.0f} µs"
          f"  max {lp['compute_max_s'] * us:.0f} µs   (controller)")
    print(f"        cpu      p50 {lp['controller_cpu_p50_s'] * us:.0f} µs  p99 "
          f"{lp['controller_cpu_p99_s'] * us:.0f} µs  max {lp['controller_cpu_max_s'] * us:.0f} µs"
          f"   (crawl controller's own CPU time per tick; max is a planning tick)")
    _print_tick_cpu(lp)
    print(f"sim     {sim['sim_time_s']:.1f} s simulated in {sim['wall_s']:.1f} s wall "
          f"({sim['realtime_factor']:.1f}x real time), terrain {sim['terrain']}")
    print(f"cross   {'SUCCESS' if c['success'] else 'FAILED'} ({c['reason']}): {c['distance_m']:.2f} m "
          f"in {c['time_s']:.1f} s = {c['speed_m_s'] * 100:.1f} cm/s, {c['steps']} steps")
    print(f"        min COM margin on swing ticks {c['min_stability_margin_m'] * 100:.1f} cm "
          f"({c['swing_ticks_below_margin_frac'] * 100:.1f} % of swing ticks below the margin), "
          f"slip per stance p50 {c['slip_per_stance_p50_m'] * 1000:.1f} mm max "
          f"{c['slip_per_stance_max_m'] * 1000:.1f} mm")
    print(f"        saturated ticks {c['saturated_tick_frac'] * 100:.1f} %, swing collisions "
          f"{c['swing_collisions']}, limb-terrain contact {c['limb_contact_s']:.1f} s, max tilt {c['max_tilt_deg']:.1f}°; safety {s['safety']['mode']}")
    p = s.get("perception")
    if p is not None:
        print(f"camera  {p['frames']} frames, {p['rejected']} rejected, {p['worker_failures']} worker "
              f"failures; trigger to cost map p50 {p['latency_p50_s'] * 1000:.0f} ms "
              f"p95 {p['latency_p95_s'] * 1000:.0f} ms")
        if "map_rmse_measured_m" in p:
            # the evaluation's truth, after the run: never seen by the controller
            print(f"map     RMSE against the true terrain {p['map_rmse_measured_m'] * 1000:.2f} mm on "
                  f"{p['map_cells_measured']} measured cells, "
                  f"{p['map_rmse_known_m'] * 1000:.2f} mm on {p['map_cells_known']} known cells")
        if "ahead_wrong_frac" in p:
            print(f"        measured cells within 0.6 m ahead more than 2 cm off: {p['ahead_wrong']} of "
                  f"{p['ahead_cells']} ({p['ahead_wrong_frac'] * 100:.2f} %, summed over the maps)")
    late = lp.get("jit_compiled", []) + (p or {}).get("worker_jit_compiled", [])
    if late:
        print(f"WARNING numba compiled {', '.join(sorted(set(late)))} after the warm-up: a warm-up "
              f"does not pass the types the loop uses (runtime.warmup)")
