"""``polenet detect``: stereo pairs (or single photos) in, ``detections.json`` (and overlays) out."""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from polenet.errors import InputError

log = logging.getLogger(__name__)

_IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm", ".ppm")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "detect",
        help="find poles, cross-arms, holes and nuts in stereo pairs",
        description="Find the utility pole, its cross-arm, the bolt holes and the nuts in each stereo pair and "
        "write their 2D boxes and 3D positions (left camera frame, metres) as detections.json. A pair folder "
        "holds left.png and right.png; left.png alone is a single photo (2D fields only). Without PAIR_DIR or "
        "--left, runs on the bundled demo pair.",
    )
    p.add_argument("pairs", nargs="*", metavar="PAIR_DIR", help="pair folders (left.png, right.png)")
    p.add_argument("--left", help="left image (instead of pair folders)")
    p.add_argument("--right", help="right image (with --left)")
    p.add_argument("--calib", help="calib.yaml (default: PAIR_DIR/calib.yaml, then its parent's calib.yaml)")
    p.add_argument("--model", default=None,
                   help="ONNX file from 'polenet export', or a shipped model: stereo (default), stereo-fast "
                   "(the perception at half resolution, about 1.5x faster), photos, hand-tuned")
    p.add_argument("--pole-spec", default=None,
                   help="pole-spec.yaml, or a shipped spec name (japanese-concrete, mexican-concrete)")
    p.add_argument("--threshold", type=float, default=None,
                   help="decision threshold on the model's pole score, in (0, 1) (default: the model's own, chosen "
                   "on validation); higher trades recall for precision")
    p.add_argument("--no-merge", action="store_true",
                   help="do not join the collinear fragments of an accepted segment (a pole cut by its cross-arm, "
                   "its shading or a wire) into one segment; by default they are joined when the model accepts the union")
    p.add_argument("--verify-threshold", type=float, default=None,
                   help="in stereo pairs, also take segments scoring at least this (under the model's decision "
                   "threshold) whose 3D confirms a pole (diameter in the pole spec, both cameras' radii agree); "
                   "default: the model's stored value, if any and --threshold is not given, else off")
    p.add_argument("--no-stereo-score", action="store_true",
                   help="in stereo pairs, score a pole by its left segment's classifier alone, not by the model's "
                   "stored stereo score (both cameras' classifiers and the pair's 3D)")
    p.add_argument("--partner-threshold", type=float, default=None,
                   help="in stereo pairs, right-image segments scoring at least this are the candidate partners "
                   "that give a left pole its 3D (a right segment is never a pole on its own); default: 0.6 x the "
                   "decision threshold")
    p.add_argument("--out-dir", help="write OUT_DIR/<pair folder name>.json instead of PAIR_DIR/detections.json "
                   "(with --left: OUT_DIR/<left image name>.json)")
    p.add_argument("--json", help="with --left: write the result here (default: stdout)")
    p.add_argument("--overlay", action="store_true",
                   help="also write an overlay PNG beside each JSON (pole green, not-pole red, unsure blue)")
    p.add_argument("--demo", metavar="DIR", nargs="?", const="polenet-demo",
                   help="write the bundled demo pair into DIR (default ./polenet-demo) and run on it")
    p.set_defaults(func=run)


def _find_image(folder: Path, stem: str) -> Path | None:
    for ext in _IMAGE_EXTS:
        cand = folder / f"{stem}{ext}"
        if cand.is_file():
            return cand
    return None


def _calib_for(pair: Path, explicit: str | None) -> Path | None:
    if explicit:
        return Path(explicit)
    for cand in (pair / "calib.yaml", pair.parent / "calib.yaml"):
        if cand.is_file():
            return cand
    return None


