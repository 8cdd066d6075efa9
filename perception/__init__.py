"""Perception: stereo, point clouds, ICP, height-map fusion, line-of-sight bound, Fill-Terrain, cost map."""
