"""The pole geometry and cross-arm stages alone: ms per pair with each pair's segments computed once and
``Detector.detect`` re-run on them, and every pair's detections written (``--save``) or compared with a
saved run (``--check``), for changes to the geometry that must keep its outputs.

The built-in 768x494 pair of ``polenet bench speed`` always, and the pairs of any datasets given (each
scene's ``calib.yaml``, else the dataset's)::

    python benchmarks/geometry_speed.py /tmp/s30-synth /tmp/s30-close --save before.json
    python benchmarks/geometry_speed.py /tmp/s30-synth /tmp/s30-close --check before.json

An older checkout runs it too (``PYTHONPATH=/tmp/old python benchmarks/geometry_speed.py ...``): run old and
new alternately, the machine's speed drifts.
"""
from __future__ import annotations

import argparse
import inspect
import json
import time
from pathlib import Path

import numpy as np

from polenet.evaluate.peer import synthetic_pair
from polenet.evaluate.speed import default_rig
from polenet.imageio import read_image, white_level
from polenet.runtime.detector import Detector
from polenet.stereo.rig import StereoRig


def pairs(datasets: list[str]):
    left, right = synthetic_pair()
    yield "builtin", left, right, default_rig()
    for root in map(Path, datasets):
        rig = StereoRig.load(root / "calib.yaml") if (root / "calib.yaml").exists() else None
        for d in sorted(root.glob("scene_*")):
            own = StereoRig.load(d / "calib.yaml") if (d / "calib.yaml").exists() else rig
            yield str(d), read_image(d / "left.png"), read_image(d / "right.png"), own


def largest_difference(a, b) -> float:
    """The largest absolute difference between two JSON documents' numbers (inf where they differ otherwise)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return max([largest_difference(a[k], b.get(k)) for k in a] + [0.0 if a.keys() == b.keys() else np.inf])
    if isinstance(a, list) and isinstance(b, list):
        return max([largest_difference(x, y) for x, y in zip(a, b)] + [0.0 if len(a) == len(b) else np.inf])
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        return abs(float(a) - float(b))
    return 0.0 if a == b else np.inf


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("datasets", nargs="*", help="dataset folders of scene_*/left.png, right.png")
    ap.add_argument("--model", default="stereo-fast")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--save", help="write every pair's detections here")
    ap.add_argument("--check", help="compare every pair's detections with this file")
    args = ap.parse_args()
    whole = {"right_window": False} if "right_window" in inspect.signature(Detector.load).parameters else {}
    det = Detector.load(args.model, **whole)  # both images in one batch: the segments are cached as one call
    times, docs = {}, {}
    for name, left, right, rig in pairs(args.datasets):
        segs = det.segments([left, right], max(white_level(left), white_level(right)))
        det.segments = lambda *a, _s=segs, **k: _s
        runs = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            result = det.detect(left, right, rig=rig)
            runs.append(time.perf_counter() - t0)
        del det.segments
        times[name] = 1e3 * float(np.median(runs))
        docs[name] = json.loads(json.dumps(result.to_json()))
    t = np.array(list(times.values()))
    print(f"{len(t)} pairs, {args.repeats} runs each, geometry + cross-arm ms per pair: built-in {times['builtin']:.2f}, "
          f"median {np.median(t):.2f}, mean {t.mean():.2f}")
    if args.save:
        Path(args.save).write_text(json.dumps(docs))
    if args.check:
        before = json.loads(Path(args.check).read_text())
        diffs = {k: largest_difference(before[k], docs[k]) for k in before if k in docs}
        worst = max(diffs.values(), default=0.0)
        print(f"{len(diffs)} pairs compared: largest difference {worst:.3g}"
              + ("" if worst == 0 else f" ({sum(v > 0 for v in diffs.values())} pairs differ)"))


if __name__ == "__main__":
    main()
