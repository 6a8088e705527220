"""Fit a model's stereo score (:mod:`polenet.runtime.fusion`) on labelled stereo pairs.

The detector is run on every pair with a collecting fusion (every left segment scoring at least
``--floor`` measured, its features kept); each candidate is labelled pole / not pole by box IoU >= 0.5
with a labelled pole (greedily by segment score, one candidate per pole: a second box on a pole is a
false positive, as the evaluation counts it); an L2-regularised logistic regression (Newton's method)
is fitted on them. The fused probability's best-F1 threshold on the fitting pairs (recall over all
labelled poles, those without any candidate included) is mapped onto the model's own decision
threshold by the intercept, so the model keeps one threshold for photos and pairs alike. The output is
a copy of the ONNX file with metadata ``stereo_fusion`` (and ``stereo_fusion_fit``: data, counts,
F1), written atomically; the graph is unchanged.

    python -m polenet.train.fit_fusion stereo --data datasets/synth-val --data datasets/close-val-8200 \\
        --out stereo-fused.onnx [--features all]

``--features`` picks the features fitted (default: the five of the shipped files' score; ``all`` adds the
depth step's three, :mod:`polenet.runtime.depth_step`, measured then for every candidate).
"""
from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np

from polenet.errors import InputError
from polenet.runtime.fusion import BASE_FEATURES, FEATURES, StereoFusion, _logit

log = logging.getLogger(__name__)


