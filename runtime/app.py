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
    from sim_backend.camera import SimStereoCamera, mount_transform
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
    driver = SimDriver(world, realtime=realtime, read_timeout_s=cfg.driver.read_timeout_s)
    camera = None
    if cfg.camera.kind == "sim":
        c = cfg.camera
        camera = SimStereoCamera(world, camera_intrinsics(cfg),
                                 mount_transform(c.mount_xyz_m, c.mount_pitch_deg),
                                 baseline_m=c.baseline_m, min_range_m=c.min_range_m,
                                 max_range_m=c.max_range_m)
    clock: Clock = (WallClock(cfg.loop.spin_s, idle=driver.catch_up) if realtime
                    else SimClock(1.0 / cfg.loop.rate_hz, driver.advance))
    return Rig(clock=clock, driver=driver, camera=camera, world=world)


def build_rig(cfg: Config) -> Rig:
    """The rig the configured [driver] kind names, not yet opened. A missing device raises
    DriverOpenError naming it; a kind this build cannot drive yet raises ConfigError."""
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
    # The serial and CAN transports (issue 7) plug in here.
    raise ConfigError(f"[driver] kind: {kind!r} is not available in this build yet "
                      "(only 'sim'; the serial and CAN drivers are still to come)")


def build_supervisor(cfg: Config, driver: RobotDriver) -> Supervisor:
    return Supervisor(driver.limits, max_tilt_rad=math.radians(cfg.control.max_tilt_deg),
                      hold_ticks=int(0.1 * cfg.loop.rate_hz))


def build_standup(cfg: Config, hold_s: float | None = None):
    """The stand-up behaviour; hold_s overrides [control] hold_s (math.inf: until request_sit)."""
    from control.standup import StandUp
    from firmware_iface.robot import BODY
    c = cfg.control
    hold = c.hold_s if hold_s is None else hold_s
    return StandUp(cfg.gait.body_height_m, c.stand_s, hold, c.sit_s, c.kp, c.kd,
                   mass_kg=BODY.total_mass_kg, gravity_comp=c.gravity_comp)
