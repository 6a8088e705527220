"""``polenet calibrate``: a ``calib.yaml`` from chessboard stereo pairs (Zhang's method)."""
from __future__ import annotations

import argparse
import re

from polenet.errors import InputError

HELP = "calibrate a stereo rig from chessboard pairs and write calib.yaml"
DESCRIPTION = """\
Calibrate a stereo rig from images of a planar chessboard (Zhang's method: corners with sub-pixel
refinement, each camera alone with cv2.calibrateCamera, then cv2.stereoCalibrate).

DIR holds left* and right* images (PNG, JPEG, TIFF or BMP), paired by what follows 'left'/'right'
in the file name (left01.jpg with right01.jpg). Pairs where the board is not found in both images
are listed and skipped. Prints the RMS reprojection error, each pair's error and the epipolar error;
writes the OpenCV FileStorage YAML of INTERFACE.md (T in the unit of --square, metres by default).
"""
EPILOG = "example: polenet calibrate shots/ --pattern 9x6 --square 0.025 --out calib.yaml"


def _pattern(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"\s*(\d+)\s*[xX,]\s*(\d+)\s*", text)
    if not m or int(m.group(1)) < 2 or int(m.group(2)) < 2:
        raise argparse.ArgumentTypeError(f"pattern must be COLSxROWS of inner corners, e.g. 9x6 (got {text!r})")
    return int(m.group(1)), int(m.group(2))


def _square(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"square must be a number (metres), got {text!r}") from None
    if not v > 0 or v != v or v == float("inf"):
        raise argparse.ArgumentTypeError(f"square must be a positive size in metres, got {text!r}")
    return v


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("calibrate", help=HELP, description=DESCRIPTION, epilog=EPILOG,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dir", metavar="DIR", help="folder of left*/right* chessboard images")
    p.add_argument("--pattern", type=_pattern, default=(9, 6), metavar="COLSxROWS",
                   help="inner corners of the board, columns x rows (default 9x6)")
    p.add_argument("--square", type=_square, default=0.025, metavar="METRES",
                   help="side of one square in metres (default 0.025)")
    p.add_argument("--out", default="calib.yaml", metavar="FILE", help="calibration file to write (default calib.yaml)")
    p.add_argument("--fix-intrinsics", action="store_true",
                   help="keep each camera's own intrinsics in the stereo step (default: refine them jointly)")
    p.add_argument("--min-pairs", type=int, default=4, metavar="N",
                   help="fewest pairs with the board found in both images (default 4)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from polenet.stereo.calibrate import calibrate_stereo

    if args.min_pairs < 3:
        raise InputError(None, f"--min-pairs must be at least 3, got {args.min_pairs}")
    res = calibrate_stereo(args.dir, pattern=args.pattern, square=args.square,
                           refine_intrinsics=not args.fix_intrinsics, min_pairs=args.min_pairs)
    res.rig.save(args.out)
    rig = res.rig
    total = len(res.used_pairs) + len(res.missing_pairs) + len(res.unreadable_pairs)
    print(f"pairs used: {len(res.used_pairs)} of {total}")
    print(f"RMS reprojection error: {res.rms:.4f} px")
    print(f"mean epipolar error: {res.epipolar_error:.4f} px")
    print("per-pair RMS error (px):")
    for name in res.used_pairs:
        print(f"  {name or '(empty)'}: {res.per_pair_errors[name]:.4f}")
    if res.missing_pairs:
        print("board not found in: " + ", ".join(res.missing_pairs))
    else:
        print("board not found in: (none)")
    if res.unpaired:
        print("images without a partner: " + ", ".join(res.unpaired))
    for problem in res.unreadable:
        print(f"unreadable, pair skipped: {problem}")
    print(f"focal length: left {rig.K1[0, 0]:.2f} x {rig.K1[1, 1]:.2f} px, "
          f"right {rig.K2[0, 0]:.2f} x {rig.K2[1, 1]:.2f} px")
    print(f"baseline: {rig.baseline:.6g} (unit of --square)")
    print(f"wrote {args.out}")
    return 0