def collect(model: str, datasets: list[str], floor: float, features: tuple[str, ...] = FEATURES
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Candidates of every labelled stereo pair: features ``(N, len(FEATURES))`` (the depth step measured
    only when ``features`` names it), labels ``(N,)``, segment scores ``(N,)``, and the number of labelled
    poles."""
    from polenet import Detector
    from polenet.evaluate.matching import box_iou
    from polenet.evaluate.run import dataset_spec, labelled_pairs
    from polenet.spec import load_spec

    # one model load for every pair (the rig goes with each detect call); the collecting fusion measures
    # every candidate down to the floor and keeps its features
    det = Detector.load(model, fusion=StereoFusion(tuple([0.0] * len(features)), 0.0, floor, tuple(features)))
    feats, labels, scores, n_gt = [], [], [], 0
    for path in datasets:
        det.spec = dataset_spec(path) or load_spec(None)  # each set's own pole spec, as polenet evaluate takes it
        for item, rig, left, right, gt in labelled_pairs(path, model):
            n_gt += len(gt)
            res = det.detect(left, right, rig=rig, keep_all=True, left_path=item.path, right_path=item.right_path)
            cands = [c for c in res.candidates or [] if c.features is not None]
            cands.sort(key=lambda c: -float(np.asarray(c.features)[0]))
            free = list(range(len(gt)))
            for c in cands:
                best = max(free, key=lambda g: box_iou(c.bbox, gt[g]), default=None)
                hit = best is not None and box_iou(c.bbox, gt[best]) >= 0.5
                if hit:
                    free.remove(best)
                feats.append(np.asarray(c.features, np.float64))
                labels.append(float(hit))
                scores.append(1.0 / (1.0 + np.exp(-float(np.asarray(c.features)[0]))))
        log.info("%s: %d candidates so far, %d labelled poles", path, len(labels), n_gt)
    if not labels:
        raise InputError(datasets[0], "no stereo candidates to fit on (no labelled pairs with calib.yaml?)")
    return np.array(feats).reshape(-1, len(FEATURES)), np.array(labels), np.array(scores), n_gt


def fit_logistic(x: np.ndarray, y: np.ndarray, l2: float = 1.0, iters: int = 50) -> tuple[np.ndarray, float]:
    """L2-regularised logistic regression (the intercept not penalised), Newton's method."""
    n, d = x.shape
    a = np.hstack([x, np.ones((n, 1))])
    w = np.zeros(d + 1)
    reg = np.full(d + 1, float(l2))
    reg[-1] = 0.0
    for _ in range(iters):
        p = 1.0 / (1.0 + np.exp(-np.clip(a @ w, -60, 60)))
        g = a.T @ (p - y) + reg * w
        h = (a * (p * (1 - p))[:, None]).T @ a + np.diag(reg) + 1e-9 * np.eye(d + 1)
        step = np.linalg.solve(h, g)
        w -= step
        if np.abs(step).max() < 1e-10:
            break
    return w[:-1], float(w[-1])


def best_f1(prob: np.ndarray, y: np.ndarray, n_gt: int) -> tuple[float, float]:
    """The threshold of the best F1 over the candidates (recall over ``n_gt`` poles), and that F1."""
    best = (0.5, -1.0)
    for t in np.unique(np.round(prob, 4)):
        keep = prob >= t
        tp, fp = float((y[keep] > 0).sum()), float((y[keep] == 0).sum())
        f1 = 2 * tp / max(tp + fp + n_gt, 1e-9)
        if f1 > best[1]:
            best = (float(t), f1)
    return best


def write_model(src: Path, out: Path, fusion: StereoFusion, fit: dict) -> None:
    from polenet.export.metadata import rewrite_metadata

    rewrite_metadata(src, out, {"stereo_fusion": fusion.to_json(), "stereo_fusion_fit": json.dumps(fit)})


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", help="shipped name or ONNX file")
    ap.add_argument("--data", action="append", required=True, help="labelled stereo data set (repeatable)")
    ap.add_argument("--out", required=True, help="the ONNX file to write (a copy with the stereo score)")
    ap.add_argument("--floor", type=float, default=0.3, help="left segments under this are not candidates")
    ap.add_argument("--l2", type=float, default=1.0, help="L2 weight of the logistic regression")
    ap.add_argument("--features", default=",".join(BASE_FEATURES),
                    help=f"comma-separated features to fit, or 'all' (default: {','.join(BASE_FEATURES)}, the "
                         f"shipped files' score; all: {','.join(FEATURES)})")
    args = ap.parse_args(argv)
    if not 0.0 <= args.floor < 1.0:
        ap.error(f"--floor must be in [0, 1), got {args.floor}")
    if not args.l2 >= 0.0:
        ap.error(f"--l2 must be >= 0, got {args.l2}")
    names = FEATURES if args.features.strip() == "all" else tuple(n.strip() for n in args.features.split(",") if n.strip())
    try:  # the fusion's own check of its feature names
        StereoFusion((0.0,) * len(names), 0.0, args.floor, names)
    except ValueError:
        ap.error(f"--features must be distinct names of {','.join(FEATURES)}, got {args.features!r}")
    cols = [FEATURES.index(n) for n in names]
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from polenet.runtime.model import OnnxModel

    try:
        src = OnnxModel.load(args.model)
        x, y, seg, n_gt = collect(args.model, args.data, args.floor, names)
        x = np.ascontiguousarray(x[:, cols])
        w, b = fit_logistic(x, y, args.l2)
        prob = 1.0 / (1.0 + np.exp(-np.clip(x @ w + b, -60, 60)))
        t_star, f1 = best_f1(prob, y, n_gt)
        from polenet import Detector
        thr = Detector(src, fusion=None).threshold  # the model's, or its proposal ranker's where it has one
        b += _logit(thr) - _logit(t_star)  # the fitted best-F1 threshold falls on the model's own
        keep = seg >= thr
        tp0, fp0 = float(y[keep].sum()), float((y[keep] == 0).sum())
        f1_0 = 2 * tp0 / max(tp0 + fp0 + n_gt, 1e-9)
        fusion = StereoFusion(tuple(float(v) for v in w), float(b), float(args.floor), names)
        fit = {"data": args.data, "candidates": int(len(y)), "positives": int(y.sum()), "poles": n_gt,
               "l2": args.l2, "f1_segment_score": round(f1_0, 4), "f1_stereo_score": round(f1, 4),
               "source_sha256": src.sha256}
        write_model(Path(src.path), Path(args.out), fusion, fit)
    except InputError as exc:
        print(f"polenet fit_fusion: {exc}")
        return 2
    print(json.dumps({"features": list(names), "weights": [round(v, 4) for v in w], "bias": round(b, 4), **fit}))
    print(f"wrote {args.out}: F1 on the fitting pairs {f1_0:.3f} (segment score at {thr:.2f}) -> {f1:.3f} (stereo score)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
