"""Benchmark ``polenet.stereo.match_points`` on the Middlebury 2014 scenes, beside OpenCV.

The benchmark itself is :mod:`polenet.stereo.middlebury_bench` (installed with the package, so that
``polenet bench matching DATA`` works without a checkout); this script runs it::

    python benchmarks/middlebury_matching.py DATA_DIR [--points 2000] [--seed 0] [--json OUT.json]

With ``--diagnose`` it instead prints where polenet's matches lose the *within 1 %* fraction, on the
benchmark's own points (same sampling, same seed)::

    python benchmarks/middlebury_matching.py DATA_DIR --diagnose [--points 2000] [--options '{"robust": 0}']

per scene and over all scenes: the scores; the histogram of ``d_est - d_true`` (pixels) of the matches
that are within 5 % but not within 1 % of the true depth; the histogram of the fractional part of
``d_est`` (pixel-locking piles it up near 0 and 1) and the mean error against the fractional part of
``d_true`` (pixel-locking makes it a sawtooth); the median error (a systematic offset, e.g. from
``doffs`` or the calibration convention); the share of the wrong and 1-5 % matches within 3 px of a
ground-truth depth jump; and the vertical offset of the rows (the refinement's vertical parameter,
started at the true disparity with a plain 15x15 window), against ``dyavg`` of ``calib.txt``.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from polenet.stereo import StereoMatcher, StereoRig, triangulate
from polenet.stereo.match import _refine_robust
from polenet.stereo.middlebury_bench import BORDER, WINDOW, local_std, main, read_calib, read_pfm

_ERROR_BINS = np.array([-5, -3, -2, -1.5, -1, -0.75, -0.5, -0.3, 0, 0.3, 0.5, 0.75, 1, 1.5, 2, 3, 5])


def _scene_points(scene: Path, n_points: int, seed: int, texture: float):
    """The benchmark's points of one scene (the sampling of ``middlebury_bench.run_scene``)."""
    left = cv2.imread(str(scene / "im0.png"), cv2.IMREAD_COLOR)
    right = cv2.imread(str(scene / "im1.png"), cv2.IMREAD_COLOR)
    gt = read_pfm(scene / "disp0GT.pfm")
    nocc = cv2.imread(str(scene / "mask0nocc.png"), cv2.IMREAD_GRAYSCALE)
    h, w = left.shape[:2]
    rig = StereoRig.from_middlebury(scene / "calib.txt", image_size=(w, h))
    gray_l = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY)
    usable = (nocc == 255) & np.isfinite(gt) & (local_std(gray_l, WINDOW) >= texture)
    usable[:BORDER] = usable[-BORDER:] = False
    usable[:, :BORDER] = usable[:, -BORDER:] = False
    vs, us = np.nonzero(usable)
    pick = np.random.default_rng(seed).choice(us.size, size=min(n_points, us.size), replace=False)
    uv = np.stack([us[pick], vs[pick]], axis=1).astype(np.float64)
    return left, right, gt, rig, uv


def _near_jump(gt: np.ndarray, uv: np.ndarray, within: float = 3.0) -> np.ndarray:
    """(N,) bool: the pixel lies within ``within`` px of a ground-truth disparity jump (> 1 px) or unknown."""
    g = np.where(np.isfinite(gt), gt, 0.0).astype(np.float32)
    jump = ~np.isfinite(gt)
    dx, dy = np.abs(np.diff(g, axis=1)) > 1, np.abs(np.diff(g, axis=0)) > 1
    jump[:, 1:] |= dx
    jump[:, :-1] |= dx
    jump[1:] |= dy
    jump[:-1] |= dy
    dist = cv2.distanceTransform((~jump).astype(np.uint8), cv2.DIST_L2, 5)
    return dist[uv[:, 1].astype(int), uv[:, 0].astype(int)] <= within


def _row_offset(left: np.ndarray, right: np.ndarray, uv: np.ndarray, d_gt: np.ndarray) -> float:
    """Median vertical offset of the right rows (px): the refinement's vertical parameter, started at the
    true disparity (plain 15x15 window, shift, slopes and offset free), where it fits (NCC > 0.9)."""
    gl, gr = (cv2.cvtColor(im, cv2.COLOR_BGR2GRAY).astype(np.float32) for im in (left, right))
    r = 7
    weights = np.full((uv.shape[0], (2 * r + 1) ** 2), 1.0 / (2 * r + 1) ** 2)
    _, ncc, conv, params = _refine_robust(gl, gr, None, uv, -d_gt, weights, r, 8, robust=0.0, with_params=True)
    fits = conv & (ncc > 0.9)
    return float(np.median(params[fits, 3])) if fits.any() else float("nan")


