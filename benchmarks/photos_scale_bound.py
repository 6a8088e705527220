"""At which working size do a ranker model's proposals cover the labelled poles? (one scale or two)

For every labelled pole of a photo set, the best box IoU of the ranker's proposals (their own boxes,
:func:`polenet.runtime.ranker.make_proposals`: the model's segments, its cut masks and probability
components) when the model runs with the image resized to a longest side of ``--base`` pixels, of
``--side`` pixels, and of the union of both, by the labelled pole's height (original pixels). A pole no
proposal covers cannot be found by any ranker (``benchmarks/ranker_box_bound.py`` also follows the
moves, the suppression and the painting at the file's own working size).

    python benchmarks/photos_scale_bound.py ../shared/data/poles-real/valid --model photos --base 640 --side 1280
"""
from __future__ import annotations

import argparse

import cv2
import numpy as np

from polenet import Detector
from polenet.data.dataset import load_dataset
from polenet.evaluate.matching import box_iou_matrix
from polenet.imageio import read_image, white_level
from polenet.runtime.ranker import CONTEXT_OUTPUT, make_proposals


def proposal_boxes(det: Detector, img: np.ndarray, wl: float, side: int) -> np.ndarray:
    """The ranker's proposal boxes ``(n, 4)`` with the model run at longest side ``side``, in the image's pixels."""
    det.work_side = side
    outs, s = det.perceive([img], wl)
    o = outs[0]
    p = make_proposals(o["labels"], o["stats"], o["scores"], o["segment_mask"], o["pole_prob"], det.ranker,
                       det.score_features, det.top_k, det.min_area, context=o.get(CONTEXT_OUTPUT))
    return p.boxes / s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--model", default="photos")
    ap.add_argument("--base", type=int, default=640, help="the first working size (longest side, px)")
    ap.add_argument("--side", type=int, default=1280, help="the second working size (longest side, px)")
    args = ap.parse_args()
    det = Detector.load(args.model)
    if det.ranker is None:
        raise SystemExit(f"{args.model}: this model has no proposal ranker")
    rows = []
    for item in load_dataset(args.dataset):
        gt = np.array([list(i.bbox) for i in item.instances if i.category == "pole"], float).reshape(-1, 4)
        if not len(gt):
            continue
        img = read_image(item.path)
        wl = white_level(img)
        best = []
        for side in (args.base, args.side):
            b = proposal_boxes(det, img, wl, side)
            best.append(box_iou_matrix(gt, b).max(1) if len(b) else np.zeros(len(gt)))
        rows += list(zip(gt[:, 3] - gt[:, 1], best[0], best[1]))
    a = np.array(rows, float).reshape(-1, 3)
    print(f"{args.dataset}: {len(a)} labelled poles, model {args.model}; shares of the poles whose best proposal "
          f"box has IoU < 0.1 / >= 0.5, at {args.base} px, at {args.side} px, with both scales' proposals")
    for lo, hi in ((0, 50), (50, 100), (100, 200), (200, np.inf), (0, np.inf)):
        sel = (a[:, 0] >= lo) & (a[:, 0] < hi)
        u = np.maximum(a[sel, 1], a[sel, 2])
        print(f"height [{lo:g}, {hi:g}) px: {int(sel.sum())} poles | IoU < 0.1: {np.mean(a[sel, 1] < 0.1):.2f} / "
              f"{np.mean(a[sel, 2] < 0.1):.2f} / {np.mean(u < 0.1):.2f} | IoU >= 0.5: {np.mean(a[sel, 1] >= 0.5):.2f} / "
              f"{np.mean(a[sel, 2] >= 0.5):.2f} / {np.mean(u >= 0.5):.2f}")


if __name__ == "__main__":
    main()
