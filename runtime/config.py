"""Configuration: one TOML file validated once into frozen dataclasses, one per section.

Defaults live here and only here. Every key declares its unit and its allowed values; an unknown
key, a wrong type or an out-of-range value raises ConfigError naming `[section] key` and what is
allowed, before anything touches a simulator or a motor.
"""
from __future__ import annotations

import contextlib
import dataclasses
import math
import tomllib
from dataclasses import dataclass, field, fields
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any


class ConfigError(ValueError):
    """A configuration file or override is invalid; the message names the key."""


def param(default, *, unit: str = "", doc: str = "", lo=None, hi=None, choices=None, length=None):
    """A config key: default, unit, one-line doc and allowed values (range, choices, tuple length)."""
    return field(default=default, metadata=dict(unit=unit, doc=doc, lo=lo, hi=hi,
                                                 choices=choices, length=length))


@dataclass(frozen=True)
class LoopConfig:
    rate_hz: float = param(500.0, unit="Hz", lo=50.0, hi=2000.0, doc="control loop rate")
    clock: str = param("sim", choices=("sim", "wall"),
                       doc="sim: lockstep with the simulator; wall: absolute real-time deadlines")
    spin_s: float = param(0.0003, unit="s", lo=0.0, hi=0.005,
                          doc="busy-wait this long before each deadline instead of sleeping")
    stats_capacity: int = param(1 << 20, unit="ticks", lo=1024, hi=1 << 24,
                                doc="per-tick samples kept for lateness/compute statistics")


@dataclass(frozen=True)
class DriverConfig:
    kind: str = param("sim", choices=("sim", "serial", "can"), doc="robot transport")
    read_timeout_s: float = param(0.05, unit="s", lo=0.001, hi=1.0, doc="driver read timeout")
    port: str = param("/dev/rockstep-hub", doc="serial device of the motor hub (kind = serial)")
    baud: int = param(2_000_000, unit="baud", lo=9600, hi=12_000_000,
                      doc="serial baud rate (a UART must carry [loop] rate_hz frames each way)")
    can_interface: str = param("socketcan", doc="python-can interface (kind = can): socketcan, "
                               "virtual, pcan, kvaser, slcan, … (any of can.VALID_INTERFACES); "
                               "empty: python-can's configuration (can.conf, ~/.canrc, CAN_INTERFACE)")
    can_channel: str = param("can0", doc="CAN channel (kind = can); empty: python-can's configuration")
    can_bitrate: int = param(0, unit="bit/s", lo=0, hi=8_000_000,
                             doc="CAN bit rate for interfaces that set it (pcan, kvaser, slcan, …); "
                                 "0: the interface's own (socketcan: `ip link`) or python-can's "
                                 "configuration")
    can_filters: str = param("off", choices=("off", "auto"),
                             doc="receive filters: auto passes only the ids the driver reads (node "
                                 "replies, feet, IMU), in the controller where the interface can; "
                                 "off counts every other id as unexpected")
    can_config_context: str = param("", doc="section of python-can's configuration file to read "
                                            "(empty: its [default])")
    reconnect_s: float = param(0.2, unit="s", lo=0.01, hi=10.0,
                               doc="serial/CAN: retry a lost port this often (reconnects disarmed)")
    hello_timeout_s: float = param(0.5, unit="s", lo=0.01, hi=10.0,
                                   doc="serial: wait this long for the hub's Hello on connect")
    watchdog_s: float = param(0.1, unit="s", lo=0.005, hi=2.0,
                              doc="firmware emulator: command watchdog (only command frames feed it)")
    fault_action: str = param("damping", choices=("damping", "off"),
                              doc="firmware emulator: safe output after a watchdog trip or disarm")
    damping_kd: float = param(0.1, unit="N·m·s/rad", lo=0.0, hi=2.0,
                              doc="firmware emulator: joint damping of the safe output")
    telemetry_hz: float = param(500.0, unit="Hz", lo=10.0, hi=10_000.0,
                                doc="firmware emulator: RobotState stream rate while no command "
                                    "arrives (each command is answered with a state)")
    can_host_id: int = param(0, lo=0, hi=0x7FF, doc="CAN id the actuator nodes reply on")
    can_joint_ids: tuple = param(tuple(range(1, 13)), length=12,
                                 doc="CAN node id of each joint, in joint order (FL, FR, HL, HR)")
    can_foot_ids: tuple = param((0x21, 0x22, 0x23, 0x24), length=4,
                                doc="CAN ids of the foot force sensors, in leg order")
    can_imu_id: int = param(0x30, lo=0, hi=0x7FD,
                            doc="CAN id of the IMU quaternion; gyro on +1, acceleration on +2")
    can_p_max_rad: float = param(12.5, unit="rad", lo=0.1, hi=100.0,
                                 doc="MIT fixed-point position span ±p_max (as in the nodes' firmware)")
    can_v_max_rads: float = param(20.0, unit="rad/s", lo=0.1, hi=500.0,
                                  doc="MIT fixed-point velocity span ±v_max")
    can_kp_max: float = param(50.0, unit="N·m/rad", lo=0.1, hi=5000.0,
                              doc="MIT fixed-point stiffness span 0 .. kp_max")
    can_kd_max: float = param(2.0, unit="N·m·s/rad", lo=0.01, hi=100.0,
                              doc="MIT fixed-point damping span 0 .. kd_max")
    can_t_max_nm: float = param(2.0, unit="N·m", lo=0.01, hi=200.0,
                                doc="MIT fixed-point torque span ±t_max")
    imu_stale_s: float = param(0.03, unit="s", lo=0.001, hi=1.0,
                               doc="serial/CAN: a reading whose IMU sample is older than this is "
                                   "stale (Fault.STALE: hold, then limp)")
    foot_stale_s: float = param(0.03, unit="s", lo=0.001, hi=1.0,
                                doc="serial/CAN: ... and likewise for any foot sensor's sample")
    can_node_watchdog_s: float = param(0.1, unit="s", lo=0.0, hi=2.0,
                                       doc="CAN: the actuator nodes' command timeout (their replies "
                                           "carry no fault bits, so a command gap near it is taken "
                                           "as a trip: limp until re-armed); 0: nodes have none")


