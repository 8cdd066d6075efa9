"""Perception: pure computation on arrays (stereo, point clouds, ICP, height maps, line-of-sight
bound, Fill-Terrain and its baselines, terrain features and the cost map). No I/O, no pybullet."""
