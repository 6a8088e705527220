"""Prune a trained PixelNet to fewer channels, as the start of a fine-tune (structured channel pruning).

The PixelNet's hidden 3x3 convolutions cost about ``channels^2`` each; most of the stereo graph's time is
theirs (docs/perception.md). A narrower network trained from scratch needs the whole pre-training and
joint fit again; starting it from the wide one's most useful channels needs only a fine-tune. Each hidden
layer keeps the ``channels`` outputs of highest importance: the mean ReLU activation of the channel over
the training images (whole images, as the runtime sees them) times the L1 norm of the weights that read
it in the next layer. The next layer's inputs are sliced to match; everything else (colour bounds, edge
thresholds, classifier, normaliser) is copied unchanged.

    python -m polenet.train.prune_pixelnet RUN/checkpoints/last.ckpt --data DATASET --channels 8 --out pruned.ckpt

The output is a training checkpoint (``state_dict`` with ``net.``, ``polenet``) to give to ``polenet
train --model.init_weights`` with a config whose PixelNet has ``channels`` channels. Written atomically.
"""
from __future__ import annotations

import argparse
import copy
import logging

import torch

from polenet.atomic import atomic_path
from polenet.errors import InputError

log = logging.getLogger(__name__)


@torch.no_grad()
def channel_importance(pixelnet, images: list[torch.Tensor]) -> list[torch.Tensor]:
    """Importance of each hidden channel of each 3x3 layer (list of ``(C,)``, one per hidden layer)."""
    convs = [m for m in pixelnet.body if isinstance(m, torch.nn.Conv2d)]
    relus = [m for m in pixelnet.body if isinstance(m, torch.nn.ReLU)]
    sums = [torch.zeros(c.out_channels, dtype=torch.float64) for c in convs[:-1]]

    def hook(k):
        def record(_module, _inputs, output):
            sums[k] += output.mean(dim=(0, 2, 3)).double()
        return record

    handles = [r.register_forward_hook(hook(k)) for k, r in enumerate(relus)]
    try:
        for image in images:  # the network's own forward: its features, stride and layers as it runs
            pixelnet(image)
    finally:
        for h in handles:
            h.remove()
    n = max(len(images), 1)
    return [(s / n) * nxt.weight.abs().sum(dim=(0, 2, 3)).double() for s, nxt in zip(sums, convs[1:])]


def prune_pixelnet(checkpoint: str, data: str, channels: int, out: str, images: int = 24, seed: int = 0) -> dict:
    """Write ``out``: ``checkpoint`` with its PixelNet's hidden layers cut to ``channels``. Returns the kept
    channel indices per layer and their share of each layer's importance."""
    from polenet.export.checkpoint import load_perception
    from polenet.train.datamodule import PoleDataModule

    try:
        ckpt = torch.load(checkpoint, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, ValueError) as exc:
        raise InputError(checkpoint, f"not a readable checkpoint ({str(exc).splitlines()[0][:200]})") from None
    net, _ = load_perception(checkpoint)
    if net.pixelnet is None:
        raise InputError(checkpoint, "the model has no PixelNet to prune")
    if net.pixelnet.arch != "dilated":
        raise InputError(checkpoint, f"only the dilated PixelNet can be pruned, this one is a {net.pixelnet.arch!r}")
    if not 1 <= channels <= net.pixelnet.channels:
        raise InputError(checkpoint, f"--channels must be in [1, {net.pixelnet.channels}], got {channels}")
    dm = PoleDataModule(data=data, max_side=ckpt.get("polenet", {}).get("max_side"), crop_width=None, batch_size=1,
                        val_fraction=0.2, seed=seed, exposure=ckpt.get("polenet", {}).get("exposure"))
    dm.setup()
    batches = []
    for batch in dm.train_dataloader():
        batches.append(batch["image"])
        if len(batches) >= images:
            break
    imp = channel_importance(net.pixelnet.eval(), batches)
    keep = [torch.sort(torch.argsort(v, descending=True)[:channels]).values for v in imp]
    state = dict(ckpt["state_dict"])
    convs = [i for i, m in enumerate(net.pixelnet.body) if isinstance(m, torch.nn.Conv2d)]
    for layer, idx in enumerate(convs):
        w, b = f"net.pixelnet.body.{idx}.weight", f"net.pixelnet.body.{idx}.bias"
        if layer > 0:  # inputs: the previous layer's kept channels
            state[w] = state[w][:, keep[layer - 1]]
        if layer < len(keep):  # outputs of a hidden layer
            state[w] = state[w][keep[layer]]
            state[b] = state[b][keep[layer]]
    new = copy.deepcopy(ckpt)
    new["state_dict"] = {k: v.contiguous() for k, v in state.items()}
    extra = dict(new.get("polenet", {}))
    cfg = copy.deepcopy(extra.get("net_config") or net.config())
    cfg["pixelnet"]["channels"] = int(channels)
    extra.update(net_config=cfg, pruned_from={"checkpoint": str(checkpoint), "channels": net.pixelnet.channels,
                                              "kept": [k.tolist() for k in keep]})
    new["polenet"] = extra
    for k in ("optimizer_states", "lr_schedulers", "loops", "callbacks"):
        new.pop(k, None)  # a start for a fresh fit, not a run to resume
    with atomic_path(out, suffix=".ckpt") as tmp:
        torch.save(new, tmp)
    share = [float(v[k].sum() / v.sum()) for v, k in zip(imp, keep)]
    return {"kept": [k.tolist() for k in keep], "importance_share": share}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m polenet.train.prune_pixelnet", description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--data", required=True, help="training data (importance is measured on its training split)")
    ap.add_argument("--channels", type=int, required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--images", type=int, default=24, help="training images the activations are averaged over")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        print(prune_pixelnet(args.checkpoint, args.data, args.channels, args.out, args.images))
    except InputError as exc:
        print(f"polenet: error: {exc}", flush=True)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
