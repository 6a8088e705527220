"""Benchmark ``polenet.stereo.match_points`` on the Middlebury 2014 scenes, beside OpenCV.

Usage::

    polenet bench matching DATA_DIR   (or: python benchmarks/middlebury_matching.py DATA_DIR)
    python -m polenet.stereo.middlebury_bench DATA_DIR [--points 2000] [--seed 0] [--json OUT.json]

``DATA_DIR`` holds one folder per scene with ``im0.png``, ``im1.png``, ``calib.txt``, ``disp0GT.pfm``
and ``mask0nocc.png`` (e.g. ``../shared/data/middlebury``).

Points: in each scene, ``--points`` left pixels drawn at random (seeded) among the pixels that are
  * not occluded (``mask0nocc == 255``) and have a finite ground-truth disparity, and
  * **textured**: the grey-level standard deviation of the 11x11 window around the pixel is at least
    ``--texture`` grey levels (default 4.0 of 255; grey = OpenCV's BGR2GRAY of the 8-bit image), and
  * at least 20 pixels from the image border (so every method's window fits).

For each method the matched right pixel gives a depth (polenet: :func:`polenet.stereo.triangulate`
with the scene's rig; SGBM and plain NCC: ``Z = f B / (d + doffs)``), compared with the ground-truth
depth ``f B / (d_gt + doffs)``. Reported, as fractions of **all** sampled points:

  * ``matched``: the method gave a match (not refused, SGBM: a valid disparity),
  * ``within_1pct``: matched and ``|Z - Z_gt| <= 0.01 Z_gt``,
  * ``wrong_5pct``: matched and ``|Z - Z_gt| > 0.05 Z_gt``.

Methods: ``polenet`` (``match_points`` with its defaults: semi-global census aggregation, adaptive
support weights, 11x11, 0.5 m .. inf depth range), ``polenet-range`` (the same with the depth range of
the scene's ``vmin``/``vmax`` disparities, +-2 px), ``polenet-box`` (defaults but ``support="box"``:
plain zero-mean NCC windows in the refinement and the score), ``polenet-row``
(defaults but ``aggregation="none"``: the plain NCC row search, the matcher before aggregation),
``sgbm`` (``cv2.StereoSGBM``, 5x5 blocks, P1/P2 = 8/32 x 3 x 25, uniqueness 10, range from
``ndisp``), ``ncc`` (plain ``cv2.matchTemplate`` TM_CCOEFF_NORMED, 11x11, integer argmax over the
``ndisp`` range, no refusal).
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from polenet.atomic import write_text_atomic
from polenet.stereo import StereoRig, match_points, triangulate

log = logging.getLogger(__name__)
WINDOW = 11
BORDER = 20


def read_pfm(path: Path) -> np.ndarray:
    """A PFM file as (H, W) float32, top row first (PFM stores rows bottom to top)."""
    with open(path, "rb") as fh:
        header = fh.readline().decode("ascii").strip()
        if header not in ("Pf", "PF"):
            raise ValueError(f"{path}: not a PFM file")
        dims = fh.readline().decode("ascii").split()
        while not dims:
            dims = fh.readline().decode("ascii").split()
        w, h = int(dims[0]), int(dims[1])
        scale = float(fh.readline().decode("ascii").strip())
        data = np.fromfile(fh, dtype="<f4" if scale < 0 else ">f4")
    channels = 3 if header == "PF" else 1
    img = data.reshape(h, w, channels) if channels == 3 else data.reshape(h, w)
    return np.ascontiguousarray(np.flipud(img)).astype(np.float32)


def read_calib(path: Path) -> dict[str, float]:
    values = {}
    for line in path.read_text().splitlines():
        if "=" in line:
            k, _, v = line.partition("=")
            try:
                values[k.strip()] = float(v.strip())
            except ValueError:
                pass
    return values


def local_std(gray: np.ndarray, win: int) -> np.ndarray:
    g = gray.astype(np.float64)
    mu = cv2.blur(g, (win, win))
    return np.sqrt(np.maximum(cv2.blur(g * g, (win, win)) - mu * mu, 0.0))


def score(z: np.ndarray, z_gt: np.ndarray) -> dict[str, float]:
    err = np.abs(z - z_gt) / z_gt
    matched = np.isfinite(err)
    return {
        "matched": float(matched.mean()),
        "within_1pct": float((matched & (err <= 0.01)).mean()),
        "wrong_5pct": float((matched & (err > 0.05)).mean()),
    }


def run_scene(scene: Path, n_points: int, seed: int, texture: float) -> dict:
    left = cv2.imread(str(scene / "im0.png"), cv2.IMREAD_COLOR)
    right = cv2.imread(str(scene / "im1.png"), cv2.IMREAD_COLOR)
    gt = read_pfm(scene / "disp0GT.pfm")
    nocc = cv2.imread(str(scene / "mask0nocc.png"), cv2.IMREAD_GRAYSCALE)
    cal = read_calib(scene / "calib.txt")
    h, w = left.shape[:2]
    rig = StereoRig.from_middlebury(scene / "calib.txt", image_size=(w, h))
    f, doffs, base_m = rig.K1[0, 0], cal["doffs"], rig.baseline
    gray_l = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY)
    gray_r = cv2.cvtColor(right, cv2.COLOR_BGR2GRAY)
    usable = (nocc == 255) & np.isfinite(gt) & (local_std(gray_l, WINDOW) >= texture)
    usable[:BORDER] = usable[-BORDER:] = False
    usable[:, :BORDER] = usable[:, -BORDER:] = False
    vs, us = np.nonzero(usable)
    rng = np.random.default_rng(seed)
    pick = rng.choice(us.size, size=min(n_points, us.size), replace=False)
    us, vs = us[pick], vs[pick]
    uv = np.stack([us, vs], axis=1).astype(np.float64)
    d_gt = gt[vs, us].astype(np.float64)
    z_gt = f * base_m / (d_gt + doffs)
    vmin, vmax = cal.get("vmin", 0.0), cal.get("vmax", cal.get("ndisp", 64))
    ndisp = int(cal.get("ndisp", 64))
    out = {"scene": scene.name, "size": [w, h], "points": int(uv.shape[0]),
           "textured_fraction_of_nocc": float(usable.sum() / max(((nocc == 255) & np.isfinite(gt)).sum(), 1))}

    t0 = time.perf_counter()
    right_uv, _ = match_points(left, right, uv, rig)  # BGR in: colour support weights
    out["polenet_seconds"] = time.perf_counter() - t0
    out["polenet"] = score(triangulate(uv, right_uv, rig)[:, 2], z_gt)

    zmin = f * base_m / (vmax + doffs + 2)
    zmax = f * base_m / max(vmin + doffs - 2, 1e-3)
    right_uv, _ = match_points(left, right, uv, rig, min_depth=zmin, max_depth=zmax)
    out["polenet-range"] = score(triangulate(uv, right_uv, rig)[:, 2], z_gt)

    right_uv, _ = match_points(left, right, uv, rig, support="box")
    out["polenet-box"] = score(triangulate(uv, right_uv, rig)[:, 2], z_gt)

    t0 = time.perf_counter()
    right_uv, _ = match_points(left, right, uv, rig, aggregation="none")
    out["polenet_row_seconds"] = time.perf_counter() - t0
    out["polenet-row"] = score(triangulate(uv, right_uv, rig)[:, 2], z_gt)

    num = int(math.ceil(ndisp / 16.0) * 16)
    block = 5
    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=num, blockSize=block, P1=8 * 3 * block**2,
                                 P2=32 * 3 * block**2, disp12MaxDiff=1, uniquenessRatio=10,
                                 speckleWindowSize=100, speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM)
    d = sgbm.compute(left, right).astype(np.float64) / 16.0
    ds = d[vs, us]
    ds[ds < 0] = np.nan
    out["sgbm"] = score(f * base_m / (ds + doffs), z_gt)

    r = WINDOW // 2
    dn = np.full(uv.shape[0], np.nan)
    for i, (u, v) in enumerate(zip(us, vs)):
        tpl = gray_l[v - r:v + r + 1, u - r:u + r + 1]
        a = max(u - ndisp - r, 0)
        strip = gray_r[v - r:v + r + 1, a:u + r + 1]
        res = cv2.matchTemplate(strip, tpl, cv2.TM_CCOEFF_NORMED).reshape(-1)
        dn[i] = u - (a + r + int(np.argmax(res)))
    out["ncc"] = score(f * base_m / (dn + doffs), z_gt)
    return out


METHODS = ("polenet", "polenet-range", "polenet-box", "polenet-row", "sgbm", "ncc")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data_dir", type=Path, help="folder of Middlebury scene folders")
    ap.add_argument("--points", type=int, default=2000, help="points sampled per scene (default 2000)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--texture", type=float, default=4.0, help="min grey std of the 11x11 window (default 4)")
    ap.add_argument("--json", type=Path, default=Path("middlebury_matching.json"), help="where to write results")
    args = ap.parse_args(argv)
    if not args.data_dir.is_dir():
        print(f"{args.data_dir}: not a folder", file=sys.stderr)
        return 2
    scenes = sorted(p for p in args.data_dir.iterdir() if (p / "disp0GT.pfm").is_file())
    if not scenes:
        print(f"{args.data_dir}: no Middlebury scene folders (im0.png, disp0GT.pfm, ...)", file=sys.stderr)
        return 2
    rows = [run_scene(s, args.points, args.seed, args.texture) for s in scenes]
    total = {m: {k: float(np.mean([r[m][k] for r in rows])) for k in ("matched", "within_1pct", "wrong_5pct")}
             for m in METHODS}
    head = f"{'scene':<12}" + "".join(f"{m:>24}" for m in METHODS) + f"{'polenet s':>11}"
    print(f"fractions of sampled points: matched / within 1 % / wrong > 5 %  (texture >= {args.texture})")
    print(head)
    for r in rows + [{"scene": "mean", **total}]:
        print(f"{r['scene']:<12}" + "".join(
            f"{r[m]['matched']:>8.3f}{r[m]['within_1pct']:>8.3f}{r[m]['wrong_5pct']:>8.3f}" for m in METHODS)
            + (f"{r['polenet_seconds']:>11.2f}" if "polenet_seconds" in r else ""))
    doc = {"args": {"points": args.points, "seed": args.seed, "texture": args.texture, "window": WINDOW},
           "scenes": rows, "mean": total}
    write_text_atomic(args.json, json.dumps(doc, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
