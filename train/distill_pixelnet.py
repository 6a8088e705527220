"""Distil a trained PixelNet's logits into a narrower one (the student, pruned from it).

The PixelNet's 3x3 convolutions are most of the robot's graph time (docs/perception.md, "Speed"); their
cost grows with the square of the hidden width. Pruning alone (:mod:`polenet.train.prune_pixelnet`) then
the joint fine-tune lost AP50 on the test sets (docs/training.md, session 6); this fits the pruned
student to the wide teacher first (Hinton et al. 2015, on logits), so that the fine-tune starts from a
network that already gives the teacher's masks:

- Adam (one-cycle schedule) on the student's PixelNet alone; everything else in the student (colour
  bounds, edges, segments, feature normaliser, MLP, decision threshold) stays as pruning left it (the
  teacher's).
- Loss: the mean squared difference of student and teacher logits relative to the PixelNet threshold,
  both clamped to ``±clamp`` (how far past the threshold a saturated pixel lies does not matter),
  weighted ``1 + near_weight`` where the teacher is within 1 of its threshold (where the hard mask is
  decided); plus, optionally, ``label_weight`` x the training's pixel loss on the labelled pole masks.
- Images: the student checkpoint's training data as it trains (its ``max_side``, 320 px crops, its
  exposure rule), the split by source of ``polenet train`` (held-out tenth for the report).

The output is the student checkpoint with its PixelNet replaced (``polenet.distilled``: a list, one
record per run), for ``polenet train --model.init_weights`` with a config of the student's width
(configs/stereo-lite.yaml); written atomically::

    python -m polenet.train.prune_pixelnet TEACHER.ckpt --data D1:D2 --channels 8 --out pruned.ckpt
    python -m polenet.train.distill_pixelnet pruned.ckpt --teacher TEACHER.ckpt --data D1:D2 --steps 1500 \
        --out distilled.ckpt

It prints the hard masks' agreement with the teacher (pixel IoU of ``logit > threshold`` on the held-out
images) before and after.
"""
from __future__ import annotations

import argparse
import json
import logging
import time

from polenet.errors import InputError

log = logging.getLogger(__name__)

__all__ = ["distil", "main"]


def _agreement(teacher, student, batches) -> float:
    """Pixel IoU of the two hard PixelNet masks (``logit > threshold``) over the valid pixels."""
    import torch

    inter = union = 0
    with torch.no_grad():
        for b in batches:
            v = b["valid"] > 0
            a = (teacher.pixelnet(b["image"]) > teacher.pixelnet.threshold)[v]
            s = (student.pixelnet(b["image"]) > student.pixelnet.threshold)[v]
            inter += int((a & s).sum())
            union += int((a | s).sum())
    return inter / max(union, 1)


def distil(teacher, student, train_batches, steps: int, lr: float = 0.003, clamp: float = 6.0,
           near_weight: float = 4.0, label_weight: float = 0.0, balance: float = 0.35, dice: float = 1.0,
           log_every: int = 100) -> list[float]:
    """Fit ``student.pixelnet`` to ``teacher.pixelnet``'s logits; returns the loss every ``log_every`` steps."""
    import torch

    from polenet.train.module import pixel_loss

    teacher.eval()
    student.train()
    params = list(student.pixelnet.parameters())
    opt = torch.optim.Adam(params, lr=lr)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.1)
    thr = float(teacher.pixelnet.threshold)
    losses, step, t0 = [], 0, time.time()
    while step < steps:
        for b in train_batches():
            img, valid = b["image"], b["valid"]
            with torch.no_grad():
                target = (teacher.pixelnet(img) - thr).clamp(-clamp, clamp)
            out = student.pixelnet(img)
            diff = (out - thr).clamp(-clamp, clamp) - target
            weight = valid * (1.0 + near_weight * (target.abs() < 1.0).to(out.dtype))
            loss = (weight * diff ** 2).sum() / weight.sum().clamp_min(1.0)
            if label_weight:
                loss = loss + label_weight * pixel_loss(out - thr, b["pole_mask"], valid, balance, dice, logits=True)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            step += 1
            if step % log_every == 0:
                losses.append(loss.item())
                log.info("step %d loss %.4f (%.0f s)", step, losses[-1], time.time() - t0)
            if step >= steps:
                break
    student.eval()
    return losses


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m polenet.train.distill_pixelnet", description=__doc__.splitlines()[0])
    ap.add_argument("student", help="the narrower network's checkpoint (python -m polenet.train.prune_pixelnet)")
    ap.add_argument("--teacher", required=True, help="the wide network's checkpoint (.ckpt)")
    ap.add_argument("--data", required=True, help="training dataset(s), ':'-separated (the teacher's)")
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--lr", type=float, default=0.003)
    ap.add_argument("--label-weight", type=float, default=0.0, help="weight of the labelled pixel loss")
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--crop-width", type=int, default=320)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True, help="the distilled checkpoint to write (.ckpt)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    import copy

    import torch

    from polenet.atomic import atomic_path
    from polenet.export.checkpoint import load_perception
    from polenet.train.datamodule import PoleDataModule

    torch.manual_seed(args.seed)
    try:
        if args.steps < 1:
            raise InputError(None, f"--steps must be >= 1, got {args.steps}")
        teacher, _ = load_perception(args.teacher)
        student, meta = load_perception(args.student)
        for path, net in ((args.teacher, teacher), (args.student, student)):
            if net.pixelnet is None:
                raise InputError(path, "the model has no PixelNet")
        if (student.pixelnet.dilations, student.pixelnet.stride) != (teacher.pixelnet.dilations,
                                                                     teacher.pixelnet.stride):
            raise InputError(args.student, "student and teacher PixelNets differ in dilations or stride")
        dm = PoleDataModule(data=args.data, max_side=meta.get("max_side"), crop_width=args.crop_width,
                            batch_size=args.batch_size, val_fraction=0.1, seed=args.seed,
                            exposure=meta.get("exposure"))
        dm.setup("fit")
        ckpt = torch.load(args.student, map_location="cpu", weights_only=True)
    except InputError as exc:
        print(f"polenet: error: {exc}", flush=True)
        return 2
    held_out = list(dm.val_dataloader())
    before = _agreement(teacher, student, held_out)
    t0 = time.time()
    losses = distil(teacher, student, dm.train_dataloader, args.steps, lr=args.lr, label_weight=args.label_weight)
    after = _agreement(teacher, student, held_out)
    new = copy.deepcopy(ckpt)
    state = dict(new["state_dict"])
    for k, v in student.pixelnet.state_dict().items():
        state[f"net.pixelnet.{k}"] = v.detach().clone().contiguous()
    new["state_dict"] = state
    # a student distilled before (a second, longer run from the first's result) keeps the earlier runs' records
    earlier = new.get("polenet", {}).get("distilled") or []
    runs = (earlier if isinstance(earlier, list) else [earlier]) + [{
        "teacher": str(args.teacher), "steps": args.steps, "lr": args.lr, "label_weight": args.label_weight,
        "mask_iou_with_teacher": [round(before, 4), round(after, 4)]}]
    new["polenet"] = {**new.get("polenet", {}), "distilled": runs}
    with atomic_path(args.out, suffix=".ckpt") as tmp:
        torch.save(new, tmp)
    print(json.dumps({"checkpoint": str(args.out), "steps": args.steps,
                      "mask_iou_with_teacher": {"before": round(before, 4), "after": round(after, 4)},
                      "last_loss": losses[-1] if losses else None, "seconds": round(time.time() - t0, 1)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
