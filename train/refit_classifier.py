"""Second stage: refit the MLP on the segments of a frozen, trained front end (the seeds' own training step).

The joint fit moves the front end (colour bounds, edge thresholds, PixelNet) and the MLP together,
few steps per epoch on 2 CPU cores. Once the front end is fixed, the segment features no longer change,
so they can be computed once (the hard segments of every training image, both views, whole images as
the runtime sees them) and the MLP refit on them in seconds for thousands of steps; the decision
threshold is then chosen on the validation split (by source) for the best segment F1.

With a per-pixel front end (PixelNet), its hard threshold is chosen first, on the validation split:
the logit threshold (of a grid) under which the most labelled poles come out as one segment of their
own (a segment whose box has IoU >= 0.5 with the pole's box). Class-balanced training leaves the
logits biased towards "pole", so 0 lets the pole leak into same-coloured walls beside it.

    python -m polenet.train.refit_classifier RUN/checkpoints/last.ckpt --data DATASET --out refit.ckpt

The output is a checkpoint in the training format (``state_dict`` with ``net.``, ``polenet``), so
``polenet export`` takes it unchanged. Written atomically.
"""
from __future__ import annotations

import argparse
import logging

import torch
import torch.nn.functional as F

from polenet.atomic import atomic_path
from polenet.errors import InputError

log = logging.getLogger(__name__)


@torch.no_grad()
def _segments(net, loader, rule: str = "majority") -> tuple[torch.Tensor, torch.Tensor]:
    from polenet.train.module import segment_targets

    feats, targets = [], []
    for batch in loader:
        image, valid = batch["image"], batch["valid"]
        out = net.pixel_forward(image, hard=True)
        hard = out["segment_mask"] * valid
        labels, k = net.label_segments(hard)
        f, ok = net.segment_features(hard, labels, k, out.get("pole_prob"))
        feats.append(f[ok])
        targets.append(segment_targets(labels, k, batch["instances"], rule)[ok])
    return torch.cat(feats), torch.cat(targets)


PIXEL_THRESHOLDS = tuple(x / 4 for x in range(-4, 17))  # logits -1 .. 4


def _boxes(labels, ids) -> list[tuple[float, float, float, float]]:
    """Boxes ``(x0, y0, x1, y1)`` (exclusive) of the label values ``ids`` present in an ``(H, W)`` array."""
    from polenet.data.coco import mask_bbox

    return [b for i in ids if (b := mask_bbox(labels == i)) is not None]


@torch.no_grad()
def pixel_threshold_recall(net, loader, thresholds=PIXEL_THRESHOLDS) -> dict[float, tuple[int, int]]:
    """For each PixelNet logit threshold: (poles with a segment of box IoU >= 0.5, poles) over ``loader``."""
    import numpy as np

    from polenet.evaluate.matching import box_iou_matrix
    from polenet.perception.hsv import hsv_planes

    hits = {float(t): 0 for t in thresholds}
    total = 0
    for batch in loader:
        image, valid = batch["image"], batch["valid"]
        # the hard segment mask without its PixelNet factor (PolePerception.pixel_forward, hard path):
        # colour box AND NOT edges; the PixelNet's logits once, thresholded below at each grid value
        hsv = hsv_planes(image)
        keep = net.colour(hsv, hard=True) * (1.0 - net.edges(hsv[2], hard=True)) * valid
        logit = net.pixelnet(image)
        for b in range(image.shape[0]):
            inst = batch["instances"][b, 0].numpy()
            gts = _boxes(inst, np.unique(inst[inst > 0]))
            total += len(gts)
            if not gts:
                continue
            for t in hits:
                labels, k = net.label_segments(keep[b:b + 1] * (logit[b:b + 1] > t).to(keep.dtype))
                iou = box_iou_matrix(np.asarray(gts), np.asarray(_boxes(labels[0].numpy(), range(1, k + 1))))
                hits[t] += int((iou.max(1, initial=0.0) >= 0.5).sum())
    return {t: (h, total) for t, h in hits.items()}


def choose_pixel_threshold(recall: dict[float, tuple[int, int]]) -> float:
    """The threshold of most recalled poles, on the counts smoothed over 3 neighbouring grid values
    (a validation split holds tens of poles: one pole more or less is noise); ties: the lowest."""
    ts = sorted(recall)
    if not ts:
        return 0.0
    h = [recall[t][0] for t in ts]
    smooth = [sum(h[max(0, i - 1):i + 2]) / len(h[max(0, i - 1):i + 2]) for i in range(len(h))]
    best = max(smooth)
    return ts[next(i for i, v in enumerate(smooth) if v == best)]


