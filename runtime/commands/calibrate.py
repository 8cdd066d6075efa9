"""`rockstep calibrate`: checkerboard stereo calibration from a directory of image pairs, and
`rockstep calibrate capture`: grab such pairs from the cameras with a live board check.

Pairs are found as DIR/left*.png with DIR/right*.png (sorted, matched by the rest of the name:
left_007.png with right_007.png), as DIR/left/*.png with DIR/right/*.png, or, with
--side-by-side, as DIR/*.png frames whose left and right halves are the two cameras. Writes the
OpenCV FileStorage YAML that perception.stereo.StereoCalibration.load reads, with its
reprojection error, and with --camera-info DIR a ROS camera_info pair too (docs/tools.md).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from runtime.config import ConfigError

EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")


def register(sub) -> None:
    p = sub.add_parser("calibrate", help="stereo calibration from checkerboard image pairs "
                                         "(`calibrate capture` grabs them)")
    p.add_argument("--images", metavar="DIR", help="directory of image pairs (left*/right*)")
    p.add_argument("--board", default="9x6", help="inner corners COLSxROWS (default 9x6)")
    p.add_argument("--square-m", type=float, default=0.025, metavar="M",
                   help="checkerboard square size in metres (default 0.025)")
    p.add_argument("--side-by-side", action="store_true",
                   help="each image holds left and right halves")
    p.add_argument("--out", metavar="FILE", help="output YAML (default DIR/stereo_calibration.yaml)")
    p.add_argument("--camera-info", metavar="DIR",
                   help="also write the calibration as ROS camera_info DIR/left.yaml, DIR/right.yaml")
    p.set_defaults(func=run)
    csub = p.add_subparsers(dest="calibrate_command", metavar="ACTION")
    c = csub.add_parser("capture", help="grab checkerboard pairs from the stereo camera, keeping "
                                        "those where both cameras see the whole board")
    c.add_argument("--device", required=True, metavar="D",
                   help="left camera (or side-by-side frame): index, /dev/videoN or a video/image "
                        "sequence such as frames/left_%%03d.png")
    c.add_argument("--device-right", metavar="D", help="right camera (omit with --side-by-side)")
    c.add_argument("--side-by-side", action="store_true", help="one frame holds both halves")
    c.add_argument("--out", required=True, metavar="DIR", help="writes DIR/left_NNN.png, DIR/right_NNN.png")
    c.add_argument("--board", default="9x6", help="inner corners COLSxROWS (default 9x6)")
    c.add_argument("--count", type=int, default=20, metavar="N", help="pairs to keep (default 20)")
    c.add_argument("--interval-s", type=float, default=1.0, metavar="S",
                   help="at least S seconds between kept pairs: move the board meanwhile (default 1)")
    c.add_argument("--max-frames", type=int, default=0, metavar="N",
                   help="stop after N frames read (0: until --count pairs or the stream ends)")
    c.set_defaults(func=capture)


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

    if not args.images:
        raise ConfigError("--images DIR is needed (or `rockstep calibrate capture` to grab pairs)")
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
    from runtime.progress import Progress
    try:
        with Progress(f"calibrating from {len(pairs)} pairs"):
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
    if args.camera_info:
        from perception.calib_io import save_camera_info
        ci = Path(args.camera_info)
        ci.mkdir(parents=True, exist_ok=True)
        save_camera_info(c, ci / "left.yaml", ci / "right.yaml")
        print(f"wrote {ci / 'left.yaml'} and {ci / 'right.yaml'} (ROS camera_info)")
    return 0


def _device(text: str):
    t = text.strip()
    return int(t) if t.isdigit() else t


def board_seen(grey, board) -> bool:
    """The whole board in a frame (the quick check, on a half-size copy when the frame is big)."""
    import cv2
    img = grey if grey.shape[1] <= 800 else cv2.resize(grey, None, fx=0.5, fy=0.5,
                                                       interpolation=cv2.INTER_AREA)
    found, _ = cv2.findChessboardCorners(img, board, flags=cv2.CALIB_CB_ADAPTIVE_THRESH
                                         | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK)
    return bool(found)


def capture(args: argparse.Namespace) -> int:
    import time

    import cv2

    from perception.calibration import parse_board
    try:
        board = parse_board(args.board)
    except ValueError as e:
        raise ConfigError(f"--board: {e}") from None
    if args.count < 1:
        raise ConfigError(f"--count: must be >= 1, got {args.count}")
    if args.side_by_side == bool(args.device_right):
        raise ConfigError("give --device-right for two cameras, or --side-by-side for one frame "
                          "holding both")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    caps = []
    for flag, dev in (("--device", args.device), ("--device-right", args.device_right)):
        if dev is None:
            continue
        cap = cv2.VideoCapture(_device(dev))
        if not cap.isOpened():
            raise ConfigError(f"{flag} {dev}: cannot open this camera or stream")
        caps.append(cap)
    kept = frames = 0
    last_keep = -1e9
    last_say = time.monotonic()
    missing = {"left": 0, "right": 0}
    try:
        while kept < args.count and (args.max_frames <= 0 or frames < args.max_frames):
            imgs = []
            for cap in caps:
                ok, img = cap.read()
                if not ok:
                    break
                imgs.append(img)
            if len(imgs) < len(caps):
                break                         # the stream ended (a file) or the camera went
            frames += 1
            if args.side_by_side:
                half = imgs[0].shape[1] // 2
                imgs = [imgs[0][:, :half], imgs[0][:, half:2 * half]]
            grey = [cv2.cvtColor(i, cv2.COLOR_BGR2GRAY) if i.ndim == 3 else i for i in imgs]
            seen = [board_seen(g, board) for g in grey]
            for side, s in zip(("left", "right"), seen):
                missing[side] += not s
            now = time.monotonic()
            if all(seen) and now - last_keep >= args.interval_s:
                cv2.imwrite(str(out / f"left_{kept:03d}.png"), imgs[0])
                cv2.imwrite(str(out / f"right_{kept:03d}.png"), imgs[1])
                kept += 1
                last_keep = now
                print(f"pair {kept}/{args.count} kept (frame {frames}): board in both", flush=True)
            elif now - last_say >= 2.0:
                blind = [side for side, ok in zip(("left", "right"), seen) if not ok]
                print(f"frame {frames}: board "
                      f"{'not seen by ' + ' and '.join(blind) if blind else 'in both'}"
                      f"; {kept}/{args.count} kept", flush=True)
                last_say = now
    finally:
        for cap in caps:
            cap.release()
    print(f"captured {kept} pair(s) from {frames} frame(s) into {out} (board missing: left "
          f"{missing['left']}, right {missing['right']} frames); next: rockstep calibrate "
          f"--images {out} --board {args.board} --square-m <square size in metres>")
    return 0 if kept else 1
