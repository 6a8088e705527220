"""Choose a model's exposure normalisation (polenet.runtime.exposure) on labelled validation sets.

For each (target, power) of the grid, a copy of the model with that ``exposure`` metadata is run through
``polenet evaluate``'s matching on every set; prints per set F1 and AP50 and the F1 of the pooled counts.
``power`` 0 is the model without normalisation. Use validation sets (and camera-shifted copies of them,
``benchmarks/camera_shift.py``), never the test sets the figures are reported on.

    python benchmarks/exposure_sweep.py datasets/synth-val datasets/close-val-8300 --model stereo \\
        --targets 0.35,0.43,0.51,0.59 --powers 0,0.5,1
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from polenet.data.dataset import load_dataset
from polenet.evaluate.run import describe_pooled, pooled_counts
from polenet.export.metadata import rewrite_metadata
from polenet.runtime.exposure import Exposure
from polenet.runtime.model import OnnxModel


def _floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",") if v.strip()]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("datasets", nargs="+")
    ap.add_argument("--model", default="stereo")
    ap.add_argument("--targets", type=_floats, default=[0.51])
    ap.add_argument("--powers", type=_floats, default=[0.0, 0.5, 1.0])
    args = ap.parse_args()
    src = OnnxModel.load(args.model)
    sets = [(d, load_dataset(d)) for d in args.datasets]
    grid = [(None, 0.0)] if 0.0 in args.powers else []
    grid += [(t, p) for p in args.powers if p > 0 for t in args.targets]
    with tempfile.TemporaryDirectory() as tmp:
        for target, power in grid:
            path = Path(tmp) / "model.onnx"
            value = None if target is None else Exposure(target, power).to_json()
            rewrite_metadata(src.path, path, {"exposure": value})
            pooled, per_set = pooled_counts(str(path), sets)
            label = "no normalisation" if target is None else f"target {target:.2f} power {power:.2f}"
            print(f"{label}: {describe_pooled(pooled, per_set)}", flush=True)


if __name__ == "__main__":
    main()
