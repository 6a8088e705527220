"""Fit a ranker's box re-scoring (:mod:`polenet.runtime.rescore`) from an evaluation report.

The re-scoring reads each reported box's score and its relations to the higher-scored boxes of its photo
(:func:`polenet.runtime.rescore.context_features`), so it is fitted from what ``polenet evaluate`` records
(every reported box's score and box, and whether it matched a labelled pole at IoU 0.5) on photos that the
model's rankers never saw: the held-out fifth of the rankers' own fit (``fit_ranker``'s ``is_held``), linked
into a folder by ``--held-links``. Several small MLPs (``--members``, seeds ``seed`` .. ``seed + members - 1``)
are fitted by full-batch Adam on the boxes' match labels (binary cross-entropy); the new decision threshold is
the one of best F1 on the fitting report. The output is a copy of MODEL with the re-scoring and that threshold in
its ``ranker`` metadata, written atomically; the graph is unchanged.

    python -m polenet.train.fit_rescorer --held-links ../shared/data/poles-real/train --out runs/held
    polenet evaluate runs/held --model photos --out-dir runs/ev-held
    python -m polenet.train.fit_rescorer photos --report runs/ev-held/report.json --out photos-rescored.onnx
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path

import numpy as np

from polenet.errors import InputError


def held_links(dataset: str, out: str) -> int:
    """Link the held-out fifth of ``dataset``'s photos (with their labels) into ``out/images``,
    ``out/labels``; returns how many."""
    from polenet.data.dataset import load_dataset
    from polenet.train.fit_ranker import is_held, photo_group

    ds = load_dataset(dataset)
    root = Path(out)
    if root.exists() and any(root.iterdir()):
        raise InputError(out, "exists and is not empty")
    (root / "images").mkdir(parents=True, exist_ok=True)
    (root / "labels").mkdir(parents=True, exist_ok=True)
    n = 0
    for item in ds:
        if not is_held(photo_group(item.path, ds.root)):
            continue
        photo = Path(item.path).resolve()
        label = photo.parent.parent / "labels" / (photo.stem + ".txt")
        os.symlink(photo, root / "images" / photo.name)
        if label.exists():
            os.symlink(label, root / "labels" / label.name)
        n += 1
    return n


def report_rows(path: str, model_name: str | None, sha256: str) -> tuple[list[tuple], int]:
    """Per photo of the report with reported boxes: (features, match labels, scores, boxes, labelled boxes);
    and the report's labelled poles (of every photo)."""
    import cv2

    from polenet.runtime.rescore import context_features

    try:
        doc = json.load(open(path))
        models = {m["model"]: m for m in doc["models"]}
        images = doc["images"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(path, f"not a readable polenet evaluate report ({exc})") from None
    name = model_name or next(iter(images), None)
    if name not in images or name not in models:
        raise InputError(path, f"has no model {name!r} (it has {sorted(images)})")
    if models[name].get("model_info", {}).get("sha256") != sha256:
        raise InputError(path, f"model {name!r} of this report is not the file given (sha256 differs): "
                               "evaluate the file the re-scoring is fitted for")
    rows, n_gt = [], 0
    for im in images[name]:
        try:
            if im.get("error"):
                continue
            gt = np.asarray(im["gt_boxes"], np.float64).reshape(-1, 4)
            n_gt += len(gt)
            scores = np.asarray(im["pred_scores"], np.float64).reshape(-1)
            if not scores.size:
                continue
            boxes = np.asarray(im["pred_boxes"], np.float64).reshape(-1, 4)
            tp = np.asarray(im["pred_is_tp"], np.float64).reshape(-1)
            if not len(boxes) == len(tp) == scores.size:
                raise ValueError("its scores, boxes and matches differ in number")
            photo = im["path"]
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise InputError(path, f"an image record is not a polenet evaluate one ({exc})") from None
        shape = cv2.imread(photo, cv2.IMREAD_UNCHANGED)
        if shape is None:
            raise InputError(photo, "cannot be read (the report's photo: its size is needed)")
        h, w = shape.shape[:2]
        rows.append((context_features(scores, boxes, (w, h)), tp, scores, boxes, gt))
    if not rows:
        raise InputError(path, "has no reported boxes to fit on")
    return rows, n_gt


def fit_members(x: np.ndarray, y: np.ndarray, hidden: int, weight_decay: float, epochs: int, members: int,
                seed: int):
    """The :class:`~polenet.runtime.rescore.Rescorer` of ``members`` MLPs fitted on ``x`` / ``y``."""
    import torch

    from polenet.runtime.rescore import FEATURES, Rescorer

    mean, std = x.mean(0), x.std(0)
    std = np.where(std > 1e-9, std, 1.0)
    xt = torch.tensor((x - mean) / std, dtype=torch.float64)
    yt = torch.tensor(y, dtype=torch.float64)
    out = []
    for k in range(members):
        torch.manual_seed(seed + k)
        net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], hidden), torch.nn.Tanh(),
                                  torch.nn.Linear(hidden, 1)).double()
        opt = torch.optim.Adam(net.parameters(), lr=0.01, weight_decay=weight_decay)
        for _ in range(epochs):
            opt.zero_grad()
            loss = torch.nn.functional.binary_cross_entropy_with_logits(net(xt)[:, 0], yt)
            loss.backward()
            opt.step()
        l1, l2 = net[0], net[2]
        out.append((l1.weight.detach().numpy().T.copy(), l1.bias.detach().numpy().copy(),
                    l2.weight.detach().numpy()[0].copy(), float(l2.bias.detach().numpy()[0])))
    return Rescorer(FEATURES, mean, std, tuple(out))


