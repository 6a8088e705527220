"""A copy of a PixelNet model whose last feature map is also a graph output, for a context ranker.

The network's feature map before its per-pixel head (for ``pixelnet: {arch: effnet}``: the decoder's
fused 48-channel map at a quarter of the working size) already exists inside the exported graph; this
adds it as the output ``pixel_context`` (:data:`polenet.runtime.ranker.CONTEXT_OUTPUT`) and changes
nothing else: the same nodes and weights, so the file's other outputs are the same bytes.
``fit_ranker --context`` then fits a ranker that reads it (:func:`polenet.runtime.ranker.context_features`).

    python -m polenet.export.context polenet/models/photos.onnx photos-context.onnx
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path

from polenet.errors import InputError

__all__ = ["context_tensor", "expose_context"]

#: the per-pixel head's weight: its Conv's data input is the feature map
HEAD_WEIGHT = "perception.pixelnet.body.head.weight"


def context_tensor(model) -> tuple[str, int]:
    """The name of the feature map the PixelNet's head reads in ``model`` (an ``onnx.ModelProto``) and
    its channels; ``ValueError`` where the graph has no such head."""
    from onnx import numpy_helper

    weights = {t.name: t for t in model.graph.initializer}
    for node in model.graph.node:
        if node.op_type == "Conv" and len(node.input) > 1 and node.input[1] == HEAD_WEIGHT:
            if HEAD_WEIGHT not in weights:
                break
            return node.input[0], int(numpy_helper.to_array(weights[HEAD_WEIGHT]).shape[1])
    raise ValueError(f"no PixelNet head ({HEAD_WEIGHT}) in the graph: not a PixelNet model")


def expose_context(src: str | os.PathLike, out: str | os.PathLike) -> int:
    """Write ``src`` to ``out`` (atomically) with the head's feature map as the output ``pixel_context``;
    returns its channels. An ``InputError`` naming ``src`` where it is no PixelNet model."""
    import onnx
    from onnx import TensorProto, helper

    from polenet.atomic import atomic_path
    from polenet.runtime.ranker import CONTEXT_OUTPUT

    try:
        model = onnx.load(os.fspath(src))
    except Exception as exc:  # noqa: BLE001 - onnx raises several kinds for a file that is not a model
        raise InputError(src, f"not an ONNX model ({type(exc).__name__})") from None
    g = model.graph
    if any(o.name == CONTEXT_OUTPUT for o in g.output):
        raise InputError(src, f"already has a {CONTEXT_OUTPUT} output")
    try:
        name, channels = context_tensor(model)
    except ValueError as exc:
        raise InputError(src, str(exc)) from None
    g.node.append(helper.make_node("Identity", [name], [CONTEXT_OUTPUT], name="pixel_context_out"))
    g.output.append(helper.make_tensor_value_info(CONTEXT_OUTPUT, TensorProto.FLOAT, ["batch", channels, "ch", "cw"]))
    onnx.checker.check_model(model)
    with atomic_path(Path(out)) as tmp:
        onnx.save_model(model, os.fspath(tmp))
    return channels


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", help="a PixelNet model's ONNX file")
    ap.add_argument("out", help="the copy to write")
    args = ap.parse_args(argv)
    try:
        c = expose_context(args.model, args.out)
    except InputError as exc:
        print(f"polenet export.context: {exc}")
        return 2
    print(f"wrote {args.out}: pixel_context ({c} channels) added as an output")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