def _histogram(values: np.ndarray, bins: np.ndarray) -> str:
    counts, _ = np.histogram(values, bins)
    return " ".join(f"[{a:g},{b:g}):{c}" for a, b, c in zip(bins[:-1], bins[1:], counts) if c)


def diagnose(data_dir: Path, n_points: int, seed: int, texture: float, options: dict) -> int:
    scenes = sorted(p for p in data_dir.iterdir() if (p / "disp0GT.pfm").is_file())
    if not scenes:
        print(f"{data_dir}: no Middlebury scene folders (im0.png, disp0GT.pfm, ...)", file=sys.stderr)
        return 2
    print(f"diagnosis of match_points(**{options}) on {n_points} points per scene (seed {seed})")
    pooled = {k: [] for k in ("err", "d", "d_gt", "near")}
    for scene in scenes:
        left, right, gt, rig, uv = _scene_points(scene, n_points, seed, texture)
        cal = read_calib(scene / "calib.txt")
        d_gt = gt[uv[:, 1].astype(int), uv[:, 0].astype(int)].astype(np.float64)
        res = StereoMatcher(rig, **options).match_detailed(left, right, uv)
        z_gt = rig.K1[0, 0] * rig.baseline / (d_gt + cal["doffs"])
        err = np.abs(triangulate(uv, res.right_uv, rig)[:, 2] - z_gt) / z_gt
        near = _near_jump(gt, uv)
        for k, v in (("err", err), ("d", res.disparity), ("d_gt", d_gt), ("near", near)):
            pooled[k].append(v)
        _report(scene.name, err, res.disparity, d_gt, near)
        print(f"    rows: the right image's rows are offset by {_row_offset(left, right, uv, d_gt):+.2f} px "
              f"(calib.txt dyavg {cal.get('dyavg', float('nan')):.3f})")
    _report("all scenes", *(np.concatenate(pooled[k]) for k in ("err", "d", "d_gt", "near")))
    return 0


def _report(name: str, err: np.ndarray, d: np.ndarray, d_gt: np.ndarray, near: np.ndarray) -> None:
    e = d - d_gt
    matched = np.isfinite(err)
    good, wrong = matched & (err <= 0.01), matched & (err > 0.05)
    mid = matched & ~good & ~wrong
    print(f"== {name}: matched {matched.mean():.3f}, within 1 % {good.mean():.3f}, wrong {wrong.mean():.3f}; "
          f"1-5 %: {mid.mean():.3f}")
    print(f"    median d_est - d_true {np.median(e[matched]):+.3f} px, median |.| {np.median(np.abs(e[matched])):.3f} px")
    print(f"    1-5 % matches, d_est - d_true (px): {_histogram(e[mid], _ERROR_BINS)}")
    frac = np.histogram(np.mod(d[matched], 1.0), np.linspace(0, 1, 11))[0]
    print(f"    fractional part of d_est, tenths: {frac.tolist()}")
    close = matched & (np.abs(e) < 0.5)
    fb = np.minimum((np.mod(d_gt[close], 1.0) * 10).astype(int), 9)
    saw = [np.mean(e[close][fb == i]) if np.any(fb == i) else np.nan for i in range(10)]
    print(f"    mean d_est - d_true (|.| < 0.5 px) by tenth of d_true's fraction: {np.round(saw, 3).tolist()}")
    print(f"    within 3 px of a depth jump: all points {near.mean():.2f}, within 1 % {near[good].mean():.2f}, "
          f"1-5 % {near[mid].mean() if mid.any() else np.nan:.2f}, wrong {near[wrong].mean() if wrong.any() else np.nan:.2f}, "
          f"refused {near[~matched].mean() if (~matched).any() else np.nan:.2f}")


def _diagnose_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description="where polenet's Middlebury matches lose the within-1 % fraction")
    ap.add_argument("data_dir", type=Path)
    ap.add_argument("--diagnose", action="store_true")
    ap.add_argument("--points", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--texture", type=float, default=4.0)
    ap.add_argument("--options", type=json.loads, default={}, help="StereoMatcher keyword arguments, as JSON")
    return ap


def _cli(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if "--diagnose" not in argv:
        if "-h" in argv or "--help" in argv:  # the benchmark's own help follows; say the other mode exists
            print("with --diagnose: " + _diagnose_parser().format_usage())
        return main(argv)
    args = _diagnose_parser().parse_args(argv)
    if not args.data_dir.is_dir():
        print(f"{args.data_dir}: not a folder", file=sys.stderr)
        return 2
    return diagnose(args.data_dir, args.points, args.seed, args.texture, args.options)


if __name__ == "__main__":
    sys.exit(_cli())