def refit_classifier(checkpoint: str, data: str, out: str, steps: int = 3000, lr: float = 0.01,
                     pos_weight: float = 2.0, val_fraction: float = 0.2, seed: int = 0,
                     calibrate_pixels: bool = True, pixel_score: bool | None = None,
                     segment_target: str = "majority", fold: str | None = None,
                     pixel_threshold: float | None = None) -> dict:
    """Refit the MLP of ``checkpoint`` on ``data`` (less ``fold``, ``"k/K"``, as the data module's); write
    ``out``. ``pixel_threshold``: the PixelNet threshold to use, instead of choosing it on validation
    (an out-of-fold network given the full network's, so that its segments are cut alike). Returns the
    figures (counts, F1)."""
    from polenet.train.datamodule import PoleDataModule
    from polenet.train.module import best_f1_threshold

    try:
        ckpt = torch.load(checkpoint, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, ValueError) as exc:
        raise InputError(checkpoint, f"not a readable checkpoint ({str(exc).splitlines()[0][:200]})") from None
    from polenet.export.checkpoint import load_perception

    net, _ = load_perception(checkpoint)
    max_side = ckpt.get("polenet", {}).get("max_side")
    torch.manual_seed(seed)
    if pixel_score is not None and pixel_score != net.pixel_score:
        if pixel_score and net.pixelnet is None:
            raise InputError(checkpoint, "the pixel_score feature needs a model with a PixelNet front end")
        from polenet.perception.model import PolePerception

        cfg = net.config()
        cfg["classifier"]["pixel_score"] = bool(pixel_score)
        new = PolePerception.from_config(cfg)  # a fresh MLP of the new width; the front end carried over
        state = {k: v for k, v in net.state_dict().items() if not k.startswith("classifier.")}
        new.load_state_dict(state, strict=False)
        net = new.eval()
    dm = PoleDataModule(data=data, max_side=max_side, crop_width=None, batch_size=4, val_fraction=val_fraction,
                        seed=seed, exposure=ckpt.get("polenet", {}).get("exposure"), fold=fold)
    dm.setup()
    pixel = {}
    if pixel_threshold is not None:
        if net.pixelnet is None:
            raise InputError(checkpoint, "--pixel-threshold needs a model with a PixelNet front end")
        pixel = {"pixel_threshold": float(pixel_threshold), "pixel_threshold_before": net.pixelnet.threshold}
        net.pixelnet.threshold = float(pixel_threshold)
    elif calibrate_pixels and net.pixelnet is not None:
        recall = pixel_threshold_recall(net, dm.val_dataloader())
        before = net.pixelnet.threshold
        if max((h for h, _ in recall.values()), default=0) > 0:
            net.pixelnet.threshold = choose_pixel_threshold(recall)
        else:  # no validation pole comes out whole at any threshold: no evidence to move it
            log.warning("no validation pole is one segment at any PixelNet threshold: keeping %.2f", before)
        pixel = {"pixel_threshold": net.pixelnet.threshold, "pixel_threshold_before": before,
                 "val_poles_one_segment": {str(t): h for t, (h, _) in recall.items()},
                 "val_pole_instances": next(iter(recall.values()))[1] if recall else 0}
        log.info("PixelNet threshold %.2f -> %.2f (validation poles as one segment: %s of %d)", before,
                 net.pixelnet.threshold, recall.get(net.pixelnet.threshold, (0, 0))[0], pixel["val_pole_instances"])
    xs, ys = _segments(net, dm.train_dataloader(), segment_target)
    xv, yv = _segments(net, dm.val_dataloader(), segment_target)
    log.info("segments: %d train (%d poles), %d val (%d poles)", len(ys), int(ys.sum()), len(yv), int(yv.sum()))
    if not len(ys) or not ys.any():
        raise InputError(data, "the front end gives no pole segment on the training images: nothing to fit")
    clf = net.classifier
    clf.fit_normaliser(xs)
    for p in clf.parameters():
        p.requires_grad_(True)
    opt = torch.optim.Adam(clf.parameters(), lr=lr)
    w = torch.where(ys > 0.5, pos_weight, 1.0)
    for step in range(steps):
        loss = F.binary_cross_entropy_with_logits(clf.logits(xs), ys, weight=w)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        pv = clf(xv) if len(xv) else torch.zeros(0)
    best = best_f1_threshold(pv, yv > 0.5)
    net.decision_threshold.fill_(best[0])
    ckpt["state_dict"] = {f"net.{k}": v for k, v in net.state_dict().items()}
    extra = dict(ckpt.get("polenet", {}))
    extra.update(net_config=net.config(), threshold=float(best[0]),
                 refit={"steps": steps, "pixel_score": net.pixel_score, "segment_target": segment_target, "train_segments": len(ys), "val_segments": len(yv), "val_f1": best[1],
                        **{k: v for k, v in pixel.items() if k != "val_poles_one_segment"}})
    ckpt["polenet"] = extra
    with atomic_path(out, suffix=".ckpt") as tmp:
        torch.save(ckpt, tmp)
    figures = {"train_loss": float(loss.detach()), "threshold": best[0], "val_segment_f1": best[1],
               "train_segments": len(ys), "train_poles": int(ys.sum()), "val_segments": len(yv),
               "val_poles": int(yv.sum()), **pixel}
    log.info("refit: %s", figures)
    return figures