def scored(rows: list[tuple], scores: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The pooled ``scores`` and each box's match (the evaluation's greedy one-to-one matching at IoU 0.5 by
    those scores)."""
    from polenet.evaluate.matching import match_detections

    tp = [match_detections(s, r[3], r[4]).pred_to_gt >= 0 for r, s in zip(rows, scores)]
    return np.concatenate(scores), np.concatenate(tp)


def best_threshold(s: np.ndarray, t: np.ndarray, n_gt: int) -> tuple[float, float]:
    """(threshold, F1) of best F1 over the pooled boxes' scores ``s`` and matches ``t`` (a box's match does
    not depend on lower-scored ones, so one matching gives every threshold's counts)."""
    order = np.argsort(-s, kind="stable")
    ctp = np.cumsum(t[order])
    n = np.arange(1, len(s) + 1)
    f1 = 2 * ctp / (n + n_gt)
    k = int(np.argmax(f1))
    below = s[order[k + 1]] if k + 1 < len(s) else 0.0
    return float(np.clip((s[order[k]] + below) / 2, 1e-3, 1 - 1e-3)), float(f1[k])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", nargs="?", help="shipped name or ONNX file with a ranker (and no re-scoring yet)")
    ap.add_argument("--report", action="append", default=[],
                    help="report.json of `polenet evaluate` of MODEL on photos its rankers never saw (repeatable)")
    ap.add_argument("--report-model", help="the report's model name (default: its first)")
    ap.add_argument("--held-links", metavar="DATASET",
                    help="instead: link DATASET's held-out fifth (fit_ranker's) into the folder --out")
    ap.add_argument("--hidden", type=int, default=16)
    ap.add_argument("--weight-decay", type=float, default=1e-3)
    ap.add_argument("--epochs", type=int, default=600)
    ap.add_argument("--members", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True, help="the ONNX file to write (or, with --held-links, the folder)")
    args = ap.parse_args(argv)
    try:
        if args.held_links:
            n = held_links(args.held_links, args.out)
            print(json.dumps({"folder": args.out, "photos": n}))
            return 0
        if not args.model or not args.report:
            ap.error("give MODEL and --report (or --held-links DATASET)")
        if not (1 <= args.hidden <= 256 and 1 <= args.members <= 32 and 1 <= args.epochs <= 100000):
            ap.error("--hidden must be 1-256, --members 1-32, --epochs 1-100000")
        from polenet.evaluate.metrics import average_precision_coco
        from polenet.export.metadata import rewrite_metadata
        from polenet.runtime.model import OnnxModel
        from polenet.runtime.ranker import Ranker

        src = OnnxModel.load(args.model)
        if "ranker" not in src.metadata:
            raise InputError(src.path, "has no ranker to re-score")
        ranker = Ranker.from_metadata(src.metadata["ranker"])
        if ranker.rescore is not None:
            raise InputError(src.path, "already has a re-scoring: fit on the file without it")
        rows, n_gt = [], 0
        for r in args.report:
            more, n = report_rows(r, args.report_model, src.sha256)
            rows, n_gt = rows + more, n_gt + n
        x = np.concatenate([r[0] for r in rows])
        y = np.concatenate([r[1] for r in rows])
        if y.min() == y.max():
            raise InputError(args.report[0], "its boxes are all matched or all unmatched: nothing to fit")
        rescore = fit_members(x, y, args.hidden, args.weight_decay, args.epochs, args.members, args.seed)
        before = average_precision_coco(*scored(rows, [r[2] for r in rows]), n_gt)
        s, t = scored(rows, [rescore.probabilities(r[0]) for r in rows])
        thr, f1 = best_threshold(s, t, n_gt)
        after = average_precision_coco(s, t, n_gt)
        fitted = dataclasses.replace(ranker, rescore=rescore, threshold=thr)
        rewrite_metadata(src.path, args.out, {"ranker": fitted.to_json()})
    except InputError as exc:
        print(f"polenet fit_rescorer: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({"model": str(args.out), "boxes": int(len(y)), "matched": int(y.sum()), "labelled": n_gt,
                      "ap50_before_in_sample": round(before, 4), "ap50_after_in_sample": round(after, 4),
                      "threshold": round(thr, 4), "f1_in_sample": round(f1, 4)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
