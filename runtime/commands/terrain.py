"""`rockstep terrain gen`: generate one of the paper's rock terrains (cached) with a PNG preview;
`rockstep terrain library`: the Fill-Terrain library as a file for the robot."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from runtime.config import ConfigError


def register(sub) -> None:
    p = sub.add_parser("terrain", help="rock terrains of the paper's generator")
    tsub = p.add_subparsers(dest="terrain_cmd", metavar="ACTION", required=True)
    g = tsub.add_parser("gen", help="generate a 1 m rock board (pybullet rock drop), write .npz + .png")
    g.add_argument("--seed", type=int, default=0, help="terrain seed")
    g.add_argument("--height-m", type=float, default=0.06, help="maximum height difference (m)")
    g.add_argument("--cell-m", type=float, default=0.005, help="output cell size (m)")
    g.add_argument("--bodies", type=int, default=200, help="number of convex rocks dropped")
    g.add_argument("--sample-m", type=float, default=0.001, help="ray-cast sampling (m)")
    g.add_argument("--out", required=True, metavar="F.npz", help="output file; F.png beside it")
    g.set_defaults(func=gen)
    lib = tsub.add_parser("library", help="build the Fill-Terrain library of [fill] (generated rock "
                                          "boards at [perception] cell_m) into one file, for "
                                          "[fill] library_path on the robot")
    lib.add_argument("--config", help="TOML configuration file (its [fill] and [perception] cell_m)")
    lib.add_argument("--out", required=True, metavar="F.npz", help="output file")
    lib.set_defaults(func=library)


def library(args: argparse.Namespace) -> int:
    import shutil

    from runtime import config
    from runtime.assembly import generated_library

    cfg = config.load(args.config)
    out = Path(args.out)
    if out.suffix != ".npz":
        raise ConfigError(f"--out: the library is an .npz file, got {out}")
    if out.is_dir():
        raise ConfigError(f"--out: {out} is a directory")
    src = generated_library(cfg, progress=lambda m: print(m, flush=True))
    out.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src, out)
    with np.load(out) as z:
        n, shape = len(z.files), z[z.files[0]].shape
    f = cfg.fill
    print(f"wrote {out}: {n} terrains (seeds {f.library_seed}..{f.library_seed + n - 1}, "
          f"{f.library_height_m * 100:.0f} cm), {shape[0]}x{shape[1]} cells of "
          f"{cfg.perception.cell_m * 1000:.1f} mm; set [fill] library_path = \"{out}\"")
    return 0


def gen(args: argparse.Namespace) -> int:
    from runtime.lab import figures
    from runtime.progress import Progress
    from sim_backend import rockgen

    if args.seed < 0:
        raise ConfigError(f"--seed: must be >= 0, got {args.seed}")
    if not 0.0 < args.height_m <= 0.5:
        raise ConfigError(f"--height-m: must be in (0, 0.5] m, got {args.height_m}")
    if not args.sample_m <= args.cell_m <= 0.05:
        raise ConfigError(f"--cell-m: must be in [--sample-m, 0.05] m, got {args.cell_m}")
    if args.bodies < 1:
        raise ConfigError(f"--bodies: must be >= 1, got {args.bodies}")
    cached = rockgen._cache_path(args.seed, args.bodies, args.sample_m, None).is_file()
    if not cached:
        print(f"terrain seed {args.seed}: dropping {args.bodies} rocks in pybullet (about 20 s; "
              f"cached afterwards)", file=sys.stderr, flush=True)
    with Progress(f"terrain seed {args.seed}"):
        H = rockgen.rock_board(args.seed, args.height_m, args.cell_m, n_bodies=args.bodies,
                               sample_m=args.sample_m)
    out = Path(args.out)
    if out.suffix != ".npz":
        out = out.with_suffix(".npz")
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, heights=H, cell_m=args.cell_m,
                        origin_xy=np.array([args.cell_m / 2, args.cell_m / 2]), seed=args.seed,
                        height_m=args.height_m, n_bodies=args.bodies, sample_m=args.sample_m)
    png = out.with_suffix(".png")
    figures.terrain_png(png, H, args.cell_m, (args.cell_m / 2, args.cell_m / 2), args.height_m,
                        f"rock board, seed {args.seed}: heights 0 .. {args.height_m * 100:.1f} cm, "
                        f"{args.cell_m * 1000:.0f} mm cells")
    print(f"terrain seed {args.seed}: {H.shape[0]}x{H.shape[1]} cells of {args.cell_m * 1000:.1f} mm, "
          f"heights 0 .. {H.max() * 100:.2f} cm (median {np.median(H) * 100:.2f} cm)"
          f"{' [cached]' if cached else ''}")
    print(f"wrote {out} and {png}")
    return 0
