"""Factories: configuration sections in, components out (clock, driver, camera, controller).

Simulation pieces are imported lazily so the robot build never loads pybullet.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from firmware_iface.camera import CameraIntrinsics, StereoCamera
from firmware_iface.driver import RobotDriver
from firmware_iface.errors import DriverOpenError
from runtime.clock import Clock, SimClock, WallClock
from runtime.config import Config, ConfigError
from runtime.safety import Supervisor

log = logging.getLogger(__name__)


@dataclass
class Rig:
    """What the controller runs against. `world` is set only in simulation (ground truth)."""

    clock: Clock
    driver: RobotDriver
    camera: StereoCamera | None
    world: Any = None

    def close(self) -> None:
        self.driver.close()
        if self.camera is not None:
            self.camera.close()
        if self.world is not None:
            self.world.close()


def camera_intrinsics(cfg: Config) -> CameraIntrinsics:
    c = cfg.camera
    return CameraIntrinsics.from_fov(c.width, c.height, math.radians(c.hfov_deg))


def build_sim_rig(cfg: Config, terrain=None, spawn_xy=(0.0, 0.0)) -> Rig:
    """pybullet world + SimDriver (+ SimStereoCamera), with the robot resting at spawn_xy."""
    from control.standup import REST_Q
    from firmware_iface.camera import mount_transform
    from sim_backend.camera import SimStereoCamera
    from sim_backend.driver import SimDriver
    from sim_backend.terrain import build_course
    from sim_backend.world import SimWorld

    s = cfg.sim
    if terrain is None:
        terrain = build_course(s.terrain, s.terrain_seed, s.terrain_height_m, cfg.perception.cell_m)
    world = SimWorld(terrain, physics_hz=s.physics_hz, friction=s.friction,
                     rotor_inertia_kgm2=s.rotor_inertia_kgm2, gui=s.gui)
    z = world.rest_height(REST_Q, *spawn_xy)
    world.reset_robot(REST_Q, (spawn_xy[0], spawn_xy[1], z))
    realtime = cfg.loop.clock == "wall"
    driver = SimDriver(world, read_timeout_s=cfg.driver.read_timeout_s)
    camera = None
    if cfg.camera.kind == "sim":
        c = cfg.camera
        kwargs = dict(baseline_m=c.baseline_m, min_range_m=c.min_range_m,
                      max_range_m=c.max_range_m, mode=c.stereo)
        if c.calibration.strip() and c.stereo == "rendered":
            from sim_backend.camera import SensorModel
            kwargs["sensor"] = SensorModel(camera_calibration(cfg), c.sim_noise_grey,
                                           c.sim_right_gain, c.sim_right_offset_grey,
                                           seed=cfg.sim.terrain_seed)
        T_body_cam = mount_transform(c.mount_xyz_m, c.mount_pitch_deg)
        if async_capture(cfg):
            # pybullet renders holding the GIL: the camera gets a process (and a client) of its own
            from sim_backend.camera_proc import SimCameraProcess
            camera = SimCameraProcess(world, camera_intrinsics(cfg), T_body_cam,
                                      timeout_s=c.timeout_s, nice=cfg.perception.helper_nice,
                                      cpus=cpu_placement(cfg)[1], **kwargs)
        else:
            camera = SimStereoCamera(world, camera_intrinsics(cfg), T_body_cam, **kwargs)
    clock: Clock = (WallClock(cfg.loop.spin_s, idle=driver.catch_up) if realtime
                    else SimClock(1.0 / cfg.loop.rate_hz, driver.advance))
    return Rig(clock=clock, driver=driver, camera=camera, world=world)


def cpu_placement(cfg: Config) -> tuple[set | None, set | None]:
    """(control process cores, helper process cores) on the wall clock, from [service] loop_cpu
    and worker_cpu as the service uses them; (None, None) in lockstep or where they do not fit."""
    if cfg.loop.clock != "wall":
        return None, None
    from runtime.rt import RealTime
    return RealTime(cfg.service).cpus()


def async_capture(cfg: Config) -> bool:
    """[perception] capture resolved: off the control thread?"""
    mode = cfg.perception.capture
    return mode == "async" or (mode == "auto" and cfg.loop.clock == "wall")


def build_capture(cfg: Config, camera: StereoCamera):
    """The capture source OnboardPerception triggers and polls (runtime.capture protocol)."""
    from runtime.capture import InlineCapture, ThreadedCapture
    if hasattr(camera, "trigger"):           # asynchronous by itself (the sim render process)
        return camera
    if async_capture(cfg):
        return ThreadedCapture(camera)
    return InlineCapture(camera)


def build_rig(cfg: Config) -> Rig:
    """The rig the configured [driver] kind names, not yet opened. A missing device raises
    DriverOpenError naming it."""
    kind = cfg.driver.kind
    if kind == "sim":
        return build_sim_rig(cfg)
    d = cfg.driver
    if kind == "serial" and not Path(d.port).exists():
        raise DriverOpenError(f"[driver] port: {d.port} does not exist (motor hub unplugged or "
                              "unpowered? deploy/99-rockstep.rules makes /dev/rockstep-hub)")
    if kind == "can" and d.can_interface == "socketcan" and \
            not Path("/sys/class/net", d.can_channel).exists():
        raise DriverOpenError(f"[driver] can_channel: no network interface {d.can_channel!r} "
                              "(CAN adapter missing or not configured: ip link set "
                              f"{d.can_channel} up type can bitrate 1000000)")
    return build_hw_rig(cfg)


def build_supervisor(cfg: Config, driver: RobotDriver) -> Supervisor:
    return Supervisor(driver.limits, max_tilt_rad=math.radians(cfg.control.max_tilt_deg),
                      hold_ticks=int(0.1 * cfg.loop.rate_hz))


def build_standup(cfg: Config, hold_s: float | None = None):
    """The stand-up behaviour; hold_s overrides [control] hold_s (math.inf: until request_sit)."""
    from control.standup import StandUp
    from firmware_iface.robot import BODY
    from runtime.warmup import TICK_MODULES, warm_all
    warm_all(TICK_MODULES)          # its kernels compiled (or loaded) before any loop runs it
    c = cfg.control
    hold = c.hold_s if hold_s is None else hold_s
    return StandUp(cfg.gait.body_height_m, c.stand_s, hold, c.sit_s, c.kp, c.kd,
                   mass_kg=BODY.total_mass_kg, gravity_comp=c.gravity_comp)


# -- hardware drivers and the firmware emulator ------------------------------------------------
def can_ids(cfg: Config):
    from firmware_iface.can_protocol import CanIds
    from runtime.config import ConfigError

    d = cfg.driver
    ids = CanIds(host_id=d.can_host_id, joint_ids=tuple(d.can_joint_ids),
                 foot_ids=tuple(d.can_foot_ids), imu_id=d.can_imu_id)
    try:
        ids.check()
    except ValueError as e:
        raise ConfigError(f"[driver] can_*_ids: {e}") from None
    return ids


def mit_ranges(cfg: Config):
    from firmware_iface.can_protocol import MitRanges

    d = cfg.driver
    return MitRanges(p_max_rad=d.can_p_max_rad, v_max_rads=d.can_v_max_rads, kp_max=d.can_kp_max,
                     kd_max=d.can_kd_max, t_max_nm=d.can_t_max_nm)


def build_driver(cfg: Config, clock: Clock | None = None) -> RobotDriver:
    """The serial or CAN driver of [driver] kind (the simulated robot is built by build_sim_rig)."""
    from runtime.config import ConfigError

    d = cfg.driver
    if d.kind == "serial":
        from firmware_iface.serial_driver import SerialDriver
        return SerialDriver(d.port, baud=d.baud, read_timeout_s=d.read_timeout_s,
                            reconnect_s=d.reconnect_s, hello_timeout_s=d.hello_timeout_s,
                            imu_stale_s=d.imu_stale_s, foot_stale_s=d.foot_stale_s)
    if d.kind == "can":
        from firmware_iface.can_driver import CanDriver
        return CanDriver(d.can_interface, d.can_channel, ids=can_ids(cfg), ranges=mit_ranges(cfg),
                         read_timeout_s=d.read_timeout_s, reconnect_s=d.reconnect_s, clock=clock,
                         imu_stale_s=d.imu_stale_s, foot_stale_s=d.foot_stale_s,
                         node_watchdog_s=d.can_node_watchdog_s or None,
                         bitrate=d.can_bitrate or None, receive_filters=d.can_filters,
                         config_context=d.can_config_context or None)
    raise ConfigError(f"[driver] kind: {d.kind!r} has no hardware driver (use build_sim_rig)")


def build_hw_rig(cfg: Config) -> Rig:
    """A real (or emulated-firmware) robot behind serial or CAN, under the wall clock, with the
    [camera] kind = opencv stereo camera (not yet opened) when one is configured."""
    camera = build_opencv_camera(cfg) if cfg.camera.kind == "opencv" else None
    clock = WallClock(cfg.loop.spin_s)
    return Rig(clock=clock, driver=build_driver(cfg, clock), camera=camera)


# -- the real stereo camera --------------------------------------------------------------------
def camera_calibration(cfg: Config):
    """[camera] calibration loaded and checked against [camera] width and height (the worker's
    frame slot has that size), as ConfigErrors naming the key. Opens no device."""
    from perception.calib_io import load_calibration
    from perception.stereo import CalibrationError, Rectifier

    c = cfg.camera
    if not c.calibration.strip():
        raise ConfigError("[camera] calibration: kind = 'opencv' needs the stereo calibration YAML "
                          "that `rockstep calibrate` writes")
    # kind = sim reads it too (the rendered pair goes through it)
    path = Path(c.calibration).expanduser()
    try:
        # any layout perception.calib_io reads; a file without an image size takes the
        # configured one (the worker's frame slot has that size anyway)
        calib = load_calibration(path, image_size=(c.width, c.height))
        Rectifier(calib)
    except CalibrationError as e:
        raise ConfigError(f"[camera] calibration: {e}") from None
    if tuple(calib.image_size) != (c.width, c.height):
        w, h = calib.image_size
        raise ConfigError(f"[camera] width, height: {c.width}x{c.height}, but [camera] calibration "
                          f"{path} is for {w}x{h} images; set them to the calibrated size")
    return calib


def camera_devices(cfg: Config) -> tuple[str | int, str | int | None]:
    """[camera] device (and device_right) as cv2.VideoCapture takes them: an index or a path."""
    c = cfg.camera

    def one(key: str, text: str) -> str | int:
        t = text.strip()
        if not t:
            raise ConfigError(f"[camera] {key}: empty; give a capture index (0) or a path "
                              "(/dev/video0, a video file)")
        if t.isdigit():
            return int(t)
        if t.startswith("-") or t.lstrip("-").isdigit():
            raise ConfigError(f"[camera] {key}: {text!r} is not a capture index (0, 1, ...) or a path")
        if any(ch in t for ch in "\n\r\t\0"):
            raise ConfigError(f"[camera] {key}: {text!r} holds control characters")
        return str(Path(t).expanduser()) if t.startswith(("/", "~", ".")) else t

    left = one("device", c.device)
    right = one("device_right", c.device_right) if c.layout == "two_devices" else None
    if right is not None and right == left:
        raise ConfigError(f"[camera] device_right: the same device as [camera] device ({left!r})")
    return left, right


def check_camera(cfg: Config) -> None:
    """What building the configured camera would refuse, without opening any device."""
    if cfg.camera.kind == "opencv":
        camera_calibration(cfg)
        camera_devices(cfg)
    elif cfg.camera.kind == "sim" and cfg.camera.calibration.strip():
        camera_calibration(cfg)


def build_opencv_camera(cfg: Config):
    """OpenCVStereoCamera from [camera]: calibration, device(s), layout, mount, timeout."""
    from firmware_iface.camera import mount_transform
    from perception.camera import OpenCVStereoCamera

    c = cfg.camera
    calib = camera_calibration(cfg)
    left, right = camera_devices(cfg)
    return OpenCVStereoCamera(left, calib, mount_transform(c.mount_xyz_m, c.mount_pitch_deg),
                              layout=c.layout, device_right=right, timeout_s=c.timeout_s)


def build_emulator(cfg: Config, pty_link: str | None = None, serial: bool = True, can_bus=None,
                   faults=None, terrain=None):
    """pybullet world + firmware emulator with the robot resting on the ground, disarmed.

    serial: a pty endpoint (its path in `emu.serial.link.path`, optionally symlinked at
    pty_link); can_bus: a python-can bus for the actuator-node endpoint."""
    from control.standup import REST_Q
    from sim_backend.firmware_emu import (CanFirmware, Emulator, FaultInjection, FirmwareCore,
                                          PtyLink, SerialFirmware)
    from sim_backend.terrain import build_course
    from sim_backend.world import SimWorld

    s, d = cfg.sim, cfg.driver
    if terrain is None:
        terrain = build_course(s.terrain, s.terrain_seed, s.terrain_height_m, cfg.perception.cell_m)
    world = SimWorld(terrain, physics_hz=s.physics_hz, friction=s.friction,
                     rotor_inertia_kgm2=s.rotor_inertia_kgm2, gui=s.gui)
    world.reset_robot(REST_Q, (0.0, 0.0, world.rest_height(REST_Q)))
    core = FirmwareCore(world, watchdog_s=d.watchdog_s, fault_action=d.fault_action,
                        damping_kd=d.damping_kd)
    faults = faults or FaultInjection()
    emu = Emulator(world, core)
    if serial:
        emu.serial = SerialFirmware(core, PtyLink(pty_link), telemetry_hz=d.telemetry_hz,
                                    faults=faults)
    if can_bus is not None:
        emu.can = CanFirmware(core, can_bus, ids=can_ids(cfg), ranges=mit_ranges(cfg),
                              faults=faults)
    return emu