def calibrate_threshold(checkpoint: str, data: str, out: str, rule: str = "box", val_fraction: float = 0.2,
                        seed: int = 0, fold: str | None = None) -> dict:
    """Only the decision threshold of ``checkpoint``: the one of best segment F1 on the validation split
    (by source, as training splits it), the segments' targets by ``rule`` (:func:`polenet.train.module.segment_targets`);
    nothing else changes. Writes ``out`` (training format, atomic). Returns the figures.

    ``box`` scores what ``polenet evaluate`` scores: a fragment or a second segment on a pole is a false
    positive, so the threshold is not pulled down by fragments, as the training's ``majority`` rule pulls
    it (the session-3 stereo model: 0.53 by ``majority``, 0.87 by ``box``; synth-test F1 0.554 -> 0.738).
    """
    from polenet.export.checkpoint import load_perception
    from polenet.train.datamodule import PoleDataModule
    from polenet.train.module import best_f1_threshold

    try:
        ckpt = torch.load(checkpoint, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, ValueError) as exc:
        raise InputError(checkpoint, f"not a readable checkpoint ({str(exc).splitlines()[0][:200]})") from None
    net, _ = load_perception(checkpoint)
    net.eval()
    dm = PoleDataModule(data=data, max_side=ckpt.get("polenet", {}).get("max_side"), crop_width=None, batch_size=4,
                        val_fraction=val_fraction, seed=seed, exposure=ckpt.get("polenet", {}).get("exposure"),
                        fold=fold)
    dm.setup()
    xv, yv = _segments(net, dm.val_dataloader(), rule)
    if not len(yv) or not yv.any():
        raise InputError(data, "no validation segment is a pole: no threshold to choose")
    with torch.no_grad():
        pv = net.classifier(xv)
    before = float(net.decision_threshold)
    thr, f1 = best_f1_threshold(pv, yv > 0.5)
    net.decision_threshold.fill_(thr)
    ckpt["state_dict"] = {f"net.{k}": v for k, v in net.state_dict().items()}
    extra = dict(ckpt.get("polenet", {}))
    extra.update(net_config=net.config(), threshold=float(thr),
                 calibrated={"rule": rule, "threshold_before": before, "val_segments": len(yv), "val_poles": int(yv.sum()),
                             "val_f1": f1})
    ckpt["polenet"] = extra
    with atomic_path(out, suffix=".ckpt") as tmp:
        torch.save(ckpt, tmp)
    figures = {"threshold": thr, "threshold_before": before, "val_segment_f1": f1, "val_segments": len(yv),
               "val_poles": int(yv.sum()), "rule": rule}
    log.info("calibrated: %s", figures)
    return figures


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m polenet.train.refit_classifier", description=__doc__.splitlines()[0])
    p.add_argument("checkpoint")
    p.add_argument("--data", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--pixel-score", action=argparse.BooleanOptionalAction, default=None,
                   help="give the MLP the mean PixelNet probability of each segment as an 11th feature "
                        "(a fresh MLP is fitted); default: as the checkpoint")
    p.add_argument("--no-pixel-threshold", action="store_true",
                   help="keep the PixelNet threshold of the checkpoint (default: choose it on validation)")
    p.add_argument("--segment-target", choices=("majority", "box"), default="majority",
                   help="which segments are poles for the MLP (polenet.train.module.segment_targets): every "
                        "segment mostly on a pole (default), or the one segment per labelled pole with box "
                        "IoU >= 0.5 (the evaluation's rule)")
    p.add_argument("--threshold-only", action="store_true",
                   help="change nothing but the decision threshold, chosen on validation by --segment-target "
                        "(calibrate_threshold; use --segment-target box for the evaluation's rule)")
    p.add_argument("--pixel-threshold", type=float, default=None, metavar="LOGIT",
                   help="use this PixelNet threshold (a logit) instead of choosing it on validation")
    p.add_argument("--fold", default=None, metavar="k/K",
                   help="leave out fold k of K of --data (by photo; as the training's data.fold)")
    args = p.parse_args(argv)
    if args.threshold_only and args.pixel_threshold is not None:
        p.error("--threshold-only changes nothing but the decision threshold: not with --pixel-threshold")
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        if args.threshold_only:
            print(calibrate_threshold(args.checkpoint, args.data, args.out, rule=args.segment_target, fold=args.fold))
            return 0
        print(refit_classifier(args.checkpoint, args.data, args.out, steps=args.steps,
                               calibrate_pixels=not args.no_pixel_threshold, pixel_score=args.pixel_score,
                               segment_target=args.segment_target, fold=args.fold,
                               pixel_threshold=args.pixel_threshold))
    except InputError as exc:
        print(f"polenet: error: {exc}")
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
