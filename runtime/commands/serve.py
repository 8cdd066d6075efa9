"""`rockstep serve --config FILE`: the robot's systemd service (Type=notify, with watchdog).

Start-up, in order: validate the configuration, warm the numba kernels, open the driver, wait
until every joint reports, start the control thread (real-time set-up inside it), and only once
the loop has ticked on a good reading send READY=1. The robot then stands up and holds. WATCHDOG=1
comes from the loop itself while it meets its deadlines; STATUS= carries the health counters.
SIGTERM or SIGINT sits the robot down, goes limp and exits 0 (a second signal: limp at once).
A firmware fault (the hub's watchdog latched, a disarm, an e-stop: the supervisor's `latched`)
ends the run at once: limp, STATUS= names the fault, last-run.json records it, exit 6 whatever
signal came too, so that systemd's Restart=on-failure starts the service again; its start-up is
the one explicit re-arm.

Exit codes: 0 clean stop, 1 control failure, 2 configuration, 3 driver or device,
4 kernel warm-up, 5 joints did not all report, 6 firmware fault (restarted: the start-up re-arms),
7 an e-stop or over-temperature latch (not restarted: an operator re-arms). 0, 1, 6 and 7 may
follow a READY=1.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import threading
import time

import numpy as np

from firmware_iface.errors import DriverError, DriverTimeout
from firmware_iface.messages import JOINT_NAMES, OPERATOR_FAULTS, Fault, JointCommand, fault_names
from runtime import app, config, logfiles, rt, warmup
from runtime.loop import ControlLoop
from runtime.safety import Mode
from runtime.sdnotify import Heartbeat, Notifier, watchdog_timeout_s

log = logging.getLogger(__name__)

EXIT_OK, EXIT_FAILED, EXIT_CONFIG, EXIT_DRIVER, EXIT_WARMUP, EXIT_NOT_READY = 0, 1, 2, 3, 4, 5
EXIT_FIRMWARE_FAULT = 6
EXIT_OPERATOR_FAULT = 7          # an e-stop or over-temperature: not restarted (the unit)
LIMP_S = 0.05          # limp commands are repeated this long: a lost frame must not leave torque on


class _Stopped(Exception):
    """A stop signal arrived before the robot moved: leave cleanly."""


class NotReady(RuntimeError):
    """The robot did not report every joint in time."""


def register(sub) -> None:
    p = sub.add_parser("serve", help="run as the robot's service: stand up and hold, or walk to the "
                                     "goal, until stopped (systemd Type=notify with watchdog)")
    p.add_argument("--config", required=True, metavar="FILE", help="TOML configuration file")
    p.add_argument("--check", action="store_true",
                   help="validate the configuration as serve would, then exit (no driver, no motion)")
    p.set_defaults(func=serve)


def serve(args: argparse.Namespace) -> int:
    logfiles.configure_service_logging(getattr(args, "log_level", "INFO"))
    if getattr(args, "check", False):
        try:
            load_config(args.config)
        except config.ConfigError as e:
            log.error("configuration error: %s", e)
            return EXIT_CONFIG
        print(f"{args.config}: ok for rockstep serve")
        return EXIT_OK
    notifier = Notifier.from_env()
    service = Service(notifier)
    previous = {s: signal.signal(s, service.on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        return service.run(args.config)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        notifier.close()


class Service:
    def __init__(self, notifier: Notifier):
        self.notifier = notifier
        self.signals = 0
        self.stop_at: float | None = None
        self.cfg: config.Config | None = None
        self.controller = None
        self.loop: ControlLoop | None = None
        self.heartbeat: Heartbeat | None = None
        self.telemetry: logfiles.TelemetrySink = logfiles.NullTelemetry()
        self.first_tick = threading.Event()
        self.thread_error: BaseException | None = None
        self.last_q: np.ndarray | None = None
        self.walk = None

    # -- signals (main thread) ------------------------------------------------------------------
    def on_signal(self, signum, frame) -> None:
        name = signal.Signals(signum).name
        self.signals += 1
        if self.signals == 1:
            timeout = self.cfg.service.stop_timeout_s if self.cfg else 0.0
            self.stop_at = time.monotonic() + timeout
            log.info("%s: sitting down, then limp (at most %.1f s)", name, timeout)
            self.notifier.stopping(f"{name}: sitting down")
            if self.controller is not None:
                self.controller.request_sit()
        else:
            log.warning("%s again: going limp now", name)
            if self.loop is not None:
                self.loop.stop()

    @property
    def stopping(self) -> bool:
        return self.signals > 0

    def _check_stop(self) -> None:
        if self.stopping:
            raise _Stopped()

    # -- start-up -------------------------------------------------------------------------------
    def run(self, config_path: str) -> int:
        try:
            cfg = self.cfg = load_config(config_path)
        except config.ConfigError as e:
            log.error("configuration error: %s", e)
            self.notifier.status(f"configuration error: {e}")
            return EXIT_CONFIG
        svc = cfg.service
        realtime = rt.RealTime(svc)
        rig = None
        try:
            self._check_stop()
            self.notifier.status("warming numba kernels")
            warmup.warm_all()
            realtime.setup_process()
            # Locking takes a while for a few hundred MB: do it before the driver opens, so the
            # robot never waits on it between its first reading and the first tick.
            realtime.lock_memory()
            self._check_stop()
            self.notifier.status(f"opening the {cfg.driver.kind} driver")
            rig = app.build_rig(cfg)
            rig.driver.open()
            self.notifier.status("waiting for every joint to report")
            state = wait_for_joints(rig.driver, svc.ready_timeout_s, self._check_stop)
            self.last_q = state.q.copy()
            realtime.freeze_gc()
            self._check_stop()
            return self._serve(cfg, rig, realtime)
        except _Stopped:
            log.info("stopped during start-up, before the robot moved")
            return EXIT_OK
        except config.ConfigError as e:
            log.error("configuration error: %s", e)
            self.notifier.status(f"configuration error: {e}")
            return EXIT_CONFIG
        except warmup.WarmupError as e:
            log.error("warm-up failed: %s", e)
            self.notifier.status(f"warm-up failed: {e}")
            return EXIT_WARMUP
        except DriverError as e:
            log.error("driver: %s", e)
            self.notifier.status(f"driver error: {e}")
            return EXIT_DRIVER
        except NotReady as e:
            log.error("%s", e)
            self.notifier.status(str(e))
            return EXIT_NOT_READY
        finally:
            self.telemetry.close()
            if rig is not None:
                rig.close()

    # -- running --------------------------------------------------------------------------------
    def _serve(self, cfg: config.Config, rig: app.Rig, realtime: rt.RealTime) -> int:
        svc = cfg.service
        if svc.behaviour == "walk":
            from runtime.walk import Walk
            self.notifier.status(f"starting the crawl with {cfg.perception.mode} perception")
            self.walk = Walk(cfg, rig)
            self.controller = controller = self.walk.controller
        else:
            self.controller = controller = app.build_standup(cfg, hold_s=math.inf)
        try:
            return self._run_loop(cfg, rig, realtime, controller)
        finally:
            if self.walk is not None:
                self.walk.close()

    def _run_loop(self, cfg: config.Config, rig: app.Rig, realtime: rt.RealTime, controller) -> int:
        svc = cfg.service
        sup = app.build_supervisor(cfg, rig.driver)
        loop = self.loop = ControlLoop(rig.clock, rig.driver, controller, sup, cfg.loop.rate_hz,
                                       cfg.loop.stats_capacity, on_tick=self._on_tick)
        self.supervisor = sup
        if self.stopping:   # a signal between the last start-up check and here
            controller.request_sit()
        wd = watchdog_timeout_s()
        if wd is not None:
            self.heartbeat = Heartbeat(self.notifier, wd * svc.watchdog_fraction, loop.period_s,
                                       svc.watchdog_max_miss_ratio)
            log.info("watchdog: WatchdogSec %.2f s, WATCHDOG=1 every %.2f s while at most %.0f%% "
                     "of deadlines are missed", wd, self.heartbeat.interval_s,
                     100 * svc.watchdog_max_miss_ratio)
        telemetry_dir = logfiles.state_dir(svc.telemetry_dir)
        self.telemetry = logfiles.open_telemetry(telemetry_dir, svc.telemetry_hz,
                                                 svc.telemetry_max_bytes, svc.telemetry_keep)
        if svc.viz:       # the telemetry records, live: its own thread, off the control thread
            from runtime.viz.live import LiveSink, LiveView
            self.telemetry = LiveSink(self.telemetry, LiveView(svc.viz_host, svc.viz_port).start())
            if self.walk is not None:
                self.walk.show(self.telemetry.live)      # frames, clouds and maps: the view only
        self._decimation = max(1, int(round(cfg.loop.rate_hz / svc.telemetry_hz))) \
            if svc.telemetry_hz > 0 else 0

        def control_thread() -> None:
            try:
                realtime.setup_control_thread()
                loop.prepare()
                # the service was started: the one explicit arm of this run, just before the
                # first command so the firmware's command watchdog never sees a gap
                rig.driver.arm()
                loop.run()
            except BaseException as e:  # noqa: BLE001 - reported by the main thread
                self.thread_error = e
                log.exception("control thread failed")

        thread = threading.Thread(target=control_thread, name="control", daemon=True)
        thread.start()
        try:
            ready_by = time.monotonic() + svc.ready_timeout_s
            while not self.first_tick.wait(0.02):
                if not thread.is_alive() or self.stopping:
                    break
                if time.monotonic() > ready_by:   # the except below stops and goes limp
                    raise NotReady(f"the control loop made no good tick within {svc.ready_timeout_s} s "
                                   f"(safety {sup.mode.value}: {sup.reason or 'no reading'})")
            if self.first_tick.is_set() and not self.stopping:
                self.notifier.ready(self.status_line())
                log.info("ready: control loop at %.0f Hz; real-time: %s", cfg.loop.rate_hz,
                         realtime.summary())
            next_status = time.monotonic() + svc.status_period_s
            forced = False
            while thread.is_alive():
                thread.join(0.05)
                now = time.monotonic()
                if self.stopping and not forced and (sup.mode == Mode.LIMP or now > self.stop_at):
                    forced = True
                    log.warning("stop: %s; going limp without sitting",
                                "safety is limp" if sup.mode == Mode.LIMP else
                                f"not sat down within stop_timeout_s {svc.stop_timeout_s} s")
                    loop.stop()
                if now >= next_status:
                    next_status = now + svc.status_period_s
                    self.notifier.status(self.status_line())
        except BaseException:
            # a failure here, in the main thread, must not leave the robot on its last setpoint
            loop.stop()
            thread.join(1.0)
            self._go_limp(rig, loop)
            raise
        self._go_limp(rig, loop)
        s = loop.stats.summary()
        log.info("stopped: %d ticks, %d missed deadlines, lateness p99 %.0f µs max %.0f µs, "
                 "compute p99 %.0f µs, tick CPU p99 %.0f µs max %.0f µs (%d ticks over one "
                 "period); %s", s["ticks"], s["missed"], s["lateness_p99_s"] * 1e6,
                 s["lateness_max_s"] * 1e6, s["compute_p99_s"] * 1e6, s["tick_cpu_p99_s"] * 1e6,
                 s["tick_cpu_max_s"] * 1e6, s["ticks_over_period"], self.status_line())
        self._write_summary(telemetry_dir, s, rig, realtime)
        if sup.latched:
            why = self.fault_text()
            if sup.latched & OPERATOR_FAULTS:
                # an e-stop or an overheated motor: someone must look at the robot before it
                # moves again, so systemd does not restart this one (RestartPreventExitStatus)
                log.error("stopped on a firmware fault: %s; limp. Check the robot, then "
                          "`systemctl restart rockstep` to re-arm", why)
                self.notifier.status(f"FIRMWARE FAULT {why}: limp, exit {EXIT_OPERATOR_FAULT}; "
                                     "check the robot, then restart to re-arm")
                return EXIT_OPERATOR_FAULT
            log.error("stopped on a firmware fault: %s; limp. Restart the service to re-arm", why)
            self.notifier.status(f"FIRMWARE FAULT {why}: limp, exit {EXIT_FIRMWARE_FAULT}; "
                                 "a restart re-arms")
            return EXIT_FIRMWARE_FAULT
        if self.thread_error is not None:
            return EXIT_FAILED
        if not self.stopping:
            log.error("the control loop ended without a stop request (phase %s)", controller.phase)
            return EXIT_FAILED
        return EXIT_OK

    def _write_summary(self, directory, loop_stats: dict, rig: app.Rig, realtime: rt.RealTime) -> None:
        """DIR/last-run.json: what the last run achieved, for the bench and for a post-mortem."""
        hb = self.heartbeat
        summary = {"loop": {"rate_hz": self.cfg.loop.rate_hz, **loop_stats,
                            "read_timeouts": self.loop.read_timeouts,
                            "driver_errors": self.loop.driver_errors},
                   "driver": rig.driver.health.as_dict(),
                   "safety": {"mode": self.supervisor.mode.value, "reason": self.supervisor.reason,
                              "faults": self.supervisor.faults,
                              "firmware_fault": self.fault_text() if self.supervisor.latched
                              else None},
                   "phase": self.controller.phase,
                   "watchdog": {"interval_s": hb.interval_s if hb else None,
                                "pings": hb.pings if hb else 0, "withheld": hb.withheld if hb else 0},
                   "telemetry": {"written": self.telemetry.written, "dropped": self.telemetry.dropped},
                   "realtime": dict(realtime.outcome)}
        if self.walk is not None:
            summary["walk"] = self.walk.report()
        try:
            directory.mkdir(parents=True, exist_ok=True)
            (directory / "last-run.json").write_text(json.dumps(summary, indent=2) + "\n")
        except OSError as e:
            log.warning("cannot write %s/last-run.json: %s", directory, e)

    def _on_tick(self, i: int, state, cmd: JointCommand) -> None:
        """Runs in the control thread after every tick: keep it short and allocation-light."""
        loop = self.loop
        latched = bool(self.supervisor.latched)
        if latched:
            loop.stop()         # the firmware no longer takes commands: end the run (limp, exit 6)
        if self.walk is not None and state is not None:
            self.walk.on_tick(state.t_s)       # after the command went out: never in the tick
        if state is not None:
            self.last_q = state.q
            if not self.first_tick.is_set() and self.supervisor.mode == Mode.RUN:
                self.first_tick.set()
        if self.heartbeat is not None and self.first_tick.is_set() and not latched:
            self.heartbeat.tick(i + 1, loop.stats.missed)
        if self._decimation and i % self._decimation == 0:
            rec = {"tick": i, "mode": self.supervisor.mode.value, "phase": self.controller.phase,
                   "q_cmd": cmd.q, "kp": cmd.kp, "tau_ff": cmd.tau_ff}
            if state is not None:
                rec.update(t_s=state.t_s, q=state.q, qd=state.qd, tau=state.tau,
                           faults=int(state.faults))
            if self.walk is not None:
                rec.update(self.walk.pose_fields())
            self.telemetry.put(rec)

    def _go_limp(self, rig: app.Rig, loop: ControlLoop) -> None:
        send_limp(rig.driver, self.last_q, loop.period_s)

    def fault_text(self) -> str:
        """The latched firmware fault, with the hub's own reason where it sent one."""
        text = fault_names(self.supervisor.latched)
        report = getattr(self.loop.driver, "last_fault", None)
        return f"{text} ({report.reason})" if report is not None and report.reason else text

    def status_line(self) -> str:
        loop, sup = self.loop, getattr(self, "supervisor", None)
        if loop is None or sup is None:
            return "starting"
        h = loop.driver.health
        hb = self.heartbeat
        walk = ""
        if self.walk is not None:
            w = self.walk.report()
            walk = f", steps {w['steps']} x {w['estimated_x_m']:.2f} m"
        fault = f" FIRMWARE FAULT {self.fault_text()}" if sup.latched else ""
        return (f"{self.controller.phase}{walk}, safety {sup.mode.value}{fault}: ticks {loop.ticks} "
                f"missed {loop.stats.missed} read_timeouts {loop.read_timeouts} "
                f"driver_errors {loop.driver_errors} faults {sup.faults} "
                f"bad_readings {h.bad_readings} rejected {h.rejected_commands} "
                f"disconnects {h.disconnects} telemetry_dropped {self.telemetry.dropped} "
                f"watchdog_withheld {hb.withheld if hb else 0}")


