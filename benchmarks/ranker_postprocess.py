"""Inference-only variants of a ranker model's last step on labelled photos: AP50 and best F1 of each.

The photos are run once through the model and its ranker (scores and box moves of every proposal, and
of every proposal's mirrored patch); the variants then re-run only what follows the scoring:

- ``base``: what the runtime does (:func:`polenet.runtime.ranker.suppress`: NMS at the file's
  ``nms_iou``, or its soft-NMS where the file has ``soft_sigma``, on the moved boxes, then painting, which
  drops none where the file has ``keep_covered``); ``no paint``: the survivors all kept;
- ``nms X``: another suppression IoU;
- ``mirror ...``: test-time mirroring, the ranker's score (and box moves, mirrored back) on the
  mirrored patch averaged with the plain one (the fit mirrors patches as its augmentation);
- ``soft-NMS``: Bodla et al. 2017, each box's score decayed by ``exp(-IoU^2 / sigma)`` (Gaussian) or
  ``1 - IoU`` above 0.3 (linear) with every higher-scored kept box instead of removing it, kept down
  to 0.01, then painted (``..., no paint``: the survivors all kept);
- ``vote X``: after NMS, each kept box replaced by the score-weighted mean of every box (its own and
  those it suppressed) at IoU >= ``X`` with it (box voting, Gidaris & Komodakis 2015), the score kept;
- ``contain X``: after NMS, also a box that lies for more than ``X`` of its area inside a higher-scored
  kept box is dropped (fragments of one pole).

AP50 and F1 are the evaluation's (COCO-interpolated AP at box IoU 0.5, greedy matching per photo), on
the reported (moved) boxes at the model's working size; ``base`` equals ``polenet evaluate``'s AP50 when
that size is the photos' own (the detector rounds the boxes to the image's pixels: a file run at twice
the photos' size gave 0.229 here and 0.222 there).

    python benchmarks/ranker_postprocess.py ../shared/data/poles-real/valid --model photos
"""
from __future__ import annotations

import argparse

import numpy as np

from polenet import Detector
from polenet.data.dataset import load_dataset
from polenet.evaluate import metrics as M
from polenet.evaluate.matching import box_iou_matrix, match_detections
from polenet.runtime.ranker import nms, paint, patches, ranker_scores, refine_boxes
from polenet.runtime.ranker import soft_nms as runtime_soft_nms
from polenet.train.fit_ranker import photo_proposals


