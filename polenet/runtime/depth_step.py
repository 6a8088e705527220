"""The depth step: a pole stands in front of what is behind it.

A segment's colour and shape say "pole-like"; a stereo pair can say more: a pole is a free-standing body,
so just beside its two silhouette edges the scene is farther away than the pole itself (a wall, a
building, the street behind it), while a strip of a wall, a window frame or a building's corner that the
colour mask cut out lies at the depth of its surroundings on at least one side. The cue is geometric,
measured by matching, and does not depend on how a renderer or a camera paints the pole: it holds where
the colour classifier is least sure (a grey pole before a grey wall in dim light).

:func:`depth_step` samples rows of a left segment, matches (normalised correlation along the epipolar
line, :func:`polenet.runtime.pole.match_along_epipolar`) a point on the pole's image axis and a point
beyond each silhouette edge (half a pole width plus the window), triangulates them, and returns for each
side the relative step ``1 - Z_pole / Z_side`` (the median over the rows that matched): 0 for a
background at the pole's own depth, 0.5 for one twice as far, towards 1 for a far one; negative when the
side is nearer than the pole. Sky and other flat backgrounds do not match: that side is unmeasured.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from polenet.runtime.pole import PoleSegment2D, match_along_epipolar
from polenet.stereo.rig import StereoRig

__all__ = ["DepthStep", "depth_step"]

DEPTH_STEP_ROWS = 9          # rows sampled between 15 % and 85 % of the segment's height
_MIN_ROWS = 2                # a side (or the pole) needs this many matched rows
_HALF_WINDOW = 7             # 15 x 15 correlation windows beside the pole
_MIN_NCC = 0.5               # a weaker best correlation is no match
_MIN_MARGIN = 0.03           # ... nor one whose second peak (3 px or more away) comes this close
_NEAR_M = 1.0                # nearest depth searched, metres (cut so that the search stays <= 350 px)
_FAR_M = 1000.0              # farthest depth searched, metres
_MAX_SEARCH_PX = 350.0


class DepthStep(NamedTuple):
    """What :func:`depth_step` measures."""

    left: float | None       #: relative step ``1 - Z_pole / Z_side`` beside the left edge, or None
    right: float | None      #: the same beside the right edge
    pole_depth_m: float | None  #: the pole's depth used (given, or from the matches on its axis)

    @property
    def sides(self) -> int:
        """How many sides were measured (0, 1 or 2)."""
        return int(self.left is not None) + int(self.right is not None)

    @property
    def step(self) -> float | None:
        """The smaller measured side's step (a pole is in front on both sides), or None."""
        vals = [v for v in (self.left, self.right) if v is not None]
        return min(vals) if vals else None


_NONE = DepthStep(None, None, None)


def depth_step(seg: PoleSegment2D, left_image: np.ndarray, right_image: np.ndarray, rig: StereoRig,
               pole_depth_m: float | None = None) -> DepthStep:
    """The depth step beside a left segment's two silhouette edges (module doc).

    Args:
        seg: the left segment, with both edge lines (else nothing is measured).
        left_image, right_image: the pair, grey or BGR, uint8 or uint16 (only the crops read are made
            grey).
        rig: the stereo rig.
        pole_depth_m: the pole's depth at its centroid when the pair measured it; ``None``: from
            matches on its image axis.

    Returns:
        a :class:`DepthStep` (sides ``None`` where fewer than two rows matched).
    """
    if not seg.has_edges:
        return _NONE
    w_img, h_img = rig.image_size
    y0, y1 = float(seg.bbox[1]), float(seg.bbox[3] - 1)
    if y1 - y0 < 4 * _HALF_WINDOW:
        return _NONE
    vs = np.linspace(y0 + 0.15 * (y1 - y0), y1 - 0.15 * (y1 - y0), DEPTH_STEP_ROWS)
    le = np.array([seg.left_edge.u_at(v) for v in vs])
    re_ = np.array([seg.right_edge.u_at(v) for v in vs])
    width = float(np.median(re_ - le))
    if not (width > 1.0 and np.all(np.isfinite(le)) and np.all(np.isfinite(re_))):
        return _NONE
    off = 0.5 * width + _HALF_WINDOW + 1.0
    fb = rig.focal_px * rig.baseline
    near = max(_NEAR_M, fb / _MAX_SEARCH_PX)

    def depths(us: np.ndarray, half_w: int, lo: float, hi: float) -> np.ndarray:
        uv = np.stack([us, vs], 1)
        inside = (us >= half_w + 1) & (us < w_img - half_w - 2) & (vs >= _HALF_WINDOW + 1) & (vs < h_img - _HALF_WINDOW - 2)
        z = np.full(len(us), np.nan)
        if inside.any():
            from polenet.stereo import triangulate

            ruv = match_along_epipolar(uv[inside], left_image, right_image, rig, lo, hi, _HALF_WINDOW, half_w,
                                       _MIN_NCC, _MIN_MARGIN)
            ok = np.all(np.isfinite(ruv), 1)
            if ok.any():
                X = triangulate(uv[inside][ok], ruv[ok], rig)
                zz = np.full(int(inside.sum()), np.nan)
                zz[ok] = X[:, 2]
                z[inside] = zz
        return z

    def median(z: np.ndarray) -> float | None:
        z = z[np.isfinite(z) & (z > 0)]
        return float(np.median(z)) if len(z) >= _MIN_ROWS else None

    z_pole = pole_depth_m if pole_depth_m is not None and math.isfinite(pole_depth_m) and pole_depth_m > 0 else None
    if z_pole is None:
        half_in = int(np.clip(0.25 * width, 2, _HALF_WINDOW))
        z_pole = median(depths(0.5 * (le + re_), half_in, near, _FAR_M))
        if z_pole is None:
            return _NONE
    steps = []
    for us in (le - off, re_ + off):
        z_side = median(depths(us, _HALF_WINDOW, near, _FAR_M))
        steps.append(None if z_side is None else float(np.clip(1.0 - z_pole / z_side, -1.0, 1.0)))
    return DepthStep(steps[0], steps[1], float(z_pole))
