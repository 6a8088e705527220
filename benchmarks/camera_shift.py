"""Copy a labelled stereo dataset with a per-pair camera shift: a stand-in for another camera or renderer.

Each pair's two images go through the same random gamma (e^U(-0.45, 0.45)), per-channel gains
(e^U(-0.2, 0.2): a colour cast), contrast about the mean (e^U(-0.35, 0.35)), a Gaussian blur (sigma
U(0.5, 1.3) px, half the pairs), Gaussian noise (sigma U(0, 0.03) of full scale, drawn independently in
each image) and a JPEG round trip (quality 45-90); labels, calibration and truth are copied unchanged.
8-bit images (``scene_*/left.png`` / ``right.png``, as ``polenet data synth`` writes them)::

    python benchmarks/camera_shift.py datasets/synth-val /tmp/shift-synth-val 1
    polenet evaluate /tmp/shift-synth-val --model stereo --out-dir /tmp/ev-shift
"""
from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np


def shift_pair(paths: list[Path], rng: np.random.Generator) -> None:
    gamma = np.exp(rng.uniform(-0.45, 0.45))
    gains = np.exp(rng.uniform(-0.2, 0.2, 3))
    contrast = np.exp(rng.uniform(-0.35, 0.35))
    noise = rng.uniform(0, 0.03)
    blur = rng.uniform(0.5, 1.3) if rng.random() < 0.5 else 0.0
    quality = int(rng.integers(45, 91))
    for p in paths:
        im = cv2.imread(str(p))
        if im is None:
            raise SystemExit(f"{p}: not a readable image")
        im = (im.astype(np.float64) / 255) ** gamma * gains[None, None, :]
        mean = im.mean()
        im = (im - mean) * contrast + mean
        if blur:
            im = cv2.GaussianBlur(im, (0, 0), blur)
        im = np.clip((im + rng.normal(0, noise, im.shape)) * 255, 0, 255).astype(np.uint8)
        ok, buf = cv2.imencode(".jpg", im, [cv2.IMWRITE_JPEG_QUALITY, quality])
        cv2.imwrite(str(p), cv2.imdecode(buf, cv2.IMREAD_COLOR))  # PNG again: the labels name .png files


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("src")
    ap.add_argument("dst")
    ap.add_argument("seed", type=int)
    a = ap.parse_args()
    src, dst = Path(a.src), Path(a.dst)
    if not (src / "annotations.json").is_file():
        print(f"{src}: not a polenet synthetic dataset (no annotations.json)")
        return 2
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst)
    rng = np.random.default_rng(a.seed)
    lefts = sorted(dst.glob("*/left.png"))
    for left in lefts:
        shift_pair([left, left.with_name("right.png")], rng)
    print(f"{dst}: {len(lefts)} pairs shifted (seed {a.seed})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