@dataclass(frozen=True)
class CameraConfig:
    kind: str = param("sim", choices=("sim", "opencv", "none"), doc="stereo camera source")
    stereo: str = param("rendered", choices=("ideal", "rendered"),
                        doc="sim camera: rendered textured stereo pair (matched by SGBM, like the "
                            "robot's camera) or an ideal depth image (for ablations)")
    width: int = param(320, unit="px", lo=16, hi=4096, doc="image width")
    height: int = param(240, unit="px", lo=16, hi=4096, doc="image height")
    hfov_deg: float = param(62.0, unit="deg", lo=10.0, hi=150.0, doc="horizontal field of view")
    baseline_m: float = param(0.06, unit="m", lo=0.01, hi=0.5, doc="stereo baseline")
    mount_xyz_m: tuple = param((0.13, 0.0, 0.03), unit="m", length=3,
                               doc="camera centre in the body frame")
    mount_pitch_deg: float = param(40.0, unit="deg", lo=0.0, hi=90.0,
                                   doc="camera tilt down from the body's forward axis")
    min_range_m: float = param(0.08, unit="m", lo=0.01, hi=5.0, doc="nearest valid depth")
    max_range_m: float = param(1.2, unit="m", lo=0.1, hi=20.0, doc="farthest valid depth")
    calibration: str = param("", doc="OpenCV stereo calibration YAML (kind = opencv; kind = sim, "
                                     "stereo = rendered: the simulated pair is rendered through its "
                                     "lens distortion and camera poses and rectified as a real "
                                     "camera's is)")
    sim_noise_grey: float = param(0.0, unit="grey levels", lo=0.0, hi=50.0,
                                  doc="simulated pair with a calibration: Gaussian sensor noise")
    sim_right_gain: float = param(1.0, lo=0.5, hi=2.0,
                                  doc="... the right image's gain against the left's")
    sim_right_offset_grey: float = param(0.0, unit="grey levels", lo=-50.0, hi=50.0,
                                         doc="... and its offset")
    device: str = param("", doc="capture device index or path (kind = opencv)")
    layout: str = param("side_by_side", choices=("side_by_side", "two_devices"),
                        doc="opencv camera: one side-by-side UVC frame, or device + device_right")
    device_right: str = param("", doc="right capture device (layout = two_devices)")
    timeout_s: float = param(1.0, unit="s", lo=0.01, hi=30.0,
                             doc="a grab waiting longer than this is a CameraTimeout")


