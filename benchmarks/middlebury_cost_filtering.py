"""Is a better integer match at depth edges to be had from cost-volume filtering? (issue 2, a trial)

On the Middlebury benchmark's points (``benchmarks/middlebury_matching.py``'s sampling, seed and count
as given), the share whose disparity lies within 1 px of the ground truth for

- ``census``: winner-take-all over the scene's ``ndisp`` of the matcher's own 9x7 census cost (the same
  0.7 px pre-blur), no aggregation;
- ``gf r=R eps=E``: the same cost volume filtered slice by slice by the colour guided filter (He et al.
  2010) with the left image as guide, winner-take-all: Hosni et al.'s (2013) fast cost-volume filtering,
  an edge-aware aggregation that keeps the support on the point's own side of a depth edge;
- ``polenet``: ``StereoMatcher`` with every refusal off (its semi-global aggregation and sub-pixel
  refinement: what its integer choice allows at most; docs/stereo.md, the ceiling without refusals).

The dense volume costs seconds per scene, so this is a measurement, not a matcher option.

    python benchmarks/middlebury_cost_filtering.py ../shared/data/middlebury --points 500 --seed 1
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from middlebury_matching import _scene_points  # noqa: E402

from polenet.stereo import StereoMatcher  # noqa: E402
from polenet.stereo.match import _CENSUS_HALF, _census  # noqa: E402
from polenet.stereo.middlebury_bench import read_calib  # noqa: E402

REFUSALS_OFF = dict(min_score=-1.0, max_ambiguity=1.0, lr_tolerance=1e9, lr_subpixel=float("inf"), min_margin=-10.0)


def _box(a: np.ndarray, r: int) -> np.ndarray:
    return cv2.boxFilter(a, -1, (2 * r + 1, 2 * r + 1), normalize=True, borderType=cv2.BORDER_REFLECT)


class GuidedFilter:
    """He et al.'s guided filter with a colour guide ``I`` (H, W, 3) float32 in [0, 1]."""

    def __init__(self, I: np.ndarray, r: int, eps: float):
        self.I, self.r = I, r
        self.mI = [_box(I[..., c], r) for c in range(3)]
        cov = np.empty(I.shape[:2] + (3, 3), np.float32)
        for i in range(3):
            for j in range(i, 3):
                cov[..., i, j] = cov[..., j, i] = _box(I[..., i] * I[..., j], r) - self.mI[i] * self.mI[j]
        self.inv = np.linalg.inv(cov + np.float32(eps) * np.eye(3, dtype=np.float32))

    def __call__(self, p: np.ndarray) -> np.ndarray:
        r, I, mI = self.r, self.I, self.mI
        mp = _box(p, r)
        cov_ip = np.stack([_box(I[..., c] * p, r) - mI[c] * mp for c in range(3)], -1)
        a = np.einsum("hwij,hwj->hwi", self.inv, cov_ip)
        b = mp - sum(a[..., c] * mI[c] for c in range(3))
        return sum(_box(a[..., c], r) * I[..., c] for c in range(3)) + _box(b, r)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data_dir")
    ap.add_argument("--points", type=int, default=500)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--texture", type=float, default=4.0)
    ap.add_argument("--filters", default="9:1e-4,5:1e-4,9:1e-3", help="guided filters as r:eps,...")
    args = ap.parse_args()
    filters = [(int(a), float(b)) for a, b in (f.split(":") for f in args.filters.split(",") if f)]
    names = ["census"] + [f"gf r={r} eps={e:g}" for r, e in filters] + ["polenet"]
    table = {n: [] for n in names}
    rescue: dict[str, list[float]] = {}
    scenes = sorted(p for p in Path(args.data_dir).iterdir() if (p / "calib.txt").is_file())
    if not scenes:
        raise SystemExit(f"{args.data_dir}: no Middlebury scenes (folders with calib.txt)")
    for scene in scenes:
        left, right, gt, rig, uv = _scene_points(scene, args.points, args.seed, args.texture)
        nd = int(read_calib(scene / "calib.txt")["ndisp"])
        h, w = left.shape[:2]
        hw, hh = _CENSUS_HALF
        codes = [_census(cv2.GaussianBlur(cv2.cvtColor(im, cv2.COLOR_BGR2GRAY).astype(np.float32), (0, 0), 0.7),
                         np.arange(h), hw, hh) for im in (left, right)]
        neutral = ((2 * hw + 1) * (2 * hh + 1) - 1) / 2
        u, v = uv[:, 0].astype(np.int64), uv[:, 1].astype(np.int64)
        d_gt = gt[v, u].astype(np.float64)
        guide = left.astype(np.float32) / 255.0
        gfs = [GuidedFilter(guide, r, e) for r, e in filters]
        best = np.full((len(names) - 1, u.size), np.inf)
        arg = np.zeros((len(names) - 1, u.size), np.int64)
        for d in range(nd):
            c = np.full((h, w), neutral, np.float32)
            c[:, d:] = np.bitwise_count(codes[0][:, d:] ^ codes[1][:, :w - d])
            for k, f in enumerate([None] + gfs):
                val = (c if f is None else f(c))[v, u]
                better = val < best[k]
                best[k, better], arg[k, better] = val[better], d
        for k in range(len(names) - 1):
            table[names[k]].append(float(np.mean(np.abs(arg[k] - d_gt) <= 1)))
        res = StereoMatcher(rig, **REFUSALS_OFF).match_detailed(left, right, uv)
        ok = np.abs(uv[:, 0] - res.right_uv[:, 0] - d_gt) <= 1
        table["polenet"].append(float(np.mean(ok)))
        for k in range(1, len(names) - 1):  # how much the filtered cost is right where polenet is not
            rescue.setdefault(names[k], []).append(float(np.mean(~ok & (np.abs(arg[k] - d_gt) <= 1))))
        print(f"{scene.name:11s} " + "  ".join(f"{n} {table[n][-1]:.3f}" for n in names), flush=True)
    print("share of the points within 1 px of the true disparity, mean over scenes: "
          + ", ".join(f"{n} {np.mean(table[n]):.3f}" for n in names))
    print("share of the points polenet misses by more than 1 px that a filtered cost has within 1 px: "
          + ", ".join(f"{n} {np.mean(v):.3f}" for n, v in rescue.items()))


if __name__ == "__main__":
    main()
