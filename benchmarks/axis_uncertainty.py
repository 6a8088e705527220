"""Pole-axis uncertainty against the truth, per synthetic scene with a visible cross-arm.

For every target pole whose 3D axis is measured: the axis error (degrees) beside ``sqrt(trace(axis_cov))``,
the mounting normal's sigma (``screw_sigma_mounting_deg``), the reported screw direction's error (or
refused), the two cameras' radii and the angle between the bisecting planes. Ends with the mean of
(error / sigma)^2 (about 1 for an honest covariance), the median ratio and the fractions within 1 and 2 sigma.

    python benchmarks/axis_uncertainty.py datasets/synth-test --model stereo
"""
from __future__ import annotations

import argparse
import glob
import json
import math
import os

import cv2
import numpy as np

import polenet.runtime.pole as P
from polenet import Detector, StereoRig


def _angle(a, b) -> float:
    c = abs(float(np.dot(a, b))) / (np.linalg.norm(a) * np.linalg.norm(b))
    return math.degrees(math.acos(min(1.0, c)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--model", default="stereo")
    args = ap.parse_args()
    measured: list = []
    original = P.measure_pole

    def recording(*a, **k):
        m = original(*a, **k)
        measured.append(m)
        return m

    P.measure_pole = recording
    rig = StereoRig.load(os.path.join(args.dataset, "calib.yaml"))
    det = Detector.load(args.model, rig=rig)
    ratios = []
    for scene in sorted(glob.glob(os.path.join(args.dataset, "scene_*"))):
        truth = json.load(open(os.path.join(scene, "truth.json")))
        arm = truth.get("crossarm")
        if not arm or not (arm["in_view_left"] and arm["in_view_right"]):
            continue
        measured.clear()
        doc = det.detect(cv2.imread(os.path.join(scene, "left.png")),
                         cv2.imread(os.path.join(scene, "right.png"))).to_json()
        pole_t = truth["poles"][arm["pole"]]
        axis_t = np.array(pole_t["top"]) - np.array(pole_t["base"])
        for a in doc.get("crossarms", []):
            k = a.get("pole", 0)
            m = measured[k] if k < len(measured) else None
            if m is None or m.axis is None or m.axis_cov is None:
                continue
            err = _angle(m.axis, axis_t)
            sigma = math.degrees(math.sqrt(max(float(np.trace(m.axis_cov)), 0.0)))
            ratios.append((err / sigma) ** 2 if sigma > 0 else float("inf"))
            sd = a.get("screw_direction")
            e_sd = "refused" if sd is None else f"{_angle(sd, arm['screw_direction']):.1f}"
            s_m = a.get("screw_sigma_mounting_deg")
            print(f"{os.path.basename(scene)} z {m.position[2]:5.2f} m  axis err {err:5.1f} deg  sigma {sigma:5.1f}"
                  f"  mounting sigma {'-' if s_m is None else f'{s_m:5.1f}'}  screw err {e_sd}"
                  f"  radii {m.extra['radius_left_m']:.3f}/{m.extra['radius_right_m']:.3f}"
                  f"  planes {m.extra['plane_angle_deg']:.1f} deg")
    if ratios:
        r = np.sqrt(np.array(ratios))
        print(f"{len(ratios)} axes: err/sigma median {np.median(r):.2f}, within 1 sigma {np.mean(r <= 1):.2f}, "
              f"within 2 sigma {np.mean(r <= 2):.2f}, mean (err/sigma)^2 {np.mean(ratios):.2f}")


if __name__ == "__main__":
    main()