def run(args: argparse.Namespace) -> int:
    from polenet.cli.main import UsageError
    from polenet.imageio import read_image
    from polenet.runtime.detector import Detector
    from polenet.runtime.overlay import write_overlay
    from polenet.atomic import write_text_atomic
    from polenet.spec import load_spec
    from polenet.stereo.rig import StereoRig

    if args.left and args.pairs:
        raise UsageError("give pair folders or --left/--right, not both")
    if args.right and not args.left:
        raise UsageError("--right needs --left")
    if args.json and not args.left:
        raise UsageError("--json goes with --left; for pair folders use --out-dir")
    if args.left and args.json and args.out_dir:
        raise UsageError("with --left give --json or --out-dir, not both")
    if args.left and args.overlay and not (args.json or args.out_dir):
        raise UsageError("--overlay with --left needs --json or --out-dir (the overlay is written beside the JSON)")
    for flag, value in (("--threshold", args.threshold), ("--verify-threshold", args.verify_threshold),
                        ("--partner-threshold", args.partner_threshold)):
        if value is not None and not 0.0 < value < 1.0:
            raise UsageError(f"{flag} must be in (0, 1), got {value}")
    pairs = [Path(p) for p in args.pairs]
    if args.demo is not None or (not pairs and not args.left):
        from polenet.runtime.demo import write_demo_pair

        demo_dir = Path(args.demo or "polenet-demo")
        pairs = [write_demo_pair(demo_dir)]
        print(f"demo pair written to {pairs[0]}")

    spec = load_spec(args.pole_spec)
    # one model load serves all pairs
    detector = Detector.load(args.model, spec=spec, threshold=args.threshold,
                             verify_threshold=args.verify_threshold, merge=not args.no_merge,
                             partner_threshold=args.partner_threshold,
                             fusion=None if args.no_stereo_score else "model")

    if args.left:
        left = read_image(args.left)
        right = read_image(args.right) if args.right else None
        rig = None
        if args.calib:
            rig = StereoRig.load(args.calib)
        elif right is not None:
            calib = _calib_for(Path(args.left).parent, None)
            rig = StereoRig.load(calib) if calib else None
        result = detector.detect(left, right, rig=rig, keep_all=args.overlay, left_path=args.left, right_path=args.right)
        doc = json.dumps(result.to_json(), indent=2)
        target = Path(args.json) if args.json else (
            Path(args.out_dir) / (Path(args.left).stem + ".json") if args.out_dir else None)
        if target is not None:
            target.parent.mkdir(parents=True, exist_ok=True)
            write_text_atomic(target, doc + "\n")
            if args.overlay:
                write_overlay(target.with_suffix(".png"), left, result, threshold=detector.threshold)
        else:
            sys.stdout.write(doc + "\n")
        return 0

    failures = 0
    out_dir = Path(args.out_dir) if args.out_dir else None
    for pair in pairs:
        try:
            if not pair.is_dir():
                raise InputError(pair, "pair folder does not exist" if not pair.exists() else "is not a folder")
            left_path = _find_image(pair, "left")
            if left_path is None:
                raise InputError(pair, "pair folder has no left image (left.png)")
            right_path = _find_image(pair, "right")
            left = read_image(left_path)
            right = read_image(right_path) if right_path else None
            rig = None
            if right is not None:
                calib = _calib_for(pair, args.calib)
                if calib is None:
                    log.warning("%s: no calib.yaml found: 2D fields only", pair)
                else:
                    rig = StereoRig.load(calib)
            result = detector.detect(left, right, rig=rig, keep_all=args.overlay, left_path=left_path, right_path=right_path)
            target = (out_dir / f"{pair.resolve().name}.json") if out_dir else pair / "detections.json"
            write_text_atomic(target, json.dumps(result.to_json(), indent=2) + "\n")
            line = f"{target}: {len(result.poles)} pole(s), {len(result.crossarms)} cross-arm(s)"
            if args.overlay:
                overlay = target.with_suffix(".png") if out_dir else pair / "overlay.png"
                write_overlay(overlay, left, result, threshold=detector.threshold)
                line += f"; overlay {overlay}"
            print(line)
        except InputError as exc:
            failures += 1
            print(f"polenet: error: {exc}", file=sys.stderr)
    return 2 if failures else 0
