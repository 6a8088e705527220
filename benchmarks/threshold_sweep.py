"""Choose a model's decision threshold end to end, on a labelled validation set.

The training's threshold rule (``refit_classifier --segment-target box``) scores segments alone; the
runtime then drops candidates whose stereo diameter fails the pole spec, joins fragments and verifies
low scorers in 3D, so the threshold that gives the best detection F1 is often lower. This runs the whole
detector (``polenet evaluate``'s matching) at each threshold of a grid and prints precision, recall and
F1 for each, and the best. Use a validation set, never the test sets the figures are reported on.

    python benchmarks/threshold_sweep.py datasets/synth-val --model stereo [--grid 0.5:0.95:0.05] [--json out.json]
    python benchmarks/threshold_sweep.py datasets/synth-val datasets/close-val-8300 ...   # pooled counts

With several sets, each threshold's precision, recall and F1 are those of the pooled counts (TP, FP and FN
summed over the sets), so a large set weighs more than a small one.

Export the chosen value with ``polenet export CKPT --threshold T`` (or compare with ``polenet evaluate
--threshold T``).
"""
from __future__ import annotations

import argparse
import json

import numpy as np

from polenet.data.dataset import load_dataset
from polenet.evaluate.run import pooled_counts


def _grid(text: str) -> list[float]:
    lo, hi, step = (float(v) for v in text.split(":"))
    if not (0 <= lo <= hi <= 1 and step > 0):
        raise argparse.ArgumentTypeError(f"grid must be LO:HI:STEP inside [0, 1], got {text!r}")
    return [round(float(t), 4) for t in np.arange(lo, hi + step / 2, step)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", nargs="+", help="labelled validation set(s) (as polenet evaluate takes)")
    ap.add_argument("--model", default="stereo", help="ONNX file or shipped model")
    ap.add_argument("--grid", type=_grid, default=_grid("0.5:0.95:0.05"), help="LO:HI:STEP (default 0.5:0.95:0.05)")
    ap.add_argument("--no-merge", action="store_true", help="the detector without fragment merging")
    ap.add_argument("--json", default=None, help="also write the rows here")
    args = ap.parse_args()
    sets = [(d, load_dataset(d)) for d in args.dataset]
    rows = []
    print(f"{', '.join(args.dataset)}: {args.model}, {sum(len(list(ds)) for _, ds in sets)} images")
    print(f"{'threshold':>9} {'P':>6} {'R':>6} {'F1':>6}  TP/FP/FN")
    for t in args.grid:
        pooled, _ = pooled_counts(args.model, sets, merge=not args.no_merge, threshold=t)
        tp, fp, fn, p, r, f1 = (pooled[k] for k in ("tp", "fp", "fn", "precision", "recall", "f1"))  # none: NaN
        rows.append({"threshold": t, "precision": p, "recall": r, "f1": f1, "tp": tp, "fp": fp, "fn": fn})
        print(f"{t:9.2f} {p:6.3f} {r:6.3f} {f1:6.3f}  {tp}/{fp}/{fn}")
    # ties: the higher (more precise) threshold; no detection at all (F1 NaN) ranks last
    best = max(rows, key=lambda r: (r["f1"] if np.isfinite(r["f1"]) else -1.0, r["threshold"]))
    print(f"best F1 {best['f1']:.3f} at threshold {best['threshold']:.2f}")
    if args.json:
        from polenet.atomic import write_text_atomic

        write_text_atomic(args.json, json.dumps({"datasets": args.dataset, "model": args.model, "rows": rows,
                                                 "best": best}, indent=1))


if __name__ == "__main__":
    main()
