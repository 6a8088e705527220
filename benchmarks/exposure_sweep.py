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
from polenet.evaluate.run import evaluate_model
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
            tp = fp = fn = 0
            cells = []
            for name, ds in sets:
                s = evaluate_model(str(path), ds, progress=False).summary()
                e = s["detection"]
                tp, fp, fn = tp + e["tp"], fp + e["fp"], fn + e["fn"]
                cells.append(f"{Path(name).name} {e['f1']:.3f}/{s['ap50_coco']:.3f}")
            label = "no normalisation" if target is None else f"target {target:.2f} power {power:.2f}"
            print(f"{label}: pooled F1 {2 * tp / max(2 * tp + fp + fn, 1):.3f} (tp {tp}, fp {fp}, fn {fn}); "
                  f"F1/AP50 {'; '.join(cells)}", flush=True)


if __name__ == "__main__":
    main()
