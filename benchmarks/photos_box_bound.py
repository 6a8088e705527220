"""Upper bound on a model's box recall on labelled photos: is the mask or the scoring the bottleneck?

For every labelled pole, the best box IoU of *any* segment of the model (whatever its score), and of the
connected components of its thresholded per-pixel probability (``pole_prob > 0.5``), by the labelled
pole's height. A pole that no segment box covers at IoU >= 0.5 cannot be found by any classifier.
``--thresholds 0.6,0.7,...`` adds the bound of the union of the model's segments and those of its
segment mask cut at each higher per-pixel probability (``segment_mask AND pole_prob > t``: tighter,
split masks as extra proposals, each scored by the model's MLP if a runtime took them).

    python benchmarks/photos_box_bound.py ../shared/data/poles-real/valid --model photos [--side 640] [--thresholds 0.6,0.7,0.8,0.9,0.95]
"""
from __future__ import annotations

import argparse

import cv2
import numpy as np

from polenet.data.dataset import load_dataset
from polenet.evaluate.matching import box_iou_matrix
from polenet.runtime.features import label_top_k, run_perception
from polenet.runtime.model import OnnxModel


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--model", default="photos")
    ap.add_argument("--side", type=int, default=None, help="working size (longest side; default: the model's max_side)")
    ap.add_argument("--thresholds", default="", help="comma-separated pole_prob cuts for the union bound")
    args = ap.parse_args()
    cuts = [float(t) for t in args.thresholds.split(",") if t.strip()]
    ds = load_dataset(args.dataset)
    model = OnnxModel.load(args.model)
    side = args.side or model.metadata.get("max_side")
    top_k, min_area = int(model.metadata.get("top_k", 16)), int(model.metadata.get("min_area", 50))
    rows = []
    for item in ds:
        gt = np.array([list(i.bbox) for i in item.instances if i.category == "pole"], float).reshape(-1, 4)
        if not len(gt):
            continue
        img = cv2.imread(str(item.path))
        h, w = img.shape[:2]
        s = min(1.0, float(side) / max(h, w)) if side else 1.0
        if s != 1.0:
            img = cv2.resize(img, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
        o = run_perception(model, [img], 255.0, top_k, min_area, maps=("segment_mask",))[0]

        def boxes(stats):
            return np.array([[x / s, y / s, (x + bw) / s, (y + bh) / s] for x, y, bw, bh, _ in stats]).reshape(-1, 4)

        def best_iou(b):
            return box_iou_matrix(gt, b).max(1) if len(b) else np.zeros(len(gt))

        seg = boxes(o["stats"])
        best_seg = best_iou(seg)
        if "pole_prob" in o:
            _, st = label_top_k((o["pole_prob"] > 0.5).astype(np.uint8), 64, 10)
            pb = boxes(st)
            best_prob = best_iou(pb)
        else:
            best_prob = np.full(len(gt), np.nan)
        union = [seg]
        if cuts and "pole_prob" in o:
            for t in cuts:
                _, st = label_top_k((o["segment_mask"] > 0) & (o["pole_prob"] > t), top_k, min_area)
                union.append(boxes(st))
        best_union = best_iou(np.concatenate(union))
        rows += [(g[3] - g[1], a, b, c) for g, a, b, c in zip(gt, best_seg, best_prob, best_union)]
    r = np.array(rows)
    print(f"{args.dataset}: {len(r)} labelled poles, model {args.model}, working size {side}")
    print("height px   n    segment box IoU>=0.5   pole_prob>0.5 component IoU>=0.5")
    for lo, hi in [(0, 40), (40, 100), (100, 200), (200, 400), (400, 10_000)]:
        m = (r[:, 0] >= lo) & (r[:, 0] < hi)
        if m.any():
            print(f"{lo:>4}-{hi:<5} {m.sum():>4}   {np.mean(r[m, 1] >= 0.5):.3f}                  {np.mean(r[m, 2] >= 0.5):.3f}")
    print(f"all         {len(r):>4}   {np.mean(r[:, 1] >= 0.5):.3f}                  {np.mean(r[:, 2] >= 0.5):.3f}")
    if cuts:
        print(f"segments and the masks cut at pole_prob > {', '.join(f'{t:g}' for t in cuts)}: "
              f"{np.mean(r[:, 3] >= 0.5):.3f} of the labelled poles at box IoU >= 0.5")


if __name__ == "__main__":
    main()
