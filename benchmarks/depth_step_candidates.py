"""How well the depth step (polenet.runtime.depth_step) tells true poles from other segments.

Runs the detector on a labelled stereo set, takes every left segment scoring at least ``--min-score``,
labels it a pole when its box has IoU >= 0.5 with a labelled pole, measures its depth step (the pole's
depth from its own axis matches, as for a candidate without a partner) and prints, per class, how many
had a side measured and the quartiles of the smaller measured step, and how many lie under / over
``--split``.

    python benchmarks/depth_step_candidates.py datasets/close-val-8300 [--model stereo] [--min-score 0.1]
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from polenet.evaluate.matching import box_iou
from polenet.evaluate.run import labelled_pairs
from polenet.runtime.depth_step import depth_step
from polenet.runtime.detector import Detector
from polenet.runtime.pole import describe_segment


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--model", default="stereo")
    ap.add_argument("--min-score", type=float, default=0.1)
    ap.add_argument("--split", type=float, default=0.15, help="step that the summary splits at")
    args = ap.parse_args()
    det = Detector.load(args.model)
    rows, ms = {True: [], False: []}, []
    for _, rig, left, right, gts in labelled_pairs(args.dataset, args.model):
        res = det.detect(left, right, rig=rig, keep_all=True)
        for c in res.candidates:
            if c.score < args.min_score:
                continue
            pole = max((box_iou(g, c.bbox) for g in gts), default=0.0) >= 0.5
            t = time.perf_counter()
            s = depth_step(describe_segment(c.mask), left, right, rig)
            ms.append(1e3 * (time.perf_counter() - t))
            rows[pole].append(s.step)
    print(f"{args.dataset}: candidates scoring >= {args.min_score} ({args.model}), depth step "
          f"median {np.median(ms):.1f} ms each")
    for pole in (True, False):
        steps = rows[pole]
        got = np.array([v for v in steps if v is not None])
        q = np.percentile(got, [25, 50, 75]).round(2).tolist() if len(got) else []
        print(f"  {'poles ' if pole else 'others'}: {len(steps)} candidates, {len(got)} with a side measured; "
              f"smaller step quartiles {q}; < {args.split}: {int((got < args.split).sum())}, "
              f">= {args.split}: {int((got >= args.split).sum())}")


if __name__ == "__main__":
    main()
