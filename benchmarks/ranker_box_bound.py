"""Upper bound of a ranker model's boxes on labelled photos: how many labelled poles have *any* proposal
box at IoU >= 0.5, with the proposals' own boxes and, for a box-regressing ranker, with the moved ones,
and how many of those the ranker's suppression (``nms_iou``) and painting (``min_area``) keep: what the
detector's candidates can reach at most (a bound on the evaluation's highest recall).

No classifier can find a pole that no box covers; this says whether the proposals or the scoring is what
limits the AP50 (docs/evaluation.md, sessions 16-17). Best IoU per labelled pole, in bins.

    python benchmarks/ranker_box_bound.py ../shared/data/poles-real/valid --model photos
"""
from __future__ import annotations

import argparse

import numpy as np

from polenet import Detector
from polenet.data.dataset import load_dataset
from polenet.evaluate.matching import box_iou_matrix
from polenet.runtime.ranker import score_proposals, suppress
from polenet.train.fit_ranker import photo_proposals


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--model", default="photos")
    args = ap.parse_args()
    det = Detector.load(args.model)
    r = det.ranker
    if r is None:
        raise SystemExit(f"{args.model}: this model has no proposal ranker (python benchmarks/photos_box_bound.py measures its segments)")
    own, moved, kept, painted = [], [], [], []
    for item in load_dataset(args.dataset):
        if not any(i.category == "pole" for i in item.instances):
            continue
        o, wl, p, gt = photo_proposals(det, r, item)  # IoU is the same at the working size
        if not len(p.boxes):
            for v in (own, kept, painted) + ((moved,) if r.regress else ()):
                v += [0.0] * len(gt)
            continue
        own += list(box_iou_matrix(gt, p.boxes).max(1))
        s, boxes = score_proposals(det.model, r, p, o["pole_prob"], o["image"], wl)  # as rank() scores them
        if r.regress:
            moved += list(box_iou_matrix(gt, boxes).max(1))
        keep, *_, idx, _ = suppress(p, s, boxes, r, det.min_area)  # as polenet.runtime.ranker.rank ends
        # (soft-NMS may leave no box above its floor)
        kept += list(box_iou_matrix(gt, boxes[keep]).max(1)) if len(keep) else [0.0] * len(gt)
        painted += list(box_iou_matrix(gt, boxes[idx]).max(1)) if len(idx) else [0.0] * len(gt)
    own = np.array(own)
    print(f"{args.dataset}: {len(own)} labelled poles, model {args.model}")
    bins = [0, 0.1, 0.3, 0.5, 1.01]
    print("best IoU of the proposals' own boxes: " + ", ".join(
        f"[{a:g}, {min(b, 1):g}) {np.mean((own >= a) & (own < b)):.3f}" for a, b in zip(bins[:-1], bins[1:])))
    print(f"labelled poles with a proposal box at IoU >= 0.5: {np.mean(own >= 0.5):.3f}")
    if moved:
        m = np.array(moved)
        print(f"... with a moved box: {np.mean(m >= 0.5):.3f}; with either: {np.mean(np.maximum(own, m) >= 0.5):.3f}")
    print(f"... with a box the suppression keeps (NMS IoU {r.nms_iou:g}): {np.mean(np.array(kept) >= 0.5):.3f}; "
          f"and painting keeps: {np.mean(np.array(painted) >= 0.5):.3f}")


if __name__ == "__main__":
    main()
