"""`rockstep calibrate`: checkerboard stereo calibration from a directory of image pairs.

Pairs are found as DIR/left*.png with DIR/right*.png (sorted, matched by the rest of the name),
as DIR/left/*.png with DIR/right/*.png, or, with --side-by-side, as DIR/*.png frames whose left
and right halves are the two cameras. Writes the OpenCV FileStorage YAML that
perception.stereo.StereoCalibration.load reads, with its reprojection error.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from runtime.config import ConfigError

EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")


def register(sub) -> None:
    p = sub.add_parser("calibrate", help="stereo calibration from checkerboard image pairs")
    p.add_argument("--images", required=True, metavar="DIR", help="directory of image pairs")
    p.add_argument("--board", default="9x6", help="inner corners COLSxROWS (default 9x6)")
    p.add_argument("--square-m", type=float, default=0.025, metavar="M",
                   help="checkerboard square size in metres (default 0.025)")
    p.add_argument("--side-by-side", action="store_true",
                   help="each image holds left and right halves")
    p.add_argument("--out", metavar="FILE", help="output YAML (default DIR/stereo_calibration.yaml)")
    p.set_defaults(func=run)


def find_pairs(d: Path, side_by_side: bool) -> list[tuple[Path, Path | None]]:
    files = sorted(f for f in d.iterdir() if f.suffix.lower() in EXTS) if d.is_dir() else []
    if side_by_side:
        return [(f, None) for f in files]
    if (d / "left").is_dir() and (d / "right").is_dir():
        left = {f.name: f for f in (d / "left").iterdir() if f.suffix.lower() in EXTS}
        right = {f.name: f for f in (d / "right").iterdir() if f.suffix.lower() in EXTS}
        return [(left[n], right[n]) for n in sorted(left) if n in right]
    left = {f.name[4:]: f for f in files if f.name.lower().startswith("left")}
    right = {f.name[5:]: f for f in files if f.name.lower().startswith("right")}
    return [(left[k], right[k]) for k in sorted(left) if k in right]


def run(args: argparse.Namespace) -> int:
    import cv2

    from perception.calibration import calibrate_stereo, parse_board
    from perception.stereo import CalibrationError

    d = Path(args.images)
    if not d.is_dir():
        raise ConfigError(f"--images: {d} is not a directory")
    try:
        board = parse_board(args.board)
    except ValueError as e:
        raise ConfigError(f"--board: {e}") from None
    if not args.square_m > 0:
        raise ConfigError(f"--square-m: must be > 0, got {args.square_m}")
    pairs_paths = find_pairs(d, args.side_by_side)
    if not pairs_paths:
        raise ConfigError(f"--images: no image pairs in {d} (expected left*/right* files, left/ and "
                          "right/ folders, or --side-by-side frames)")
    pairs = []
    for lp, rp in pairs_paths:
        a = cv2.imread(str(lp), cv2.IMREAD_GRAYSCALE)
        if a is None:
            raise ConfigError(f"--images: cannot read {lp}")
        if rp is None:
            h = a.shape[1] // 2
            pairs.append((a[:, :h], a[:, h:2 * h]))
        else:
            b = cv2.imread(str(rp), cv2.IMREAD_GRAYSCALE)
            if b is None:
                raise ConfigError(f"--images: cannot read {rp}")
            pairs.append((a, b))
    try:
        rep = calibrate_stereo(pairs, board, args.square_m)
    except CalibrationError as e:
        print(f"rockstep calibrate: {e}")
        return 1
    out = Path(args.out) if args.out else d / "stereo_calibration.yaml"
    rep.calibration.save(out)
    c = rep.calibration
    print(f"calibrated from {rep.views_used} of {len(pairs)} views "
          f"({len(rep.views_rejected)} without a full board)")
    print(f"reprojection RMS: stereo {rep.rms_px:.3f} px, left {rep.rms_left_px:.3f} px, "
          f"right {rep.rms_right_px:.3f} px")
    print(f"baseline {c.baseline_m * 1000:.2f} mm, fx {c.K1[0, 0]:.1f} / {c.K2[0, 0]:.1f} px, "
          f"image {c.image_size[0]}x{c.image_size[1]}")
    print(f"wrote {out}")
    return 0
