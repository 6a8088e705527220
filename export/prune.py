"""Convert a format-1 polenet ONNX file (five maps) to format 2 (only what the runtime reads), no checkpoint.

Graph surgery with :class:`onnx.utils.Extractor`: the new graph keeps the three inputs and the outputs
``segment_mask`` (``pole_prob`` where the file has it) and ``scores``, and only the nodes those outputs
depend on; the line stage (``vlines``, ``hlines``) and the ``colour_mask`` / ``edges`` casts go. The
kept nodes, their order and every initializer they use are the file's own, so the kept outputs are the
same numbers (checked bit for bit on the shipped models). Every ``metadata_props`` entry is kept,
``polenet_format`` becomes "2" and ``pruned_from`` records the source file's SHA-256. Written atomically::

    polenet export --prune-maps IN.onnx --out OUT.onnx
    python -m polenet.export.prune IN.onnx --out OUT.onnx      # the same, as a module

Needs ``onnx`` (the ``train`` extra), not torch.
"""
from __future__ import annotations

import argparse
import hashlib
import logging
import os
from pathlib import Path

from polenet.atomic import atomic_path
from polenet.errors import InputError
from polenet.runtime.features import FORMAT_MAPS

__all__ = ["prune_maps", "line_stage_nodes"]

log = logging.getLogger(__name__)

#: outputs of format 2 (``pole_prob`` only where the source has it)
_KEPT = (*FORMAT_MAPS["2"], "pole_prob", "scores")


def _ancestors(graph, names) -> set[str]:
    """Names of the nodes that the tensors ``names`` depend on (the graph has no subgraphs)."""
    producer = {out: node for node in graph.node for out in node.output if out}
    seen: set[str] = set()
    stack = list(names)
    while stack:
        node = producer.get(stack.pop())
        if node is not None and node.name not in seen:
            seen.add(node.name)
            stack.extend(i for i in node.input if i)
    return seen


def line_stage_nodes(model) -> set[str]:
    """Names of the nodes of a format-1 graph that only the line maps (``vlines``, ``hlines``) need."""
    kept = [o.name for o in model.graph.output if o.name not in ("vlines", "hlines")]
    return _ancestors(model.graph, ["vlines", "hlines"]) - _ancestors(model.graph, kept)


def prune_maps(in_path: str | os.PathLike, out_path: str | os.PathLike) -> dict:
    """Write the format-2 graph of the format-1 file ``in_path`` to ``out_path`` (may be the same file).

    Returns:
        ``{"nodes_before", "nodes_after", "line_stage_nodes", "outputs"}``: node counts of the two
        graphs, how many of the removed nodes were the line stage's, and the outputs kept.

    Raises:
        InputError: ``in_path`` is missing, not ONNX, not a polenet model, not format 1, or lacks an
            output format 2 needs.
    """
    import onnx
    from onnx.utils import Extractor

    src, out = Path(in_path), Path(out_path)
    if not src.is_file():
        raise InputError(src, "model file does not exist" if not src.exists() else "is not a file")
    data = src.read_bytes()
    try:
        model = onnx.load_from_string(data)
    except Exception as exc:  # protobuf raises DecodeError and friends
        raise InputError(src, f"not a loadable ONNX model: {str(exc).strip()[:200] or type(exc).__name__}") from None
    meta = {p.key: p.value for p in model.metadata_props}
    if model.producer_name != "polenet" or "polenet_version" not in meta:
        raise InputError(src, "ONNX model was not exported by polenet (producer/metadata missing)")
    fmt = meta.get("polenet_format", "1")
    if fmt != "1":
        raise InputError(src, f"graph format is {fmt!r}: only format-1 files (the five maps) are pruned")
    if any(a.type in (onnx.AttributeProto.GRAPH, onnx.AttributeProto.GRAPHS) for n in model.graph.node
           for a in n.attribute):
        raise InputError(src, "graph has control-flow subgraphs, which this tool does not prune")
    inputs = [i.name for i in model.graph.input]
    outputs = [o.name for o in model.graph.output]
    keep = [name for name in outputs if name in _KEPT]
    missing = [name for name in (*FORMAT_MAPS["2"], "scores") if name not in keep]
    if missing:
        raise InputError(src, f"has no {', '.join(missing)} output: not a polenet perception model")
    n_lines = len(line_stage_nodes(model))

    pruned = Extractor(model).extract_model(inputs, keep)
    # Extractor builds a fresh ModelProto: carry over what it does not, and drop its value_info copies
    # of the graph's own inputs and outputs
    io = set(inputs) | set(keep)
    kept_info = [vi for vi in pruned.graph.value_info if vi.name not in io]
    del pruned.graph.value_info[:]
    pruned.graph.value_info.extend(kept_info)
    pruned.graph.name = model.graph.name
    pruned.graph.doc_string = model.graph.doc_string
    pruned.producer_name, pruned.producer_version = model.producer_name, model.producer_version
    pruned.doc_string, pruned.domain, pruned.model_version = model.doc_string, model.domain, model.model_version
    for entry in model.metadata_props:
        new = pruned.metadata_props.add()
        new.key, new.value = entry.key, ("2" if entry.key == "polenet_format" else entry.value)
    if "polenet_format" not in meta:
        new = pruned.metadata_props.add()
        new.key, new.value = "polenet_format", "2"
    new = pruned.metadata_props.add()
    new.key, new.value = "pruned_from", f"sha256:{hashlib.sha256(data).hexdigest()} (format 1)"
    onnx.checker.check_model(pruned, full_check=True)
    with atomic_path(out) as tmp:
        onnx.save_model(pruned, os.fspath(tmp))
    report = {"nodes_before": len(model.graph.node), "nodes_after": len(pruned.graph.node),
              "line_stage_nodes": n_lines, "outputs": keep}
    log.info("wrote %s: %d -> %d nodes (%d of the line stage), outputs %s", out, report["nodes_before"],
             report["nodes_after"], n_lines, ", ".join(keep))
    return report


def main(argv: list[str] | None = None) -> int:
    """``python -m polenet.export.prune IN.onnx --out OUT.onnx``."""
    import sys

    ap = argparse.ArgumentParser(prog="python -m polenet.export.prune", description=__doc__.splitlines()[0])
    ap.add_argument("source", help="a format-1 polenet ONNX file")
    ap.add_argument("--out", required=True, help="the format-2 file to write (atomically; may be SOURCE)")
    args = ap.parse_args(argv)
    try:
        report = prune_maps(args.source, args.out)
    except InputError as exc:
        print(f"polenet: error: {exc}", file=sys.stderr)
        return 2
    print(f"{args.out}: {report['nodes_before']} -> {report['nodes_after']} nodes "
          f"({report['line_stage_nodes']} of the line stage), outputs {', '.join(report['outputs'])}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
