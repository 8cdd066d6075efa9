"""Factories: configuration sections in, components out (clock, driver, camera, controller).

Simulation pieces are imported lazily so the robot build never loads pybullet.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

from firmware_iface.camera import CameraIntrinsics, StereoCamera
from firmware_iface.driver import RobotDriver
from runtime.clock import Clock, SimClock, WallClock
from runtime.config import Config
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


def build_supervisor(cfg: Config, driver: RobotDriver) -> Supervisor:
    return Supervisor(driver.limits, max_tilt_rad=math.radians(cfg.control.max_tilt_deg),
                      hold_ticks=int(0.1 * cfg.loop.rate_hz))


def build_standup(cfg: Config):
    from control.standup import StandUp
    from firmware_iface.robot import BODY
    c = cfg.control
    return StandUp(cfg.gait.body_height_m, c.stand_s, c.hold_s, c.sit_s, c.kp, c.kd,
                   mass_kg=BODY.total_mass_kg, gravity_comp=c.gravity_comp)