@dataclass(frozen=True)
class PerceptionConfig:
    mode: str = param("onboard", choices=("off", "onboard", "no-fill", "oracle"),
                      doc="where the terrain map comes from")
    cell_m: float = param(0.005, unit="m", lo=0.001, hi=0.05, doc="height-map cell size")
    latency_budget_s: float = param(0.25, unit="s", lo=0.0, hi=5.0,
                                    doc="lockstep: a frame's result is applied this long after capture")
    stereo_mode: str = param("hh4", choices=("sgbm", "3way", "hh", "hh4"),
                             doc="OpenCV SGBM variant of the full-resolution pass (5 paths, "
                                 "3-way, 8 paths, 4 paths); the near pass is always hh")
    stereo_num_disparities: int = param(96, unit="px", lo=16, hi=256,
                                        doc="disparity search width (multiple of 16); ground nearer "
                                            "than f B / (min + num) is mismatched, so cover it")
    stereo_min_disparity: int = param(16, unit="px", lo=0, hi=256,
                                      doc="smallest disparity searched (sets the farthest range)")
    stereo_block_size: int = param(5, unit="px", lo=1, hi=21, doc="SGBM block size (odd)")
    stereo_lr_max_diff_px: int = param(1, unit="px", lo=0, hi=16,
                                       doc="left-right consistency tolerance")
    stereo_uniqueness_pct: int = param(15, unit="%", lo=0, hi=100,
                                       doc="best match must beat the second best by this margin")
    stereo_texture_min_std: float = param(0.0, unit="grey levels", lo=0.0, hi=100.0,
                                          doc="pixels whose 7x7 grey-level deviation is lower are "
                                              "invalid (0: off; SGBM's uniqueness check decides)")
    disparity_sigma_px: float = param(0.25, unit="px", lo=0.01, hi=5.0,
                                      doc="stereo matching noise: depth variance = (z^2 sigma / f B)^2")
    coarse_stride_px: int = param(5, unit="px", lo=1, hi=32,
                                  doc="pixel step of the coarse (ICP) cloud")
    fine_stride_px: int = param(1, unit="px", lo=1, hi=8, doc="pixel step of the fine (map) cloud")
    map_max_range_m: float = param(0.8, unit="m", lo=0.1, hi=20.0,
                                   doc="points beyond this range are not used for ICP or the map")
    icp_max_dist_m: float = param(0.05, unit="m", lo=0.001, hi=1.0, doc="ICP association radius")
    icp_max_tangent_m: float = param(0.01, unit="m", lo=0.001, hi=1.0,
                                     doc="ICP match must lie this close to the point's normal line")
    icp_kernel_m: float = param(0.001, unit="m", lo=1e-4, hi=0.5,
                                doc="ICP Cauchy kernel scale: small, so that the few source points "
                                    "on walls and occlusion edges (no map cell of their surface "
                                    "under them) barely pull the frame")
    icp_max_iterations: int = param(30, lo=1, hi=500, doc="ICP iteration cap")
    icp_weak_ratio: float = param(0.0, lo=0.0, hi=0.5,
                                  doc="ICP ignores directions constrained this weakly (eigenvalue "
                                      "ratio); 0: the guess prior alone holds them")
    jump_gate_m: float = param(0.05, unit="m", lo=0.001, hi=1.0,
                               doc="a frame whose ICP correction moves more is rejected")
    jump_gate_deg: float = param(5.0, unit="deg", lo=0.1, hi=90.0,
                                 doc="a frame whose ICP correction turns more is rejected")
    fusion_gate_sigma: float = param(4.0, lo=1.0, hi=100.0,
                                     doc="a cell measurement this many sigmas off the map is an outlier")
    fusion_gate_floor_m: float = param(0.01, unit="m", lo=0.0, hi=1.0,
                                       doc="... and only if it is also this far off")
    bound_stride: int = param(4, lo=1, hi=64,
                              doc="every n-th fine point casts a line-of-sight ray for the upper bound "
                                  "(and carves)")
    icp_target_max_slope: float = param(1.5, lo=0.05, hi=100.0,
                                        doc="map cells steeper than this (tan) are no ICP target")
    map_min_count: int = param(3, unit="frames", lo=1, hi=100,
                               doc="a cell is known once this many frames agree on its height")
    icp_prior_sigma_m: float = param(0.003, unit="m", lo=0.0, hi=1.0,
                                     doc="map ICP treats the dead-reckoning guess as a prior with "
                                         "this translation deviation (0: no prior)")
    icp_prior_sigma_deg: float = param(0.6, unit="deg", lo=0.0, hi=90.0,
                                       doc="... and this rotation deviation (yaw; roll and "
                                           "pitch: icp_prior_tilt_sigma_deg)")
    icp_residual_sigma_m: float = param(0.003, unit="m", lo=1e-5, hi=1.0,
                                        doc="effective point residual deviation the prior is weighed "
                                            "against (stereo errors are correlated, so above the rmse)")
    icp_target_normal_radius: int = param(2, unit="cells", lo=0, hi=10,
                                          doc="map ICP target normals from a plane fit over this "
                                              "radius where the map is flat (0: central differences)")
    stereo_edge_max_jump_px: float = param(2.0, unit="px", lo=0.0, hi=100.0,
                                           doc="pixels within 5 px of a larger disparity jump, or "
                                               "next to an invalid pixel, are dropped (0: kept)")
    stereo_near_strip: bool = param(False, doc="the full pass's unmatched left strip (min + num "
                                               "columns) takes the half-resolution pass's depth "
                                               "where it is nearer than stereo_near_strip_min_px")
    stereo_near_strip_min_px: float = param(60.0, unit="px", lo=0.0, hi=1000.0,
                                            doc="... at least this disparity (full-resolution "
                                                "px; farther, half-resolution depth is coarse)")
    stereo_edge_step_px: float = param(2.0, unit="px", lo=0.0, hi=100.0,
                                       doc="... where the window also holds a step between "
                                           "neighbouring pixels over this (a near surface's "
                                           "smooth slope is no jump; 0: the jump alone)")
    capture: str = param("auto", choices=("auto", "inline", "async"),
                         doc="camera capture: async = off the control thread (sim: a render "
                             "process; opencv: a grab thread), inline = grab in the tick; auto = "
                             "async on the wall clock, inline in lockstep")
    helper_nice: int = param(0, lo=0, hi=19,
                             doc="niceness of the perception worker and the sim camera's render "
                                 "process; raise it when they share the control loop's core "
                                 "([service] loop_cpu / worker_cpu = -1), where it keeps a woken "
                                 "helper from preempting the loop")
    icp_prior_tilt_sigma_deg: float = param(0.1, unit="deg", lo=0.0, hi=10.0,
                                            doc="ICP prior on roll and pitch: the guess's tilt is "
                                                "the IMU's gravity reference, good to about this "
                                                "(0: icp_prior_sigma_deg)")
    map_x_m: tuple = param((-0.45, 1.95), unit="m", length=2,
                           doc="the onboard map's extent along the start pose's forward axis "
                               "(from, to); it must hold the path to [planner] goal_x_m")
    map_y_m: tuple = param((-0.5, 0.5), unit="m", length=2,
                           doc="... and across it (from, to)")
    learn_odometry: bool = param(True, doc="onboard: learn the odometry's stride scale and "
                                           "heading-rate bias from the accepted ICP corrections "
                                           "and correct dead reckoning with them")
    icp_f2f_frames: int = param(20, unit="frames", lo=0, hi=1_000_000,
                                doc="the first this many frames are aligned to the previous "
                                    "frame's own points before the map (the start's narrow view; "
                                    "0: never)")
    icp_f2f_max_residual_m: float = param(0.0004, unit="m", lo=0.0, hi=1.0,
                                          doc="... only where that fit's robust cost per pair is "
                                              "that of a residual below this (a precise range "
                                              "image; stereo's fits are noisier and biased)")
    icp_f2f_stereo: bool = param(False, doc="... also where the depth is matched from a stereo "
                                            "pair (its fits never pass that test, so by default "
                                            "they are not computed)")
    visual_odometry: bool = param(True, doc="where a frame has a left image, ICP starts from the "
                                            "last pose moved by the images' frame-to-frame "
                                            "motion (tracked corners, PnP) instead of the "
                                            "odometry's: on a flat floor only the texture fixes "
                                            "x, y and heading")
    icp_vo_prior_sigma_m: float = param(0.001, unit="m", lo=0.0, hi=1.0,
                                        doc="map ICP takes a visual-odometry guess as a prior "
                                            "with this translation deviation (0: the "
                                            "dead-reckoning prior) ...")
    icp_vo_prior_sigma_deg: float = param(0.1, unit="deg", lo=0.0, hi=90.0,
                                          doc="... and this heading deviation")
    stereo_pad_left: bool = param(False, doc="pad the pair on the left by min + num disparities so "
                                             "SGBM matches the left columns too (a wide search "
                                             "then costs no columns)")
    stereo_near_pass: bool = param(True, doc="check every match against a half-resolution pass "
                                             "that searches twice as near, and take its depth "
                                             "for pixels nearer than the full search")


