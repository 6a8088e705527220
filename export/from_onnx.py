"""An exported model back into a training checkpoint, so that a shipped ONNX file can be fine-tuned.

A ``polenet export`` file keeps everything learned: the network's configuration with its learned scalars
(colour bounds, edge and line thresholds, decision threshold) in the metadata ``perception_config``, and
the tensors (PixelNet, feature normaliser, MLP, the bounds the graph still reads) as initializers named
after their modules (``perception.<name>``). This rebuilds the :class:`PolePerception` from the first,
loads the second, and **checks** the result against the file itself (onnxruntime on the file against
torch on the rebuilt network, :func:`polenet.export.parity.parity_report`: every mask pixel equal, scores
within 1e-4, on a synthetic image and, where given, real ones) before it writes anything. The checkpoint
is the layout :func:`polenet.export.checkpoint.load_perception` and ``polenet train
--model.init_weights`` read (``state_dict`` with the ``net.`` prefix, ``polenet.net_config``), written
atomically. Its optimiser state is not in the file: a fine-tune starts its optimiser afresh, as
``init_weights`` always does. A proposal ranker (``polenet.train.fit_ranker``, a branch over the network's
outputs) is not carried: the printed JSON says so under ``not_carried``; refit it on the new export.

    python -m polenet.export.from_onnx stereo --out stereo.ckpt [--check-image left.png]
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np

from polenet.errors import InputError

__all__ = ["perception_from_onnx", "unfold_batch_norms", "main"]

_PREFIX = "perception."


def unfold_batch_norms(tensors: dict, state: dict, net) -> dict:
    """The exporter folds a batch norm that follows a bias-free convolution into it: the file holds the
    scaled ``<conv>.weight`` and a ``<conv>.weight_bias``, and none of the norm's tensors. Give the norm
    (the next module of the same ``Sequential``) the identity statistics (mean 0, variance ``1 - eps``,
    scale 1) and the folded bias as its shift: the same function in eval mode, to float rounding. A
    fine-tune in train mode then normalises by batch statistics again, from these starting values."""
    out = dict(tensors)
    for name in [n for n in tensors if n.endswith(".weight_bias")]:
        conv = name[: -len(".weight_bias")]
        parent, _, idx = conv.rpartition(".")
        bn = f"{parent}.{int(idx) + 1}" if idx.isdigit() else None
        if bn is None or f"{bn}.running_var" not in state:
            continue  # not a folded norm: left for the unknown-tensor check to name
        module = net.get_submodule(bn)
        bias = np.asarray(out.pop(name), np.float32)
        out[f"{bn}.weight"] = np.ones(bias.shape, np.float32)
        out[f"{bn}.bias"] = bias
        out[f"{bn}.running_mean"] = np.zeros(bias.shape, np.float32)
        out[f"{bn}.running_var"] = np.full(bias.shape, 1.0 - module.eps, np.float32)
    return out


def perception_from_onnx(model) -> tuple["object", dict]:
    """The :class:`PolePerception` of an exported file (an :class:`~polenet.runtime.model.OnnxModel`) and its
    metadata. ``InputError`` naming the file when it holds no perception config or its tensors do not fit it."""
    import onnx
    import torch
    from onnx import numpy_helper

    from polenet.perception.model import PolePerception

    meta = model.metadata
    cfg = meta.get("perception_config")
    if not isinstance(cfg, dict):
        raise InputError(model.path, "no perception_config in its metadata (not a polenet export, or too old)")
    try:
        net = PolePerception.from_config(cfg)
    except (ValueError, TypeError, KeyError) as exc:
        raise InputError(model.path, f"perception_config is not one this polenet builds: {exc}") from None
    graph = onnx.load(os.fspath(model.path)).graph
    tensors = {i.name[len(_PREFIX):]: numpy_helper.to_array(i) for i in graph.initializer if i.name.startswith(_PREFIX)}
    state = net.state_dict()
    tensors = unfold_batch_norms(tensors, state, net)
    unknown = sorted(set(tensors) - set(state))
    if unknown:
        raise InputError(model.path, f"tensors the network does not have: {', '.join(unknown[:5])}")
    with torch.no_grad():
        for name, value in tensors.items():
            if tuple(state[name].shape) != tuple(value.shape):
                raise InputError(model.path, f"{_PREFIX}{name} is {tuple(value.shape)}, the network's is "
                                             f"{tuple(state[name].shape)}")
            state[name].copy_(torch.from_numpy(np.array(value)))
    net.load_state_dict(state)
    return net.eval(), meta


def check_parity(net, model, images: list[np.ndarray] | None = None) -> dict:
    """The rebuilt network against the file; ``InputError`` when they differ."""
    from polenet.export.parity import parity_report
    from polenet.imageio import white_level

    reports = [parity_report(net, model.path)]
    for im in images or []:
        reports.append(parity_report(net, model.path, [im], white_level(im)))
    for r in reports:
        mism = {k: v for k, v in r.items() if k not in ("pixels",) and not k.endswith("_diff") and v}
        if mism or r["scores_max_abs_diff"] > 1e-4 or r.get("pole_prob_max_abs_diff", 0.0) > 1e-4:
            raise InputError(model.path, f"the rebuilt network does not reproduce the file: {r}")
    return reports[-1]


def write_checkpoint(net, meta: dict, out: str | os.PathLike, source: str) -> None:
    import torch

    from polenet.atomic import atomic_path

    ckpt = {"hyper_parameters": meta.get("training_config") or {},
            "state_dict": {f"net.{k}": v.detach().clone() for k, v in net.state_dict().items()},
            "polenet": {"net_config": net.config(), "threshold": float(net.decision_threshold),
                        "data_hash": meta.get("data_hash", ""), "max_side": meta.get("max_side"),
                        "from_onnx": source, "exposure": meta.get("exposure")}}
    with atomic_path(Path(out)) as tmp:
        torch.save(ckpt, os.fspath(tmp))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", help="shipped name or ONNX file written by polenet export")
    ap.add_argument("--out", required=True, help="the checkpoint to write (.ckpt)")
    ap.add_argument("--check-image", action="append", default=[], help="an image to check parity on too (repeatable)")
    args = ap.parse_args(argv)
    from polenet.imageio import read_image
    from polenet.runtime.model import OnnxModel

    try:
        model = OnnxModel.load(args.model)
        images = [read_image(p) for p in args.check_image]
        net, meta = perception_from_onnx(model)
        report = check_parity(net, model, images)
        write_checkpoint(net, meta, args.out, f"{model.name} sha256 {model.sha256}")
    except InputError as exc:
        print(f"polenet from_onnx: {exc}")
        return 2
    out = {"checkpoint": str(args.out), "source": str(model.path), "parity": report}
    if "ranker" in model.metadata:  # a graph branch over the network's outputs, not part of the network
        out["not_carried"] = ["ranker (refit it on the new export: python -m polenet.train.fit_ranker)"]
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
