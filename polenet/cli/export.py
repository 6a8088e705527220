"""``polenet export CKPT_OR_CONFIG --out model.onnx``: one ONNX file with the learned perception.

``polenet export --prune-maps OLD.onnx --out NEW.onnx`` converts a format-1 file (five maps) to format 2
without the checkpoint (:mod:`polenet.export.prune`).
"""
from __future__ import annotations

import argparse


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "export", help="export a trained perception (checkpoint) or a config to one ONNX file",
        description="Export a Lightning checkpoint from `polenet train`, a YAML/JSON perception config, or "
        "'hand-tuned' (the seeds' thresholds) to one ONNX file that `polenet detect` takes. The file computes "
        "only what the detector reads (graph format 2); --maps all also outputs the debugging maps (format 1). "
        "--prune-maps converts an existing format-1 file to format 2 without the checkpoint.",
    )
    p.add_argument("source", nargs="?", default=None,
                   help="RUN_DIR/CHECKPOINT.ckpt, a perception config (.yaml/.json), or 'hand-tuned'")
    p.add_argument("--out", required=True, help="the ONNX file to write (atomically)")
    p.add_argument("--name", default=None, help="model name stored in the metadata (default: from the source)")
    p.add_argument("--threshold", type=float, default=None,
                   help="decision threshold to store (default: the checkpoint's, calibrated on validation)")
    p.add_argument("--verify-threshold", type=float, default=None,
                   help="store a stereo verification threshold: in a stereo pair a segment scoring at least this "
                   "(under the decision threshold) is a pole when its 3D confirms it (diameter in the pole spec, "
                   "both cameras' radii agree); default: none stored (off)")
    p.add_argument("--maps", choices=("runtime", "all"), default="runtime",
                   help="pixel maps in the graph: 'runtime' (default, format 2) segment_mask (+ pole_prob) only, "
                   "nothing else computed; 'all' (format 1) also colour_mask, edges, vlines, hlines, for "
                   "debugging and parity (slower: onnxruntime computes every output's nodes on every call)")
    p.add_argument("--prune-maps", metavar="IN.onnx", default=None,
                   help="instead of exporting: convert this format-1 file to format 2 by graph surgery "
                   "(same metadata, same segment_mask/pole_prob/scores)")
    p.add_argument("--check", action="store_true",
                   help="after writing, run the file in onnxruntime on a synthetic image and compare with torch")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import logging

    from polenet.cli.main import UsageError
    from polenet.errors import InputError

    if args.prune_maps is not None:
        extra = [flag for flag, on in (("SOURCE", args.source), ("--name", args.name),
                                       ("--threshold", args.threshold is not None),
                                       ("--verify-threshold", args.verify_threshold is not None),
                                       ("--maps all", args.maps != "runtime"), ("--check", args.check)) if on]
        if extra:
            raise UsageError(f"--prune-maps converts a file as it is: drop {', '.join(extra)}")
        from polenet.export.prune import prune_maps

        report = prune_maps(args.prune_maps, args.out)
        print(f"{args.out}: {report['nodes_before']} -> {report['nodes_after']} nodes "
              f"({report['line_stage_nodes']} of the line stage), outputs {', '.join(report['outputs'])}")
        return 0
    if args.source is None:
        raise UsageError("give a SOURCE (checkpoint, config or 'hand-tuned') or --prune-maps IN.onnx")

    from polenet.export.checkpoint import load_perception
    from polenet.export.onnx_export import export_model

    net, meta = load_perception(args.source)
    if args.name:
        meta["model_name"] = args.name
    if args.threshold is not None:
        if not 0.0 < args.threshold < 1.0:
            raise InputError(None, f"--threshold must be in (0, 1), got {args.threshold}")
        net.decision_threshold.fill_(float(args.threshold))
    if args.verify_threshold is not None:
        if not 0.0 < args.verify_threshold < float(net.decision_threshold):
            raise InputError(None, f"--verify-threshold must be in (0, the decision threshold "
                                   f"{float(net.decision_threshold):.3g}), got {args.verify_threshold}")
        meta["verify_threshold"] = repr(float(args.verify_threshold))
    path = export_model(net, args.out, meta, maps=args.maps)
    if args.check:
        from polenet.export.parity import parity_report

        report = parity_report(net, path)
        logging.getLogger("polenet.export").info("parity: %s", report)
        print(f"parity: {report}")
    print(path)
    return 0