@dataclass(frozen=True)
class FillConfig:
    window: int = param(5, unit="cells", lo=3, hi=41,
                        doc="Fill-Terrain window w (odd); 5 measured best of 5, 7, 9 on held-out terrains")
    samples: int = param(200, lo=1, hi=10_000,
                         doc="library patches drawn per missing cell (n); more is better, 200 "
                             "fits a 200 x 200 fill in 100 ms")
    seed: int = param(0, lo=0, doc="random seed of the patch draws")
    order: str = param("priority", choices=("priority", "scan"),
                       doc="fill order: most known neighbours first (Efros-Leung) or the printed "
                           "x-then-y scan")
    reach_m: float = param(0.5, unit="m", lo=0.0, hi=10.0,
                           doc="onboard: fill only occluded cells within this distance of the body "
                               "(the planner's reach; 0: the whole window of each frame)")
    library_terrains: int = param(10, lo=1, hi=100, doc="terrains in the Fill-Terrain library")
    library_seed: int = param(1000, lo=0, doc="first seed of the library terrains (seeds "
                                               "library_seed .. library_seed + library_terrains - 1)")
    library_height_m: float = param(0.12, unit="m", lo=0.01, hi=0.5,
                                    doc="max height difference of the library terrains")
    library_path: str = param("", doc="Fill-Terrain library file (`rockstep terrain library "
                                      "--out F`; the robot needs one); empty: built from the "
                                      "generator (simulation only) and cached")


@dataclass(frozen=True)
class PlannerConfig:
    horizon_steps: int = param(4, unit="steps", lo=1, hi=16, doc="footsteps planned ahead")
    stability_margin_m: float = param(0.02, unit="m", lo=0.0, hi=0.05,
                                      doc="COG distance inside the support triangle before a swing")
    goal_x_m: float = param(1.6, unit="m", lo=0.0, hi=20.0, doc="walking goal along world x")
    search_radius_m: float = param(0.04, unit="m", lo=0.0, hi=0.1,
                                   doc="footholds are searched this far around the nominal one")
    candidate_step_m: float = param(0.005, unit="m", lo=0.001, hi=0.02,
                                    doc="spacing of the candidate footholds")
    kinematic_weight: float = param(0.3, lo=0.0, hi=10.0,
                                    doc="cost added at the search radius from the nominal foothold")
    beam_width: int = param(6, lo=1, hi=64, doc="partial plans kept per horizon step")
    max_slope: float = param(0.3, lo=0.05, hi=2.0,
                             doc="terrain slope within the foot radius above which a foothold is a rim")
    max_drop_m: float = param(0.035, unit="m", lo=0.005, hi=0.2,
                              doc="a foothold with a drop larger than this within 2 cm is rejected")
    firm_footholds: bool = param(True, doc="onboard: a foothold must be a firm (two-view) cell with "
                                 "half of its foot square firm; filled cells only as a last resort")