def send_limp(driver, q_last, period_s: float) -> int:
    """Zero stiffness at the last measured pose q_last (None: mid-range), sent for LIMP_S (a
    frame may be lost); the number of commands that went out."""
    lim = driver.limits
    q = q_last if q_last is not None else 0.5 * (lim.q_min + lim.q_max)
    cmd = JointCommand.limp(np.clip(np.nan_to_num(q), lim.q_min, lim.q_max))
    t_end = time.monotonic() + LIMP_S
    sent = 0
    while True:
        try:
            driver.write(cmd)
            sent += 1
        except DriverError as e:
            log.error("limp command failed: %s", e)
            break
        if time.monotonic() >= t_end:
            break
        time.sleep(period_s)
    log.info("limp (%d commands)", sent)
    return sent


def load_config(path: str) -> config.Config:
    cfg = config.load(path)
    rt.check_config(cfg.service)
    if cfg.driver.kind == "sim" and cfg.loop.clock != "wall":
        # a service runs in real time; lockstep belongs to tests and evaluations
        log.info("serve: [loop] clock %r -> 'wall'", cfg.loop.clock)
        cfg = config.override(cfg, loop__clock="wall")
    if cfg.service.behaviour == "walk":
        from runtime.walk import check_config
        check_config(cfg, cfg.driver.kind == "sim")
    if cfg.driver.kind != "sim":
        # the real rig builds the configured camera: its calibration must load (no device opened)
        app.check_camera(cfg)
    if cfg.service.stop_timeout_s < cfg.control.sit_s:
        raise config.ConfigError(f"[service] stop_timeout_s: {cfg.service.stop_timeout_s} s is "
                                 f"shorter than [control] sit_s {cfg.control.sit_s} s")
    return cfg


def wait_for_joints(driver, timeout_s: float, check_stop=lambda: None):
    """The first reading with every joint finite and no bad-reading fault, or NotReady."""
    t_end = time.monotonic() + timeout_s
    problem = "no reading"
    while True:
        check_stop()
        try:
            state = driver.read()
        except DriverTimeout:
            problem = "no reading within the read timeout"
        else:
            silent = ~np.isfinite(state.q)
            if silent.any():
                names = ", ".join(JOINT_NAMES[i] for i in np.flatnonzero(silent))
                problem = f"joints not reporting: {names}"
            elif state.faults & Fault.BAD_READING:
                problem = "readings flagged bad (out of range or not finite)"
            else:
                log.info("all %d joints report", len(state.q))
                return state
        if time.monotonic() > t_end:
            raise NotReady(f"the robot did not report every joint within {timeout_s} s: {problem}")
        time.sleep(0.01)