def soft_nms(boxes: np.ndarray, scores: np.ndarray, sigma: float = 0.5, floor: float = 0.01,
             linear: bool = False, over: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """Soft-NMS, Gaussian or linear above ``over`` (:func:`polenet.runtime.ranker.soft_nms`): indices kept
    (best first) and the decayed scores."""
    return runtime_soft_nms(boxes, scores, sigma, floor, linear=over if linear else 0.0)


def vote_boxes(boxes: np.ndarray, scores: np.ndarray, idx: np.ndarray, iou: float) -> np.ndarray:
    """Box voting: each box ``boxes[idx]`` replaced by the ``scores``-weighted mean of all ``boxes`` at
    IoU >= ``iou`` with it (itself included)."""
    b = np.asarray(boxes, np.float64)
    near = box_iou_matrix(b[idx], b) >= iou
    near[np.arange(len(idx)), idx] = True
    w = near * np.asarray(scores, np.float64)[None, :]
    return (w @ b) / np.maximum(w.sum(1, keepdims=True), 1e-12)


def _inside_share(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(n, m)``: the share of each box of ``a``'s area inside each box of ``b``."""
    x0, y0 = np.maximum(a[:, None, 0], b[None, :, 0]), np.maximum(a[:, None, 1], b[None, :, 1])
    x1, y1 = np.minimum(a[:, None, 2], b[None, :, 2]), np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    return inter / np.maximum((a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1]), 1.0)[:, None]


def collect(det: Detector, dataset: str) -> list[dict]:
    r = det.ranker
    out = []
    for item in load_dataset(dataset):
        o, wl, p, gt = photo_proposals(det, r, item)
        p.label_images = [li.astype(np.int16) if li.max(initial=0) < 32767 else li for li in p.label_images]
        rec = {"gt": gt, "props": p}
        if len(p.boxes):
            pt = patches(o["image"], wl, o["pole_prob"], p, r.patch_size, r.patch_context) if r.patch_size else None
            if r.regress:
                s, d = ranker_scores(det.model, p.features, pt, boxes=True)
                sf, df = ranker_scores(det.model, p.features, np.ascontiguousarray(pt[..., ::-1]), boxes=True)
                df = np.stack([-df[:, 2], df[:, 1], -df[:, 0], df[:, 3]], 1)  # back to the image's frame
            else:
                s, d = ranker_scores(det.model, p.features, pt), np.zeros((len(p.boxes), 4))
                sf = ranker_scores(det.model, p.features, np.ascontiguousarray(pt[..., ::-1])) if pt is not None else s
                df = d
            h, w = o["labels"].shape
            rec.update(s=s, d=d, sf=sf, df=df, size=(w, h))
        out.append(rec)
    return out


def score(recs: list[dict], min_area: int, nms_iou: float, mirror: str = "", soft: dict | None = None,
          contain: float | None = None, do_paint: bool = True, vote: float | None = None
          ) -> tuple[float, float, float, int]:
    """AP50, best F1, its threshold and the number of reported boxes of one variant."""
    S, T, n_gt = [], [], 0
    for rec in recs:
        gt = rec["gt"]
        n_gt += len(gt)
        if "s" not in rec:
            continue
        p = rec["props"]
        s, d = rec["s"], rec["d"]
        if mirror == "both":
            s, d = (rec["s"] + rec["sf"]) / 2, (rec["d"] + rec["df"]) / 2
        elif mirror == "score":
            s = (rec["s"] + rec["sf"]) / 2
        b = refine_boxes(p.boxes, d, rec["size"])
        if soft is not None:
            keep, s = soft_nms(b, s, **soft)
        else:
            keep = nms(b, s, nms_iou)
        if contain is not None and len(keep):
            share = _inside_share(b[keep], b[keep])
            drop = np.zeros(len(keep), bool)
            for a in range(1, len(keep)):
                drop[a] = bool(np.any(~drop[:a] & (share[a, :a] > contain)))
            keep = keep[~drop]
        if do_paint:
            _, _, sc, idx, _ = paint(p, keep, s, min_area, which=True)
        else:
            idx, sc = keep, s[keep]
        out = b[idx].reshape(-1, 4)
        if vote is not None and len(idx):
            out = vote_boxes(b, s, idx, vote)
        m = match_detections(list(sc), out, gt)
        S += list(sc)
        T += list(m.pred_to_gt >= 0)
    S, T = np.array(S), np.array(T, bool)
    ap = M.average_precision_coco(S, T, n_gt)
    order = np.argsort(-S, kind="stable")
    f1 = 2 * np.cumsum(T[order]) / (np.arange(1, len(S) + 1) + n_gt) if len(S) else np.zeros(1)
    i = int(np.argmax(f1))
    return ap, float(f1[i]), float(S[order][i]) if len(S) else float("nan"), len(S)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--model", default="photos")
    args = ap.parse_args()
    det = Detector.load(args.model)
    r = det.ranker
    if r is None:
        raise SystemExit(f"{args.model}: this model has no proposal ranker")
    recs = collect(det, args.dataset)
    n = r.nms_iou
    own = {"soft": {"sigma": r.soft_sigma}} if r.soft_sigma else {}
    own |= {"do_paint": False} if r.keep_covered else {}  # (every survivor reported: painting drops none)
    variants = [("base", dict(own)), ("no paint", dict(own, do_paint=False))]
    variants += [(f"nms {x:g}", {"nms_iou": x}) for x in (0.2, 0.3, 0.4, 0.5) if abs(x - n) > 1e-9]
    variants += [("mirror: score and box", {"mirror": "both"}), ("mirror: score only", {"mirror": "score"})]
    variants += [(f"soft-NMS gaussian {g:g}", {"soft": {"sigma": g}}) for g in (0.3, 0.5, 1.0)]
    variants += [(f"soft-NMS gaussian {g:g}, no paint", {"soft": {"sigma": g}, "do_paint": False})
                 for g in (0.3, 0.5, 1.0)]
    variants += [("soft-NMS linear 0.3", {"soft": {"linear": True}})]
    variants += [(f"contain {c:g}", {"contain": c}) for c in (0.7, 0.9)]
    variants += [(f"vote {v:g}", {"vote": v}) for v in (0.5, 0.6, 0.7, 0.8)]
    print(f"{args.dataset}: {sum(len(x['gt']) for x in recs)} labelled poles in {len(recs)} images, model "
          f"{args.model} (ranker NMS IoU {n:g}, soft-NMS sigma {r.soft_sigma:g}, keep_covered {r.keep_covered})")
    for name, kw in variants:
        a, f1, thr, k = score(recs, det.min_area, kw.pop("nms_iou", n), **kw)
        print(f"{name:28s} AP50 {a:.3f}  best F1 {f1:.3f} at {thr:.2f}  reported boxes {k}", flush=True)


if __name__ == "__main__":
    main()