@dataclass(frozen=True)
class GaitConfig:
    leg_order: tuple = param(("HR", "FR", "HL", "FL"), length=4,
                             doc="static crawl swing order (a permutation of FL FR HL HR)")
    swing_s: float = param(0.25, unit="s", lo=0.05, hi=5.0, doc="swing duration")
    shift_s: float = param(0.1, unit="s", lo=0.01, hi=5.0, doc="shortest COG shift before a swing")
    stride_m: float = param(0.15, unit="m", lo=0.0, hi=0.2, doc="nominal stride length")
    body_height_m: float = param(0.14, unit="m", lo=0.06, hi=0.2,
                                 doc="nominal hip height above the terrain under the feet")
    step_height_m: float = param(0.03, unit="m", lo=0.005, hi=0.12, doc="swing clearance")
    load_s: float = param(0.03, unit="s", lo=0.01, hi=2.0,
                          doc="a foot's load ramps on after touch-down and off before lift-off")
    body_speed_m_s: float = param(0.3, unit="m/s", lo=0.01, hi=1.0,
                                  doc="COG shifts are at most this fast on average")
    climb_speed_m_s: float = param(0.05, unit="m/s", lo=0.005, hi=1.0,
                                   doc="body height changes are at most this fast on average")
    lift_margin_frac: float = param(0.75, lo=0.0, hi=1.0,
                                    doc="lift-off waits until the measured COM margin is this fraction of the margin")
    lift_wait_s: float = param(1.0, unit="s", lo=0.0, hi=10.0,
                               doc="longest wait for the COM margin before the crawl stops")
    reach_depth_m: float = param(0.04, unit="m", lo=0.0, hi=0.1,
                                 doc="a late touch-down lowers the foot at most this far below its target")
    body_accel_m_s2: float = param(2.0, unit="m/s²", lo=0.05, hi=10.0,
                                   doc="peak body acceleration of a COG move (the feet push it by friction)")
    rough_height_m: float = param(0.025, unit="m", lo=0.0, hi=0.5,
                                  doc="terrain height span around the robot above which it steps as on rough ground")
    rough_stride_m: float = param(0.12, unit="m", lo=0.0, hi=0.2, doc="stride on rough ground")
    rough_swing_s: float = param(0.3, unit="s", lo=0.05, hi=5.0, doc="swing duration on rough ground")
    rough_body_accel_m_s2: float = param(1.0, unit="m/s²", lo=0.05, hi=10.0,
                                         doc="peak body acceleration on rough ground")
    rough_shift_s: float = param(0.15, unit="s", lo=0.01, hi=5.0,
                                 doc="shortest COG shift on rough ground")
    max_roll_deg: float = param(14.0, unit="deg", lo=0.0, hi=30.0,
                                doc="the body rolls with the feet's side-to-side slope up to this (0: held level)")


@dataclass(frozen=True)
class ControlConfig:
    kp: tuple = param((7.5, 7.5, 6.7), unit="N·m/rad", length=3, lo=0.5, hi=50.0,
                      doc="servo stiffness (hip roll, hip pitch, knee), the vendor walker's gains")
    kd: tuple = param((0.32, 0.32, 0.32), unit="N·m·s/rad", length=3, lo=0.01, hi=2.0,
                      doc="servo damping")
    gravity_comp: bool = param(True, doc="stance legs carry the body weight as feed-forward torque")
    stand_s: float = param(2.0, unit="s", lo=0.2, hi=20.0, doc="lying-to-standing duration")
    hold_s: float = param(2.0, unit="s", lo=0.0, hi=3600.0, doc="stand-up demo: time held standing")
    sit_s: float = param(2.0, unit="s", lo=0.2, hi=20.0, doc="standing-to-lying duration")
    max_tilt_deg: float = param(35.0, unit="deg", lo=5.0, hi=90.0,
                                doc="body roll or pitch beyond this is a fall: go limp")


@dataclass(frozen=True)
class SimConfig:
    physics_hz: float = param(1000.0, unit="Hz", lo=200.0, hi=10_000.0, doc="physics step rate")
    terrain: str = param("paper", choices=("flat", "rocks", "paper"),
                         doc="flat ground, or a rock field between start and goal pads: quick "
                             "procedural slabs (rocks) or the paper's pybullet rock drop (paper)")
    terrain_seed: int = param(0, lo=0, doc="terrain random seed")
    terrain_height_m: float = param(0.06, unit="m", lo=0.0, hi=0.2,
                                    doc="rock field maximum height difference")
    friction: float = param(0.9, lo=0.1, hi=2.0, doc="foot/terrain friction coefficient")
    rotor_inertia_kgm2: float = param(1e-7, unit="kg·m²", lo=0.0, hi=1e-4,
                                      doc="motor rotor inertia, reflected through the gear ratio")
    gui: bool = param(False, doc="open the pybullet GUI (needs a display)")


