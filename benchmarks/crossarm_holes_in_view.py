"""Where the cross-arm's hole recall is lost: arms not found, holes not found in 2D, or holes off in 3D.

For every scene of a synthetic dataset (``polenet data synth``) whose cross-arm is in both views, the
detector runs on the pair; for each true hole of an arm that it found (the first reported cross-arm),
the hole's projection into the left image is looked up among the reported holes' left pixels (within
3 px) and, where found, its reported 3D point is compared with the truth (within 5 cm, the
evaluation's gate). Prints the counts and each miss.

    python benchmarks/crossarm_holes_in_view.py datasets/close-val-8300 [--model stereo]
"""
from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import cv2
import numpy as np

from polenet.evaluate.run import project_points
from polenet.runtime.detector import Detector
from polenet.stereo import StereoRig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--model", default="stereo")
    args = ap.parse_args()
    logging.disable(logging.WARNING)
    root = Path(args.dataset)
    rig = StereoRig.load(root / "calib.yaml")
    det = Detector.load(args.model, rig=rig)
    w, h = rig.image_size
    counts = dict(arms_in_view=0, arms_found=0, holes_of_found_arms=0, in_view=0, found_2d=0, within_5cm=0)
    for scene in sorted(p for p in root.iterdir() if (p / "truth.json").is_file()):
        truth = json.loads((scene / "truth.json").read_text())
        arm = truth.get("crossarm")
        if not arm or not arm.get("in_view_left") or not arm.get("in_view_right"):
            continue
        counts["arms_in_view"] += 1
        result = det.detect(cv2.imread(str(scene / "left.png")), cv2.imread(str(scene / "right.png")))
        if not result.crossarms:
            print(f"{scene.name}: arm not found ({len(result.poles)} pole(s) reported)")
            continue
        counts["arms_found"] += 1
        found = result.crossarms[0]
        holes = np.asarray(arm["holes"], np.float64)
        uv = project_points(holes, rig)
        left = np.array([hh.left for hh in found.holes], np.float64).reshape(-1, 2)
        for k in range(len(holes)):
            counts["holes_of_found_arms"] += 1
            if not (0 <= uv[k, 0] < w and 0 <= uv[k, 1] < h):
                continue
            counts["in_view"] += 1
            d = np.linalg.norm(left - uv[k], axis=1) if len(left) else np.array([np.inf])
            j = int(np.argmin(d))
            if d[j] > 3.0:
                print(f"{scene.name}: hole {k} at {np.round(uv[k], 1).tolist()} not found in 2D")
                continue
            counts["found_2d"] += 1
            pos = found.holes[j].position
            if pos is not None and np.linalg.norm(np.asarray(pos) - holes[k]) <= 0.05:
                counts["within_5cm"] += 1
            else:
                print(f"{scene.name}: hole {k} found in 2D, 3D off")
    print(counts)


if __name__ == "__main__":
    main()
