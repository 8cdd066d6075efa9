"""Parametric LittleDog model: one parameter table in code, turned into a URDF string.

Figures are the public LittleDog facts (geometry, masses, joint ranges, torques). Inertias are
computed from simple solids about each link's centre of mass with axes parallel to the joint
axes, so that the reflected rotor inertia can be added on the joint axis after loading.
"""
from __future__ import annotations

import numpy as np

from firmware_iface.messages import LEG_NAMES, JointLimits
from firmware_iface.robot import BODY, GEAR_RATIO, LITTLEDOG, BodyParams, LegGeometry



def _box_inertia(m, x, y, z):
    return (m * (y * y + z * z) / 12, m * (x * x + z * z) / 12, m * (x * x + y * y) / 12)


def _rod_inertia(m, length, r):
    """Rod along z."""
    side = m * (3 * r * r + length * length) / 12
    return (side, side, 0.5 * m * r * r)


def _inertial(m, xyz, I):
    return (f'<inertial><origin xyz="{xyz[0]:.6f} {xyz[1]:.6f} {xyz[2]:.6f}"/>'
            f'<mass value="{m:.6f}"/><inertia ixx="{I[0]:.3e}" iyy="{I[1]:.3e}" izz="{I[2]:.3e}" '
            'ixy="0" ixz="0" iyz="0"/></inertial>')


def urdf(geo: LegGeometry = LITTLEDOG, body: BodyParams = BODY,
         limits: JointLimits | None = None) -> str:
    """The robot as a URDF document. Link names: body, <LEG>_hip, <LEG>_upper, <LEG>_lower, <LEG>_foot."""
    limits = limits or JointLimits.littledog()
    bx, by, bz = body.size_m
    r = body.leg_radius_m
    parts = ['<?xml version="1.0"?>', '<robot name="littledog">',
             '<material name="grey"><color rgba="0.55 0.55 0.6 1"/></material>',
             '<material name="dark"><color rgba="0.15 0.15 0.18 1"/></material>',
             f'<link name="body">{_inertial(body.mass_kg, (0, 0, 0), _box_inertia(body.mass_kg, bx, by, bz))}'
             f'<visual><geometry><box size="{bx} {by} {bz}"/></geometry><material name="grey"/></visual>'
             f'<collision><geometry><box size="{bx} {by} {bz}"/></geometry></collision></link>']
    hips = geo.hips
    for i, leg in enumerate(LEG_NAMES):
        sx, sy = geo.sx[i], geo.sy[i]
        lo, hi, tau = limits.q_min[3 * i:3 * i + 3], limits.q_max[3 * i:3 * i + 3], limits.tau_max[3 * i:3 * i + 3]
        hx, hy, hz = hips[i]
        dxl, dzl = -sx * geo.lower_dx_m, -geo.lower_dz_m
        L1 = geo.upper_m
        L2 = geo.lower_m
        shank_pitch = np.arctan2(-dxl, -dzl)   # cylinder z axis along the shank, knee end up
        parts.append(
            f'<link name="{leg}_hip">{_inertial(body.hip_mass_kg, (0, sy * geo.pitch_offset_y_m / 2, 0), _box_inertia(body.hip_mass_kg, 0.02, 0.024, 0.02))}</link>'
            f'<joint name="{leg}_hip_roll" type="revolute"><parent link="body"/><child link="{leg}_hip"/>'
            f'<origin xyz="{hx:.6f} {hy:.6f} {hz:.6f}"/><axis xyz="1 0 0"/>'
            f'<limit lower="{lo[0]}" upper="{hi[0]}" effort="{tau[0]}" velocity="20"/></joint>'
            f'<link name="{leg}_upper">{_inertial(body.upper_mass_kg, (0, 0, -L1 / 2), _rod_inertia(body.upper_mass_kg, L1, r))}'
            f'<visual><origin xyz="0 0 {-L1 / 2}"/><geometry><cylinder length="{L1}" radius="{r}"/></geometry><material name="dark"/></visual>'
            f'<collision><origin xyz="0 0 {-L1 / 2}"/><geometry><cylinder length="{L1 * 0.6}" radius="{r}"/></geometry></collision></link>'
            f'<joint name="{leg}_hip_pitch" type="revolute"><parent link="{leg}_hip"/><child link="{leg}_upper"/>'
            f'<origin xyz="0 {sy * geo.pitch_offset_y_m:.6f} 0"/><axis xyz="0 1 0"/>'
            f'<limit lower="{lo[1]}" upper="{hi[1]}" effort="{tau[1]}" velocity="20"/></joint>'
            f'<link name="{leg}_lower">{_inertial(body.lower_mass_kg, (dxl / 2, 0, dzl / 2), _rod_inertia(body.lower_mass_kg, L2, r * 0.7))}'
            f'<visual><origin xyz="{dxl / 2:.6f} 0 {dzl / 2:.6f}" rpy="0 {shank_pitch:.6f} 0"/><geometry><cylinder length="{L2}" radius="{r * 0.7}"/></geometry><material name="grey"/></visual>'
            f'<collision><origin xyz="{dxl * 0.4:.6f} 0 {dzl * 0.4:.6f}" rpy="0 {shank_pitch:.6f} 0"/><geometry><cylinder length="{L2 * 0.5}" radius="{r * 0.6}"/></geometry></collision></link>'
            f'<joint name="{leg}_knee" type="revolute"><parent link="{leg}_upper"/><child link="{leg}_lower"/>'
            f'<origin xyz="0 0 {-L1}"/><axis xyz="0 1 0"/>'
            f'<limit lower="{lo[2]}" upper="{hi[2]}" effort="{tau[2]}" velocity="20"/></joint>'
            f'<link name="{leg}_foot">{_inertial(body.foot_mass_kg, (0, 0, 0), (2e-7, 2e-7, 2e-7))}'
            f'<visual><geometry><sphere radius="{geo.foot_radius_m}"/></geometry><material name="dark"/></visual>'
            f'<collision><geometry><sphere radius="{geo.foot_radius_m}"/></geometry></collision></link>'
            f'<joint name="{leg}_foot_fixed" type="fixed"><parent link="{leg}_lower"/><child link="{leg}_foot"/>'
            f'<origin xyz="{dxl:.6f} 0 {dzl:.6f}"/></joint>')
    parts.append('</robot>')
    return "\n".join(parts)


def rotor_inertia_per_joint(rotor_kgm2: float) -> np.ndarray:
    """(3,) inertia a rotor adds about each joint axis of a leg: J · N²."""
    return rotor_kgm2 * np.square(GEAR_RATIO)