@dataclass(frozen=True)
class ServiceConfig:
    ready_timeout_s: float = param(5.0, unit="s", lo=0.1, hi=120.0,
                                   doc="serve: every joint must report within this after the driver opens")
    watchdog_fraction: float = param(0.5, lo=0.1, hi=0.9,
                                     doc="WATCHDOG=1 interval as a fraction of systemd's WatchdogSec")
    watchdog_max_miss_ratio: float = param(0.1, lo=0.0, hi=1.0,
                                           doc="a watchdog interval missing more than this fraction of its "
                                               "deadlines sends no WATCHDOG=1")
    status_period_s: float = param(1.0, unit="s", lo=0.1, hi=60.0, doc="STATUS= update period")
    stop_timeout_s: float = param(6.0, unit="s", lo=0.5, hi=60.0,
                                  doc="SIGTERM to limp at the latest (keep below the unit's TimeoutStopSec)")
    rt_priority: int = param(80, lo=0, hi=99,
                             doc="SCHED_FIFO priority of the control thread; 0 keeps the normal scheduler")
    loop_cpu: int = param(1, lo=-1, hi=1023, doc="CPU core of the control thread; -1 does not pin")
    worker_cpu: int = param(0, lo=-1, hi=1023,
                            doc="CPU core of the perception worker and other threads; -1: every core but loop_cpu")
    mlock: bool = param(True, doc="lock all memory (mlockall) so the loop never page-faults")
    gc_freeze: bool = param(True, doc="collect and freeze the garbage collector after warm-up")
    timer_slack_ns: int = param(1, unit="ns", lo=0, hi=10_000_000,
                                doc="control thread timer slack; 0 leaves the kernel default (50 µs)")
    telemetry_dir: str = param("", doc="telemetry files; empty: $STATE_DIRECTORY, else ~/.local/state/rockstep")
    telemetry_hz: float = param(50.0, unit="Hz", lo=0.0, hi=2000.0,
                                doc="telemetry records per second (decimated loop ticks); 0 turns it off")
    telemetry_max_bytes: int = param(16 << 20, unit="B", lo=4096, hi=1 << 32,
                                     doc="a telemetry file rotates when it would grow beyond this")
    telemetry_keep: int = param(8, unit="files", lo=1, hi=1000, doc="rotated telemetry files kept")
    viz: bool = param(False, doc="serve a live Foxglove view over WebSocket (needs the viz extra, "
                                 "foxglove-sdk); `run --viz` does the same")
    viz_host: str = param("127.0.0.1", doc="address the live view listens on (0.0.0.0: every interface)")
    viz_port: int = param(8765, lo=0, hi=65535, doc="port of the live view; 0 picks a free one")
    behaviour: str = param("stand", choices=("stand", "walk"),
                           doc="stand: stand up and hold until stopped; walk: stand up, crawl to [planner] "
                               "goal_x_m with [perception] mode, hold there (a stop finishes the step, "
                               "settles on four feet, sits down)")


