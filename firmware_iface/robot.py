"""The robot's description: leg geometry, masses and gear ratios of a LittleDog-class quadruped.

Shared by the controller (kinematics, gravity compensation) and the simulator (the URDF), so both
describe the same robot. Figures are the public LittleDog facts; the body box is approximate.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from firmware_iface.messages import LEG_NAMES, N_LEGS


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class LegGeometry:
    hip_x_m: float = 0.101
    hip_y_m: float = 0.036
    pitch_offset_y_m: float = 0.024
    upper_m: float = 0.075
    lower_dx_m: float = 0.0265
    lower_dz_m: float = 0.0985
    foot_radius_m: float = 0.01

    @cached_property
    def sx(self) -> np.ndarray:
        """+1 for front legs, −1 for hind legs, in leg order."""
        return _frozen(np.array([1.0 if n[0] == "F" else -1.0 for n in LEG_NAMES]))

    @cached_property
    def sy(self) -> np.ndarray:
        """+1 for left legs, −1 for right legs."""
        return _frozen(np.array([1.0 if n[1] == "L" else -1.0 for n in LEG_NAMES]))

    @cached_property
    def hips(self) -> np.ndarray:
        """(4, 3) hip roll joint positions in the body frame."""
        return _frozen(np.stack([self.sx * self.hip_x_m, self.sy * self.hip_y_m, np.zeros(N_LEGS)], axis=1))

    @property
    def lower_m(self) -> float:
        return float(np.hypot(self.lower_dx_m, self.lower_dz_m))

    @property
    def beta(self) -> np.ndarray:
        """Angle of the slanted lower leg from the knee's −z axis, per leg (rad)."""
        return np.arctan2(self.sx * self.lower_dx_m, self.lower_dz_m)


LITTLEDOG = LegGeometry()


GEAR_RATIO = (84.0, 84.0, 126.0)   # hip roll, hip pitch (differential pair), knee


@dataclass(frozen=True)
class BodyParams:
    mass_kg: float = 1.8
    size_m: tuple = (0.24, 0.08, 0.05)
    hip_mass_kg: float = 0.062
    upper_mass_kg: float = 0.128
    lower_mass_kg: float = 0.046
    foot_mass_kg: float = 0.002
    leg_radius_m: float = 0.007

    @property
    def total_mass_kg(self) -> float:
        return self.mass_kg + 4 * (self.hip_mass_kg + self.upper_mass_kg + self.lower_mass_kg
                                   + self.foot_mass_kg)


BODY = BodyParams()
