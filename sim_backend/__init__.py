"""pybullet simulation: LittleDog model, terrain, SimDriver and SimStereoCamera.

This is the only package that imports pybullet. Ground truth (true terrain, true pose) lives here
and in evaluation code; the controller only sees what SimDriver and SimStereoCamera return.
"""
from sim_backend.terrain import Terrain
from sim_backend.world import SimWorld
from sim_backend.driver import SimDriver
from sim_backend.camera import SimStereoCamera

__all__ = ["Terrain", "SimWorld", "SimDriver", "SimStereoCamera"]
