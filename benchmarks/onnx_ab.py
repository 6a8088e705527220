"""A/B timing of two exported polenet models on the same stereo pair, interleaved run by run.

On a shared, noisy machine two separate benchmark runs can differ by 50 % (``polenet bench speed``
timed the OpenCV peer at 5.9 and 10.2 ms/pair ten minutes apart); alternating A and B in one process
cancels most of that drift, which is what a graph-rewrite comparison needs::

    python benchmarks/onnx_ab.py OLD.onnx NEW.onnx [--pair LEFT RIGHT] [--runs 25] [--threads 2]

The graph's pixel stage only, as the detector runs it: ``run(["segment_mask"(, "pole_prob")], ...)``
(``pole_prob`` where both files have it), the stereo pair as a batch of 2, the runtime's session options
(:func:`polenet.export.parity.make_session`). A format-1 file (five maps) and a format-2 file (the
runtime's maps only) compare directly: onnxruntime runs every node of a graph whatever is asked for.
Prints the median ms per pair of each (after 3 warm-up runs) and whether the outputs are identical.
Default pair: the built-in 768x494 speed-benchmark pair (:func:`polenet.evaluate.peer.synthetic_pair`).
"""
from __future__ import annotations

import argparse
import statistics
import time

import cv2
import numpy as np

from polenet.export.parity import make_session


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--pair", nargs=2, metavar=("LEFT", "RIGHT"), default=None)
    ap.add_argument("--runs", type=int, default=25)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    if args.pair:
        left, right = (cv2.imread(p, cv2.IMREAD_COLOR) for p in args.pair)
        for p, im in zip(args.pair, (left, right)):
            if im is None:
                raise SystemExit(f"polenet: error: {p}: not a readable image")
    else:
        from polenet.evaluate.peer import synthetic_pair

        left, right = synthetic_pair()[:2]
    batch = np.stack([left, right]).astype(np.float32)
    sessions = {name: make_session(path, args.threads) for name, path in (("A", args.a), ("B", args.b))}
    both = set.intersection(*({o.name for o in s.get_outputs()} for s in sessions.values()))
    names = ["segment_mask", *(["pole_prob"] if "pole_prob" in both else [])]
    feeds, outs = {}, {}
    for name, s in sessions.items():
        width = next(i.shape[1] for i in s.get_inputs() if i.name == "features")
        feeds[name] = {"image": batch, "white_level": np.array([255.0], np.float32),
                       "features": np.zeros((0, width), np.float32)}
        outs[name] = s.run(names, feeds[name])
    times = {name: [] for name in sessions}
    for i in range(args.runs + 3):
        for name, s in sessions.items():
            t = time.perf_counter()
            s.run(names, feeds[name])
            if i >= 3:
                times[name].append((time.perf_counter() - t) * 1e3)
    for name, path in (("A", args.a), ("B", args.b)):
        print(f"{name} {path}: {statistics.median(times[name]):.1f} ms/pair (median of {args.runs})")
    for n, a, b in zip(names, outs["A"], outs["B"]):
        print(f"{n} identical:", bool(np.array_equal(a, b)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
