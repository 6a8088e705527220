"""Where a stereo model's missed poles are lost: no segment, the diameter gate, the score, the floor.

For every labelled pole of labelled stereo sets, the left segment with the best box IoU (whatever its
score) and what the detector did with it:

- ``found``: a listed pole has IoU >= 0.5 with it;
- ``no segment``: no left segment reaches IoU 0.5 (a fragment, or a segment joined to something else);
- ``under floor``: the segment scores under the stereo score's floor (not a candidate);
- ``diameter gate``: a candidate whose stereo diameter falls outside the pole spec (dropped);
- ``under threshold``: measured, its stereo score under the decision threshold.

    python benchmarks/stereo_misses.py datasets/synth-val datasets/close-val-8300 [--model stereo] [--list]
"""
from __future__ import annotations

import argparse
from collections import Counter

from polenet.evaluate.matching import box_iou
from polenet.evaluate.run import labelled_pairs
from polenet.runtime.detector import Detector


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("datasets", nargs="+")
    ap.add_argument("--model", default="stereo")
    ap.add_argument("--list", action="store_true", help="print every missed pole")
    args = ap.parse_args()
    det = Detector.load(args.model)
    plain = Detector(det.model, fusion=None)  # the same segments, scored by the classifier alone
    floor = det.fusion.floor if det.fusion is not None else det.threshold
    total = Counter()
    for path in args.datasets:
        counts = Counter()
        for item, rig, left, right, gts in labelled_pairs(path, args.model):
            res = det.detect(left, right, rig=rig, keep_all=True)
            raw = {tuple(c.bbox): c.score for c in plain.detect(left, right, rig=rig, keep_all=True).candidates}
            for g in gts:
                if any(box_iou(g, p.left.bbox) >= 0.5 for p in res.poles):
                    counts["found"] += 1
                    continue
                best = max(res.candidates or [], key=lambda c: box_iou(g, c.bbox), default=None)
                if best is None or box_iou(g, best.bbox) < 0.5:
                    why = "no segment"
                elif raw.get(tuple(best.bbox), 0.0) < floor:
                    why = "under floor"
                elif best.features is None:
                    why = "diameter gate"
                else:
                    why = "under threshold"
                counts[why] += 1
                if args.list:
                    iou = 0.0 if best is None else box_iou(g, best.bbox)
                    seg = raw.get(tuple(best.bbox)) if best is not None else None
                    print(f"  {path} {item.pair}: {why} (best IoU {iou:.2f}, segment score "
                          f"{'-' if seg is None else f'{seg:.2f}'}, box height {g[3] - g[1]:.0f} px)")
        print(f"{path}: {dict(counts)}")
        total.update(counts)
    print(f"all: {dict(total)}")


if __name__ == "__main__":
    main()
