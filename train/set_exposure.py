"""Write (or remove) a model's exposure normalisation (:mod:`polenet.runtime.exposure`).

The output is a copy of the ONNX file with metadata ``exposure`` (the gain rule the Detector applies to
the network's input), written atomically; the graph is unchanged. Choose the parameters on validation
data (``python benchmarks/exposure_sweep.py``), never on the test sets.

    python -m polenet.train.set_exposure stereo --target 0.51 --power 0.5 --out stereo-exposure.onnx
    python -m polenet.train.set_exposure stereo --off --out stereo-plain.onnx
"""
from __future__ import annotations

import argparse
import json

from polenet.errors import InputError
from polenet.runtime.exposure import Exposure


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", help="shipped name or ONNX file")
    ap.add_argument("--out", required=True, help="the ONNX file to write")
    ap.add_argument("--target", type=float, help="median luminance aimed at, fraction of full scale (0..1)")
    ap.add_argument("--power", type=float, default=1.0, help="fraction of the correction applied, in log (0..1)")
    ap.add_argument("--min-gain", type=float, default=0.25)
    ap.add_argument("--max-gain", type=float, default=4.0)
    ap.add_argument("--off", action="store_true", help="remove the model's exposure normalisation")
    args = ap.parse_args(argv)
    if args.off == (args.target is not None):
        ap.error("give --target (with --power) or --off")
    exposure = None
    if not args.off:
        try:
            exposure = Exposure(args.target, args.power, args.min_gain, args.max_gain)
        except ValueError as exc:
            ap.error(str(exc))
    from polenet.export.metadata import rewrite_metadata
    from polenet.runtime.model import OnnxModel

    try:
        src = OnnxModel.load(args.model)
        rewrite_metadata(src.path, args.out, {"exposure": None if exposure is None else exposure.to_json()})
    except InputError as exc:
        print(f"polenet set_exposure: {exc}")
        return 2
    print(json.dumps({"model": str(args.out), "exposure": None if exposure is None else json.loads(exposure.to_json())}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
