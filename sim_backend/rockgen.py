"""The paper's rock-terrain generator (footnote 2): convex rocks dropped into a 1 m box in pybullet.

1. `n_bodies` (200) convex bodies, each the convex hull of points drawn from a 3-D Gaussian with a
   random covariance, are dropped from a lattice above a 1 m x 1 m box with walls;
2. the world is simulated until every body is at rest (or a time limit);
3. the height is sampled by vertical ray casting at `sample_m` (1 mm as in the paper);
4. the height map is convolved with a random 20 x 20 kernel (non-negative entries summing to 1) at
   the sampling resolution, which roughens the rock surfaces like natural texture;
5. heights are shifted to start at 0 and scaled so the maximum height difference is `height_m`.

Steps 1-4 are deterministic per seed and cached on disk as the unscaled raw map
(`$ROCKSTEP_CACHE` or `~/.cache/rockstep`, under `terrains/`); step 5 and the resampling to the
planning cell (block means) are cheap and done on load.
"""
from __future__ import annotations

import logging
import os
import time
from pathlib import Path

import cv2
import numpy as np
import pybullet as pb

log = logging.getLogger(__name__)

GENERATOR_VERSION = 1
BOX_M = 1.0
KERNEL_CELLS = 20
SIGMA_RANGE_M = (0.012, 0.04)       # per-axis standard deviation of a rock's point cloud
POINTS_PER_ROCK = (10, 30)
DENSITY_KG_M3 = 2600.0
SIM_HZ = 240.0
MAX_SIM_S = 12.0
REST_SPEED_M_S = 0.005
RAY_BATCH = 16000   # pybullet returns at most 16383 hits per batch


