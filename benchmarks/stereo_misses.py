"""Where a stereo model's missed poles are lost: no segment, the diameter gate, the score, the floor.

For every labelled pole of labelled stereo sets, the left segment with the best box IoU (whatever its
score) and what the detector did with it:

- ``found``: a listed pole has IoU >= 0.5 with it;
- ``no segment``: no left segment reaches IoU 0.5 (a fragment, or a segment joined to something else);
- ``under floor``: the segment scores under the stereo score's floor (not a candidate);
- ``diameter gate``: a candidate whose stereo diameter falls outside the pole spec (dropped);
- ``under threshold``: measured, its stereo score under the decision threshold.

With ``--false`` it also lists the false poles (reported poles with box IoU < 0.5 against every labelled
pole; the evaluation counts some of them as found, by its projected-axis rule) and what lies under each:
a labelled pole covering a third of its box or more (a fragment or a leak), else the smallest labelled
distractor covering half of it or more (with its kind from a synthetic pair's ``truth.json``: column,
wall, another pole kind), else nothing labelled.

    python benchmarks/stereo_misses.py datasets/synth-val datasets/close-val-8300 [--model stereo] [--list] [--false]
"""
from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

from polenet.evaluate.matching import box_iou
from polenet.evaluate.run import labelled_pairs
from polenet.runtime.detector import Detector


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("datasets", nargs="+")
    ap.add_argument("--model", default="stereo")
    ap.add_argument("--list", action="store_true", help="print every missed pole")
    ap.add_argument("--false", action="store_true", help="print every false pole and what lies under it")
    args = ap.parse_args()
    det = Detector.load(args.model)
    plain = Detector(det.model, fusion=None)  # the same segments, scored by the classifier alone
    floor = det.fusion.floor if det.fusion is not None else det.threshold
    total, false_kinds = Counter(), Counter()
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
            if args.false:
                for p in res.poles:
                    if all(box_iou(g, p.left.bbox) < 0.5 for g in gts):
                        what = _under(item, p.left.bbox)
                        false_kinds[what.split(" ")[0]] += 1
                        print(f"  {path} {item.pair}: false pole, score {p.score:.2f}, box {p.left.bbox}: {what}")
        print(f"{path}: {dict(counts)}")
        total.update(counts)
    print(f"all: {dict(total)}")
    if args.false:
        print(f"false poles: {dict(false_kinds)}")


def _cover(box, other) -> float:
    """The fraction of ``box``'s area that ``other`` covers."""
    inter = (max(box[0], other[0]), max(box[1], other[1]), min(box[2], other[2]), min(box[3], other[3]))
    area = _area(box)
    return _area(inter) / area if area > 0 else 0.0


def _under(item, box) -> str:
    """What a false pole's box lies on: a labelled pole covering at least a third of it (a fragment or a
    leak), else the smallest labelled distractor covering at least half of it (a column before a wall is
    the column), else nothing labelled."""
    kinds = {}
    truth = Path(item.path).parent / "truth.json"
    if truth.is_file():
        for d in json.loads(truth.read_text()).get("distractors", []):
            kinds[d.get("instance")] = d.get("kind", "distractor")
    poles = [(_cover(box, i.bbox), i) for i in item.instances if i.category == "pole"]
    best = max(poles, key=lambda t: t[0], default=(0.0, None))
    if best[0] >= 1.0 / 3.0:
        return f"pole (a fragment or a leak), covering {best[0]:.0%} of it"
    others = [(_area(i.bbox), _cover(box, i.bbox), i) for i in item.instances if i.category != "pole"]
    others = [t for t in others if t[1] >= 0.5]
    if not others:
        return "nothing labelled"
    _, c, ins = min(others, key=lambda t: t[0])
    return f"{kinds.get(ins.instance, ins.category)} (distractor), covering {c:.0%} of it"


def _area(b) -> float:
    return max(0.0, b[2] - b[0]) * max(0.0, b[3] - b[1])


if __name__ == "__main__":
    main()