@dataclass(frozen=True)
class Config:
    loop: LoopConfig = field(default_factory=LoopConfig)
    driver: DriverConfig = field(default_factory=DriverConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    fill: FillConfig = field(default_factory=FillConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    gait: GaitConfig = field(default_factory=GaitConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    service: ServiceConfig = field(default_factory=ServiceConfig)


SECTIONS: dict[str, type] = {f.name: f.default_factory for f in fields(Config)}  # type: ignore[misc]


# -- validation ----------------------------------------------------------------------------------
def _check_value(section: str, f: dataclasses.Field, value: Any) -> Any:
    key = f"[{section}] {f.name}"
    meta = f.metadata
    default = f.default
    unit = f" {meta['unit']}" if meta.get("unit") else ""
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if isinstance(default, int) and not isinstance(default, bool):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
    elif isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number{unit}, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{key}: expected a finite number{unit}, got {value!r}")
    elif isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
    elif isinstance(default, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list of {meta['length']}, got {value!r}")
        n = meta.get("length")
        if n is not None and len(value) != n:
            raise ConfigError(f"{key}: expected {n} values, got {len(value)}")
        kind = type(default[0])
        out = []
        for v in value:
            if kind is float:
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                    raise ConfigError(f"{key}: expected finite numbers{unit}, got {value!r}")
                out.append(float(v))
            elif not isinstance(v, kind):
                raise ConfigError(f"{key}: expected {kind.__name__} values, got {value!r}")
            else:
                out.append(v)
        value = tuple(out)
    lo, hi, choices = meta.get("lo"), meta.get("hi"), meta.get("choices")
    if choices is not None and value not in choices:
        raise ConfigError(f"{key}: {value!r} is not one of {', '.join(map(repr, choices))}")
    if isinstance(value, tuple):      # a range on a list applies to each of its values
        if any(lo is not None and v < lo or hi is not None and v > hi for v in value):
            rng = f"{lo if lo is not None else '-inf'} .. {hi if hi is not None else 'inf'}"
            raise ConfigError(f"{key}: {list(value)!r} has values out of range {rng}{unit}")
        return value
    if lo is not None and value < lo or hi is not None and value > hi:
        rng = f"{lo if lo is not None else '-inf'} .. {hi if hi is not None else 'inf'}"
        raise ConfigError(f"{key}: {value!r} is out of range {rng}{unit}")
    return value


def _post_checks(cfg: Config) -> None:
    order = cfg.gait.leg_order
    if sorted(order) != ["FL", "FR", "HL", "HR"]:
        raise ConfigError(f"[gait] leg_order: {list(order)!r} must be a permutation of FL FR HL HR")
    if cfg.fill.window % 2 == 0:
        raise ConfigError(f"[fill] window: {cfg.fill.window} must be odd")
    if cfg.perception.stereo_num_disparities % 16:
        raise ConfigError(f"[perception] stereo_num_disparities: {cfg.perception.stereo_num_disparities}"
                          " must be a multiple of 16")
    if cfg.perception.stereo_block_size % 2 == 0:
        raise ConfigError(f"[perception] stereo_block_size: {cfg.perception.stereo_block_size} must be odd")
    if cfg.camera.min_range_m >= cfg.camera.max_range_m:
        raise ConfigError("[camera] min_range_m: must be below max_range_m "
                          f"({cfg.camera.min_range_m} >= {cfg.camera.max_range_m})")
    if cfg.sim.physics_hz < cfg.loop.rate_hz:
        raise ConfigError(f"[sim] physics_hz: {cfg.sim.physics_hz} must be >= [loop] rate_hz "
                          f"({cfg.loop.rate_hz})")
    ratio = cfg.sim.physics_hz / cfg.loop.rate_hz
    if abs(ratio - round(ratio)) > 1e-9:
        raise ConfigError(f"[sim] physics_hz: {cfg.sim.physics_hz} must be a whole multiple of "
                          f"[loop] rate_hz ({cfg.loop.rate_hz})")


# Worst-case serial frames on the wire, COBS overhead and delimiter included (a RobotState of a
# hub up for days: a 64-bit t_us); tests/runtime/test_config_check.py checks them against
# firmware_iface.protocol.
COMMAND_FRAME_B = 254
STATE_FRAME_B = 259
UART_BITS_PER_BYTE = 10          # 8N1
LINK_MAX_LOAD = 0.9              # a link run at its limit loses frames to any jitter


def _can_interface_errors(d: DriverConfig) -> list[str]:
    """The interface is one python-can knows (its hardware need not be here: a bus that is
    absent is the driver's error at start), or python-can's own configuration names one."""
    try:
        import can
        from can.interfaces import VALID_INTERFACES
    except ImportError:
        return []              # the driver reports a missing python-can when it opens
    if d.can_interface:
        if d.can_interface not in VALID_INTERFACES:
            return [f"[driver] can_interface: {d.can_interface!r} is not a python-can interface "
                    f"(one of {', '.join(sorted(VALID_INTERFACES))})"]
        return []
    try:
        found = can.util.load_config(context=d.can_config_context or None)
    except (can.CanError, ValueError, TypeError) as e:
        return [f"[driver] can_interface: python-can's configuration cannot be read: {e}"]
    if not found.get("interface"):
        return ["[driver] can_interface: empty, and python-can's configuration (can.conf, ~/.canrc, "
                "CAN_INTERFACE) names no interface" + (f" in section [{d.can_config_context}]"
                                                         if d.can_config_context else "")]
    if not d.can_channel and not found.get("channel"):
        return ["[driver] can_channel: empty, and python-can's configuration names no channel"]
    return []


def _range_checks(cfg: Config) -> list[str]:
    """Cross-key checks of values the robot would otherwise fail on after start-up."""
    errors = []
    d = cfg.driver
    ids = {}
    for key, values in (("can_joint_ids", d.can_joint_ids), ("can_foot_ids", d.can_foot_ids),
                        ("can_imu_id", (d.can_imu_id, d.can_imu_id + 1, d.can_imu_id + 2)),
                        ("can_host_id", (d.can_host_id,))):
        for v in values:
            if key in ("can_joint_ids", "can_foot_ids") and not 0 <= v <= 0x7FF:
                errors.append(f"[driver] {key}: id {v} is not an 11-bit CAN id (0 .. 2047)")
            elif v in ids:
                where = "twice" if ids[v] == key else f"also in [driver] {ids[v]}"
                errors.append(f"[driver] {key}: CAN id {v} ({v:#x}) appears {where}")
            else:
                ids[v] = key
    if d.kind == "can":
        errors += _can_interface_errors(d)
        c = cfg.control
        if max(c.kp) > d.can_kp_max:
            errors.append(f"[control] kp: {max(c.kp)} N·m/rad is above [driver] can_kp_max "
                          f"{d.can_kp_max} (the nodes' fixed-point span would clip it)")
        if max(c.kd) > d.can_kd_max:
            errors.append(f"[control] kd: {max(c.kd)} N·m·s/rad is above [driver] can_kd_max "
                          f"{d.can_kd_max} (the nodes' fixed-point span would clip it)")
    if d.kind == "serial":
        # host to hub: one command per tick; hub to host: a state per command, or its idle stream
        capacity = d.baud / UART_BITS_PER_BYTE * LINK_MAX_LOAD
        for what, hz, nbytes in (("commands", cfg.loop.rate_hz, COMMAND_FRAME_B),
                                 ("states", max(cfg.loop.rate_hz, d.telemetry_hz), STATE_FRAME_B)):
            need = hz * nbytes
            if need > capacity:
                errors.append(
                    f"[driver] baud: {d.baud} baud carries {capacity:.0f} B/s at "
                    f"{LINK_MAX_LOAD:.0%} load, but {hz:g} {what}/s of {nbytes} B need {need:.0f} "
                    f"B/s (at least {need * UART_BITS_PER_BYTE / LINK_MAX_LOAD:.0f} baud, or lower "
                    "[loop] rate_hz" + (" / [driver] telemetry_hz" if what == "states" else "") + ")")
    for key in ("map_x_m", "map_y_m"):
        lo, hi = getattr(cfg.perception, key)
        if not lo < hi:
            errors.append(f"[perception] {key}: from {lo} must be below to {hi}")
    return errors


def from_dict(data: dict) -> Config:
    """Validate a parsed TOML document (sections of keys) into a Config; every bad key of the
    document is reported at once, in one line."""
    if not isinstance(data, dict):
        raise ConfigError("configuration must be a table of sections")
    sections = {}
    errors = []
    for name, table in data.items():
        if name not in SECTIONS:
            errors.append(f"[{name}]: unknown section; sections are {', '.join(SECTIONS)}")
            continue
        if not isinstance(table, dict):
            errors.append(f"[{name}]: expected a table of keys, got {table!r}")
            continue
        cls = SECTIONS[name]
        known = {f.name: f for f in fields(cls)}
        values = {}
        for key, value in table.items():
            if key not in known:
                errors.append(f"[{name}] {key}: unknown key; keys are {', '.join(known)}")
                continue
            try:
                values[key] = _check_value(name, known[key], value)
            except ConfigError as e:
                errors.append(str(e))
        sections[name] = cls(**values)
    if not errors:
        cfg = Config(**sections)
        try:
            _post_checks(cfg)
        except ConfigError as e:
            errors.append(str(e))
        errors += _range_checks(cfg)
    if len(errors) == 1:
        raise ConfigError(errors[0])
    if errors:
        raise ConfigError(f"{len(errors)} errors: " + "; ".join(errors))
    return cfg


def load(path: str | Path | None = None) -> Config:
    """Defaults, overridden by the TOML file at `path` and then by the command line's `--set`s,
    validated together (a --set may repair what the file alone would fail on)."""
    data = {} if path is None else _read_toml(Path(path))
    where = [] if path is None else [str(Path(path))]
    if _COMMAND_LINE_SETS:
        _merge_sets(data, _COMMAND_LINE_SETS)
        where.append("--set")
    try:
        return from_dict(data)
    except ConfigError as e:
        if not where:
            raise
        raise ConfigError(f"{' with '.join(where)}: {e}") from None


# `--set section.key=value` from the command line (runtime.cli), applied by every load() while
# the command runs, so each command that reads a config sees them without passing them along.
_COMMAND_LINE_SETS: tuple[str, ...] = ()


@contextlib.contextmanager
def command_line_sets(sets: Iterable[str]) -> Iterator[None]:
    global _COMMAND_LINE_SETS
    saved, _COMMAND_LINE_SETS = _COMMAND_LINE_SETS, tuple(sets)
    try:
        yield
    finally:
        _COMMAND_LINE_SETS = saved


def _merge_sets(data: dict, sets: Iterable[str]) -> None:
    """Each `section.key=value`; value is read as a TOML value (`0.3`, `true`, `[1, 2]`,
    `"text"`), or as a bare string when it is not one (`driver.port=/dev/ttyUSB0`)."""
    for item in sets:
        name, eq, text = item.partition("=")
        section, dot, key = name.strip().partition(".")
        if not (eq and dot and section and key):
            raise ConfigError(f"--set {item!r}: expected section.key=value")
        try:
            value = tomllib.loads(f"v = {text.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = text.strip()
        table = data.setdefault(section, {})
        if isinstance(table, dict):       # else from_dict reports the file's bad section
            table[key.strip()] = value


def _read_toml(p: Path) -> dict:
    if not p.is_file():
        raise ConfigError(f"{p}: no such configuration file")
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise ConfigError(f"{p}: cannot be read: {e.strerror or e}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        line = raw[:e.start].count(b"\n") + 1
        raise ConfigError(f"{p}: line {line}: byte {raw[e.start]:#04x} is not UTF-8 (TOML files are "
                          "UTF-8; save it as UTF-8)") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML: {e}") from None


def override(cfg: Config, **dotted: Any) -> Config:
    """Replace keys given as section__key=value (command-line flags), validating each."""
    data = to_dict(cfg)
    for k, v in dotted.items():
        section, key = k.split("__", 1)
        data[section][key] = v
    return from_dict(data)


def to_dict(cfg: Config) -> dict:
    return {name: {f.name: getattr(getattr(cfg, name), f.name) for f in fields(SECTIONS[name])}
            for name in SECTIONS}


# -- TOML output ---------------------------------------------------------------------------------
def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(v)


def to_toml(cfg: Config, with_docs: bool = False) -> str:
    """The effective configuration as TOML; with_docs adds each key's unit, range and doc."""
    out = []
    for name in SECTIONS:
        out.append(f"[{name}]")
        section = getattr(cfg, name)
        for f in fields(SECTIONS[name]):
            if with_docs:
                m = f.metadata
                allowed = ""
                if m.get("choices"):
                    allowed = " one of " + ", ".join(map(str, m["choices"])) + "."
                elif m.get("lo") is not None and m.get("hi") is not None:
                    allowed = f" range {m['lo']} .. {m['hi']}."
                elif m.get("lo") is not None:
                    allowed = f" at least {m['lo']}."
                elif m.get("hi") is not None:
                    allowed = f" at most {m['hi']}."
                unit = f" [{m['unit']}]" if m.get("unit") else ""
                out.append(f"# {m.get('doc', '')}{unit}.{allowed} Default {_toml_value(f.default)}.")
            out.append(f"{f.name} = {_toml_value(getattr(section, f.name))}")
        out.append("")
    return "\n".join(out)