def cache_root() -> Path:
    """The user's cache directory for generated data (ROCKSTEP_CACHE overrides)."""
    env = os.environ.get("ROCKSTEP_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "rockstep"


def _cache_path(seed: int, n_bodies: int, sample_m: float, root: Path | None) -> Path:
    root = cache_root() if root is None else Path(root)
    return root / "terrains" / (f"rockgen-v{GENERATOR_VERSION}-seed{seed}-n{n_bodies}"
                                f"-{sample_m * 1000:.1f}mm.npz")


def _random_rock(rng: np.random.Generator) -> np.ndarray:
    """Vertices (k, 3), centred, of a Gaussian point cloud with a random covariance."""
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    sigma = rng.uniform(*SIGMA_RANGE_M, size=3)
    cov = q @ np.diag(sigma ** 2) @ q.T
    pts = rng.multivariate_normal(np.zeros(3), cov, size=int(rng.integers(*POINTS_PER_ROCK)))
    return pts - pts.mean(axis=0)


def _settle(rng: np.random.Generator, n_bodies: int, client: int) -> list[int]:
    c = client
    pb.setGravity(0, 0, -9.81, physicsClientId=c)
    pb.setTimeStep(1.0 / SIM_HZ, physicsClientId=c)
    floor = pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=c)
    pb.createMultiBody(0, floor, physicsClientId=c)
    wall_h = 0.5
    walls = []
    for cx, cy, hx, hy in ((-0.05, 0.5, 0.05, 0.6), (1.05, 0.5, 0.05, 0.6),
                           (0.5, -0.05, 0.6, 0.05), (0.5, 1.05, 0.6, 0.05)):
        s = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[hx, hy, wall_h], physicsClientId=c)
        walls.append(pb.createMultiBody(0, s, basePosition=[cx, cy, wall_h], physicsClientId=c))
    # Drop lattice: 5 x 5 per layer, 0.2 m apart, so no two rocks start interpenetrating.
    per_layer = 25
    bodies = []
    for k in range(n_bodies):
        layer, slot = divmod(k, per_layer)
        x = 0.1 + 0.2 * (slot % 5) + rng.uniform(-0.03, 0.03)
        y = 0.1 + 0.2 * (slot // 5) + rng.uniform(-0.03, 0.03)
        z = 0.25 + 0.2 * layer
        verts = _random_rock(rng)
        shape = pb.createCollisionShape(pb.GEOM_MESH, vertices=verts.tolist(), physicsClientId=c)
        hull_extent = verts.max(axis=0) - verts.min(axis=0)
        mass = DENSITY_KG_M3 * float(np.prod(hull_extent)) * 0.3
        orn = pb.getQuaternionFromEuler(rng.uniform(-np.pi, np.pi, 3).tolist())
        b = pb.createMultiBody(mass, shape, basePosition=[x, y, z], baseOrientation=orn,
                               physicsClientId=c)
        pb.changeDynamics(b, -1, lateralFriction=0.8, rollingFriction=0.002,
                          spinningFriction=0.002, physicsClientId=c)
        bodies.append(b)
    steps = 0
    min_steps = int(1.5 * SIM_HZ)
    while steps < MAX_SIM_S * SIM_HZ:
        for _ in range(24):
            pb.stepSimulation(physicsClientId=c)
        steps += 24
        if steps < min_steps:
            continue
        v = max(np.linalg.norm(pb.getBaseVelocity(b, physicsClientId=c)[0]) for b in bodies)
        if v < REST_SPEED_M_S:
            break
    log.info("rocks settled after %.1f s simulated (max speed %.4f m/s)", steps / SIM_HZ, v)
    # The walls go before sampling: rays near the border would otherwise hit their tops.
    for w in walls:
        pb.removeBody(w, physicsClientId=c)
    return bodies


def _sample_heights(sample_m: float, client: int) -> np.ndarray:
    n = int(round(BOX_M / sample_m))
    c = (np.arange(n) + 0.5) * sample_m
    X, Y = np.meshgrid(c, c, indexing="ij")
    xy = np.column_stack([X.ravel(), Y.ravel()])
    top, bottom = 2.0, -0.01
    H = np.empty(xy.shape[0])
    for s in range(0, xy.shape[0], RAY_BATCH):
        chunk = xy[s:s + RAY_BATCH]
        frm = np.column_stack([chunk, np.full(len(chunk), top)]).tolist()
        to = np.column_stack([chunk, np.full(len(chunk), bottom)]).tolist()
        hits = pb.rayTestBatch(frm, to, physicsClientId=client)
        H[s:s + len(chunk)] = [h[3][2] if h[0] >= 0 else 0.0 for h in hits]
    return H.reshape(n, n)


def generate_raw(seed: int, *, n_bodies: int = 200, sample_m: float = 0.001) -> np.ndarray:
    """Simulate, sample and roughen one terrain: H[ix, iy] over [0, 1 m]^2 at sample_m, unscaled."""
    if n_bodies < 1:
        raise ValueError(f"n_bodies must be >= 1, got {n_bodies}")
    if not 0.0002 <= sample_m <= 0.05:
        raise ValueError(f"sample_m must be in 0.2 mm .. 5 cm, got {sample_m}")
    rng = np.random.default_rng([seed, GENERATOR_VERSION])
    t0 = time.perf_counter()
    client = pb.connect(pb.DIRECT)
    try:
        _settle(rng, n_bodies, client)
        H = _sample_heights(sample_m, client)
    finally:
        pb.disconnect(client)
    kernel = rng.random((KERNEL_CELLS, KERNEL_CELLS))
    kernel /= kernel.sum()
    # cv2.filter2D correlates; flipping the kernel makes it a convolution as the paper states.
    H = cv2.filter2D(H.astype(np.float64), cv2.CV_64F, kernel[::-1, ::-1].copy(),
                     borderType=cv2.BORDER_REFLECT)
    log.info("terrain seed %d generated in %.1f s", seed, time.perf_counter() - t0)
    return H


def raw_terrain(seed: int, *, n_bodies: int = 200, sample_m: float = 0.001,
                cache_dir: str | Path | None = None) -> np.ndarray:
    """generate_raw through the on-disk cache."""
    path = _cache_path(seed, n_bodies, sample_m, cache_dir)
    if path.is_file():
        with np.load(path) as z:
            return z["heights"].astype(np.float64)
    H = generate_raw(seed, n_bodies=n_bodies, sample_m=sample_m)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
    np.savez_compressed(tmp, heights=H.astype(np.float32), seed=seed, n_bodies=n_bodies,
                        sample_m=sample_m, version=GENERATOR_VERSION)
    os.replace(tmp, path)
    return H.astype(np.float32).astype(np.float64)


def resample(H: np.ndarray, sample_m: float, cell_m: float) -> np.ndarray:
    """Block means from sample_m to cell_m (area interpolation if not a whole multiple)."""
    f = cell_m / sample_m
    if f < 1 - 1e-9:
        raise ValueError(f"cell_m {cell_m} is finer than the sampling {sample_m}")
    if abs(f - round(f)) > 1e-6:
        n = int(round(H.shape[0] * sample_m / cell_m))
        return cv2.resize(H, (n, n), interpolation=cv2.INTER_AREA)
    f = int(round(f))
    if f == 1:
        return H.copy()
    n = H.shape[0] // f
    return H[:n * f, :n * f].reshape(n, f, n, f).mean(axis=(1, 3))


def scale_heights(H: np.ndarray, height_m: float) -> np.ndarray:
    """Shift to a minimum of 0 and scale to a maximum height difference of height_m."""
    span = float(H.max() - H.min())
    return (H - H.min()) * (height_m / span if span > 0 else 0.0)


def rock_board(seed: int, height_m: float, cell_m: float = 0.005, *, n_bodies: int = 200,
               sample_m: float = 0.001, cache_dir: str | Path | None = None) -> np.ndarray:
    """A 1 m x 1 m rock board H[ix, iy] at cell_m, max height difference height_m (cached)."""
    if not height_m >= 0:
        raise ValueError(f"height_m must be >= 0, got {height_m}")
    raw = raw_terrain(seed, n_bodies=n_bodies, sample_m=sample_m, cache_dir=cache_dir)
    return scale_heights(resample(raw, sample_m, cell_m), height_m)
