"""Terrain height fields and the walking course (start pad, 1 m rock board, goal pad).

A Terrain is a grid H[ix, iy] of heights (m) with cell size and the world position of cell (0, 0).
This is ground truth: only sim_backend and evaluation code may hold one.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Course layout along world x (m): the robot starts at x = 0 on the start pad.
BOARD_X0_M = 0.25
BOARD_SIZE_M = 1.0
COURSE_X_M = (-0.45, 1.95)
COURSE_Y_M = (-0.5, 0.5)


@dataclass
class Terrain:
    heights: np.ndarray          # (nx, ny) float64, metres; H[ix, iy]
    cell_m: float
    origin_xy: tuple             # world (x, y) of the centre of cell (0, 0)
    name: str = ""

    @property
    def shape(self) -> tuple:
        return self.heights.shape

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        nx, ny = self.shape
        return (self.origin_xy[0] + self.cell_m * np.arange(nx),
                self.origin_xy[1] + self.cell_m * np.arange(ny))

    def height_at(self, x, y) -> np.ndarray:
        """Bilinear height at world (x, y); clamps outside the grid."""
        fx = np.clip((np.asarray(x, float) - self.origin_xy[0]) / self.cell_m, 0, self.shape[0] - 1.001)
        fy = np.clip((np.asarray(y, float) - self.origin_xy[1]) / self.cell_m, 0, self.shape[1] - 1.001)
        i, j = fx.astype(int), fy.astype(int)
        a, b = fx - i, fy - j
        H = self.heights
        return ((1 - a) * (1 - b) * H[i, j] + a * (1 - b) * H[i + 1, j]
                + (1 - a) * b * H[i, j + 1] + a * b * H[i + 1, j + 1])


def _grid(cell_m: float):
    xs = np.arange(COURSE_X_M[0], COURSE_X_M[1] + 1e-9, cell_m)
    ys = np.arange(COURSE_Y_M[0], COURSE_Y_M[1] + 1e-9, cell_m)
    return xs, ys


def flat_course(cell_m: float = 0.005) -> Terrain:
    xs, ys = _grid(cell_m)
    return Terrain(np.zeros((xs.size, ys.size)), cell_m, (xs[0], ys[0]), "flat")


def procedural_rocks(seed: int, height_m: float, cell_m: float = 0.005, n_rocks: int = 70) -> np.ndarray:
    """A quick rock field for the 1 m board: stacked rounded slabs, max height difference height_m.

    A stand-in until the paper's generator is used; returns H[ix, iy] over the board only.
    """
    rng = np.random.default_rng(seed)
    n = int(round(BOARD_SIZE_M / cell_m))
    c = (np.arange(n) + 0.5) * cell_m
    X, Y = np.meshgrid(c, c, indexing="ij")
    H = np.zeros((n, n))
    for _ in range(n_rocks):
        cx, cy = rng.uniform(0, BOARD_SIZE_M, 2)
        a, b = rng.uniform(0.03, 0.11, 2)
        th = rng.uniform(0, np.pi)
        top = rng.uniform(0.3, 1.0)
        dx, dy = X - cx, Y - cy
        u = (np.cos(th) * dx + np.sin(th) * dy) / a
        v = (-np.sin(th) * dx + np.cos(th) * dy) / b
        rr = u * u + v * v
        rock = top * np.sqrt(np.clip(1.0 - rr ** 2, 0.0, 1.0)) ** 0.3
        H = np.maximum(H, np.where(rr < 1.0, rock, 0.0))
    span = H.max() - H.min()
    return (H - H.min()) * (height_m / span if span > 0 else 0.0)


def rock_course(seed: int, height_m: float, cell_m: float = 0.005, board: np.ndarray | None = None) -> Terrain:
    """Start pad, a rock board (procedural unless `board` is given at cell_m), goal pad."""
    t = flat_course(cell_m)
    if board is None:
        board = procedural_rocks(seed, height_m, cell_m)
    xs, ys = t.cell_centres()
    ix0 = int(np.searchsorted(xs, BOARD_X0_M - 1e-9))
    iy0 = int(np.searchsorted(ys, -BOARD_SIZE_M / 2 - 1e-9))
    nb = min(board.shape[0], t.shape[0] - ix0), min(board.shape[1], t.shape[1] - iy0)
    t.heights[ix0:ix0 + nb[0], iy0:iy0 + nb[1]] = board[:nb[0], :nb[1]]
    t.name = f"rocks-seed{seed}-{height_m * 100:.0f}cm"
    return t


def build_course(kind: str, seed: int, height_m: float, cell_m: float = 0.005) -> Terrain:
    if kind == "flat" or height_m == 0.0:
        return flat_course(cell_m)
    if kind == "rocks":
        return rock_course(seed, height_m, cell_m)
    if kind == "paper":
        # The paper's generator (pybullet rock drop, cached on disk after the first build).
        from sim_backend.rockgen import rock_board
        t = rock_course(seed, height_m, cell_m, board=rock_board(seed, height_m, cell_m))
        t.name = f"paper-rocks-seed{seed}-{height_m * 100:.0f}cm"
        return t
    raise ValueError(f"unknown terrain kind {kind!r}; expected 'flat', 'rocks' or 'paper'")
