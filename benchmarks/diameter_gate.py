"""The diameter gate's margin (``polenet.runtime.pole._GATE_SIGMAS``): pooled detection counts per value.

The gate drops a measured pole whose stereo diameter lies outside the pole spec's range widened by
``k`` standard deviations of the measurement (``diameter_sigma``). For each ``k`` this runs a model
through ``polenet evaluate``'s matching on every set and prints per set F1 / AP50 and the pooled F1.
Choose on validation sets, never on the sets the figures are reported on.

    python benchmarks/diameter_gate.py datasets/synth-val datasets/close-val-8300 --model stereo --sigmas 0,3
"""
from __future__ import annotations

import argparse
from pathlib import Path

import polenet.runtime.pole as pole
from polenet.data.dataset import load_dataset
from polenet.evaluate.run import evaluate_model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("datasets", nargs="+")
    ap.add_argument("--model", default="stereo")
    ap.add_argument("--sigmas", default="0,3", help="comma-separated margins in standard deviations")
    args = ap.parse_args()
    sets = [(d, load_dataset(d)) for d in args.datasets]
    for k in [float(v) for v in args.sigmas.split(",") if v.strip()]:
        pole._GATE_SIGMAS = k
        tp = fp = fn = 0
        parts = []
        for name, ds in sets:
            s = evaluate_model(args.model, ds, progress=False).summary()
            e = s["detection"]
            tp, fp, fn = tp + e["tp"], fp + e["fp"], fn + e["fn"]
            parts.append(f"{Path(name).name} {e['f1']:.3f}/{s['ap50_coco']:.3f}")
        f1 = 2 * tp / max(2 * tp + fp + fn, 1)
        print(f"k {k:g}: pooled F1 {f1:.3f} (tp {tp}, fp {fp}, fn {fn}); F1/AP50 " + "; ".join(parts), flush=True)


if __name__ == "__main__":
    main()
