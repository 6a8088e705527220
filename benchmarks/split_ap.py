"""AP50 of `polenet evaluate` reports on two fixed halves of their data set (by photo group), to choose on one
half and report the other.

A choice made on the whole of a test set leaves no unbiased figure; this splits the set's photos in two by an
md5 of their group name (a Roboflow ``.rf.`` copy stays with its photo) and prints each report's P/R/AP50 per
half and on all, from the report's own per-image records (the same matching and COCO AP as the report).

    python benchmarks/split_ap.py runs/ev-a/report.json runs/ev-b/report.json
"""
from __future__ import annotations

import argparse
import hashlib
import json
import re
import sys

import numpy as np

from polenet.evaluate.metrics import average_precision_coco


def half_of(name: str) -> int:
    """0 or 1: the photo's half (by its group, the name before ``.rf.``)."""
    group = re.split(r"\.rf\.", name)[0]
    return int(hashlib.md5(group.encode()).hexdigest(), 16) % 2


def figures(images: list[dict]) -> tuple[float, float, float, int]:
    """AP50 (COCO), precision and recall at the operating point, and the labelled poles, of ``images``."""
    scores, tp, n_gt, det_tp, det_fp, found = [], [], 0, 0, 0, 0
    for im in images:
        n_gt += len(im["gt_boxes"])
        found += sum(im["gt_detected"])
        scores += im["pred_scores"]
        tp += im["pred_is_tp"]
        det_tp += im["tp"]
        det_fp += im["fp"]
    ap = average_precision_coco(scores, tp, n_gt)
    return ap, det_tp / max(1, det_tp + det_fp), found / max(1, n_gt), n_gt


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("reports", nargs="+", help="report.json files of polenet evaluate")
    args = ap.parse_args(argv)
    print(f"{'report':50s} {'half':>5s} {'photos':>6s} {'poles':>5s} {'P':>6s} {'R':>6s} {'AP50':>6s}")
    for path in args.reports:
        try:
            doc = json.load(open(path))
        except (OSError, ValueError) as exc:
            print(f"{path}: not a readable report ({exc})", file=sys.stderr)
            return 2
        for model, images in doc["images"].items():
            label = f"{path} [{model}]"[-50:]
            for half, sel in (("A", 0), ("B", 1), ("all", None)):
                ims = [im for im in images if sel is None or half_of(im["name"]) == sel]
                a, p, r, n = figures(ims)
                print(f"{label:50s} {half:>5s} {len(ims):6d} {n:5d} {p:6.3f} {r:6.3f} {a:6.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
