"""False poles on real stereo pairs that hold no utility pole: the Middlebury 2014 scenes.

Every pole a model reports on these real, calibrated, rectified indoor pairs (a recycling bin and a
curtain, chairs, toys, pipes) is a false pole; so is every cross-arm. The pairs are the ones
``../shared/data/middlebury/README.md`` describes (``im0.png`` / ``im1.png`` / ``calib.txt`` per scene),
the rig read from ``calib.txt`` (:meth:`polenet.StereoRig.from_middlebury`). Per model and scene: the poles
reported (score, left box, diameter), the cross-arms, and the seconds the detector took::

    python benchmarks/real_negatives.py ../shared/data/middlebury --model stereo --model stereo-fast
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from polenet.errors import InputError
from polenet.imageio import read_image
from polenet.runtime.detector import Detector
from polenet.stereo.rig import StereoRig


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", help="the Middlebury folder (one sub-folder per scene)")
    ap.add_argument("--model", action="append", help="shipped name or ONNX file (repeatable; default stereo)")
    args = ap.parse_args()
    scenes = sorted(p for p in Path(args.folder).iterdir() if (p / "calib.txt").is_file()) \
        if Path(args.folder).is_dir() else []
    if not scenes:
        print(f"polenet: error: {args.folder}: no scene folder with a calib.txt", file=sys.stderr)
        return 2
    try:
        pairs = []
        for s in scenes:
            left, right = read_image(s / "im0.png"), read_image(s / "im1.png")
            rig = StereoRig.from_middlebury(s / "calib.txt", image_size=(left.shape[1], left.shape[0]))
            pairs.append((s.name, left, right, rig))
        dets = {m: Detector.load(m) for m in (args.model or ["stereo"])}
    except InputError as exc:
        print(f"polenet: error: {exc}", file=sys.stderr)
        return 2
    for m, det in dets.items():
        n_poles = n_arms = 0
        for name, left, right, rig in pairs:
            t = time.perf_counter()
            res = det.detect(left, right, rig)
            dt = time.perf_counter() - t
            n_poles += len(res.poles)
            n_arms += len(res.crossarms)
            cells = "; ".join(f"{p.score:.2f} {list(p.left.bbox)} "
                              f"{'-' if p.diameter is None else f'{100 * p.diameter:.1f} cm'}" for p in res.poles)
            print(f"{m} {name}: {len(res.poles)} pole(s) {cells or ''}, {len(res.crossarms)} cross-arm(s), {dt:.2f} s")
        print(f"{m}: {n_poles} false pole(s) and {n_arms} false cross-arm(s) on {len(pairs)} real pairs without a pole")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
