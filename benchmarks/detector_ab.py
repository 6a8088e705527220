"""Interleaved A/B of whole Detectors (model + geometry) on one stereo pair: ms per pair and per stage.

Sequential speed runs on a shared machine drift by more than the differences between two models;
this loads every model given in one process and runs them in turn, round after round, on the same pair
(the built-in 768x494 pair of ``polenet bench speed`` unless a pair and calibration are given)::

    python benchmarks/detector_ab.py stereo-fast runs/lite/stereo-lite.onnx --rounds 30

A model named with the suffix ``:whole`` runs with the right image's network window off
(``Detector(right_window=False)``: both images whole, in one batch), e.g. ``stereo-fast stereo-fast:whole``.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from polenet.runtime.detector import Detector


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("models", nargs="+", help="shipped names or ONNX files")
    ap.add_argument("--rounds", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--pair", nargs=2, metavar=("LEFT", "RIGHT"), help="a stereo pair instead of the built-in one")
    ap.add_argument("--calib", help="with --pair: its calibration file")
    args = ap.parse_args()
    if args.pair:
        from polenet.imageio import read_image
        from polenet.stereo.rig import StereoRig

        if not args.calib:
            ap.error("--pair needs --calib")
        left, right = (read_image(p) for p in args.pair)
        rig = StereoRig.load(args.calib)
    else:
        from polenet.evaluate.peer import synthetic_pair
        from polenet.evaluate.speed import default_rig

        (left, right), rig = synthetic_pair(), default_rig()
    dets = {m: Detector.load(m.removesuffix(":whole"), right_window=not m.endswith(":whole")) for m in args.models}
    for d in dets.values():
        for _ in range(args.warmup):
            d.detect(left, right, rig)
    wall = {m: [] for m in dets}
    stages = {m: [] for m in dets}
    for _ in range(args.rounds):
        for m, d in dets.items():
            t = time.perf_counter()
            res = d.detect(left, right, rig)
            wall[m].append(1e3 * (time.perf_counter() - t))
            stages[m].append(res.timing_ms)
    print(f"{args.rounds} interleaved rounds after {args.warmup} warm-ups; medians, ms per pair")
    for m in dets:
        st = ", ".join(f"{k} {np.median([s[k] for s in stages[m]]):.1f}" for k in stages[m][0])
        print(f"{m}: {np.median(wall[m]):.1f} (p90 {np.percentile(wall[m], 90):.1f}); {st}")


if __name__ == "__main__":
    main()
