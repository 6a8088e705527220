"""The diameter gate's margin and retries (polenet.runtime.pole): pooled detection F1 per setting.

The gate drops a measured pole whose stereo diameter lies outside the pole spec's range widened by
``k`` (``_GATE_SIGMAS``) standard deviations of the measurement (``diameter_sigma``); ``--mixed-snap 1``
retries a gate failure with the edges snapped in either view (``_MIXED_SNAP``), ``--tilted-snap 1`` then
with outlines at an angle to the masks' edges (``_TILTED_SNAP``). For each setting this runs a model
through ``polenet evaluate``'s matching on every set and prints per set F1 / AP50 and the pooled F1.
Choose on validation sets, never on the sets the figures are reported on.

    python benchmarks/diameter_gate.py datasets/synth-val datasets/close-val-8300 --model stereo --sigmas 0,3 \
        --mixed-snap 0,1 --tilted-snap 0,1
"""
from __future__ import annotations

import argparse

import polenet.runtime.pole as pole
from polenet.data.dataset import load_dataset
from polenet.evaluate.run import describe_pooled, pooled_counts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("datasets", nargs="+")
    ap.add_argument("--model", default="stereo")
    ap.add_argument("--sigmas", default="0,3", help="comma-separated margins in standard deviations")
    ap.add_argument("--mixed-snap", default="1", help="comma-separated 0/1: _MIXED_SNAP off / on")
    ap.add_argument("--tilted-snap", default="1", help="comma-separated 0/1: _TILTED_SNAP off / on")
    args = ap.parse_args()
    sets = [(d, load_dataset(d)) for d in args.datasets]
    grid = [(float(k), int(x), int(y)) for y in args.tilted_snap.split(",") if y.strip()
            for x in args.mixed_snap.split(",") if x.strip() for k in args.sigmas.split(",") if k.strip()]
    for k, mixed, tilted in grid:
        pole._GATE_SIGMAS, pole._MIXED_SNAP, pole._TILTED_SNAP = k, bool(mixed), bool(tilted)
        pooled, per_set = pooled_counts(args.model, sets)
        print(f"k {k:g} mixed-snap {mixed} tilted-snap {tilted}: {describe_pooled(pooled, per_set)}", flush=True)


if __name__ == "__main__":
    main()
