"""The pole's 2D segment description and its 3D measurement from a stereo pair (NumPy + OpenCV only).

Frames and units (INTERFACE.md): 3D in metres in the **left camera** frame (x right, y down, z forward);
pixels ``[u, v]`` = ``[column, row]`` of the original (distorted) image, origin at the centre of the
top-left pixel; ``X_right = R @ X_left + T``.

Method (docs/geometry.md has the derivation and the measured errors):

* :func:`describe_segment`: per image row, the outermost boundaries of the longest run of the mask are the
  two silhouette edge points (pixel edges at ``start - 0.5`` and ``end - 0.5``); rows cut by the left or
  right image border are left out; each edge is a robust total-least-squares line; the image axis is the
  mid-line of the two edges.
* :func:`measure_pole` (``method="planes"``, the default): the edge points are undistorted and refitted
  as lines in normalised coordinates; each line back-projects to a plane through its camera's centre
  tangent to the pole. For a right circular cone (a tapered pole) or a cylinder the plane through the
  camera centre and the 3D axis bisects the two tangent planes exactly (mirror symmetry about that
  plane), so the 3D axis is the intersection of the left and the right bisecting planes. ``position`` is
  the point of that axis nearest to the left centroid's ray; the radius there is the mean distance from
  it to the four tangent planes (exact for a cylinder, ``r cos(half-angle)`` for a cone).
* ``method="seeds"``: the seeds' pipeline (centroids triangulated; the diameter from the two edge points
  on the perpendicular through the left centroid, matched in the right image by normalised correlation
  and triangulated). Kept for comparison; it is biased because a silhouette's tangent points are
  different 3D points in the two views.

Covariance: first order, by central differences of the whole estimator, with each edge line's two end
points (top and bottom inlier of the line) moved independently by ``sigma_px`` across the line.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace
from typing import NamedTuple, Sequence

import cv2
import numpy as np

from polenet.spec import PoleSpec
from polenet.stereo.rig import StereoRig

__all__ = [
    "EdgeLine",
    "PoleSegment2D",
    "PoleMeasurement",
    "describe_segment",
    "pair_segments",
    "partner_window",
    "PAIR_DEPTH_RANGE_M",
    "measure_pole",
    "refine_edges",
    "snap_edges",
    "inclination_deg",
]

log = logging.getLogger(__name__)

_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 40, 1e-12)
_MIN_EDGE_POINTS = 8          # fewer inlier rows than this: the edge is not measured
_END_ROWS_FRACTION = 0.03     # rows dropped at each end of a segment (pole top cap, ragged ends)
_HOLE_FRACTION = 0.5  # row gaps up to this fraction of the median run width are inside the silhouette
_OUTLIER_FLOOR_PX = 1.5      # edge points closer than this to their line are never outliers
_MIN_PLANE_ANGLE_DEG = 0.5    # bisecting planes closer than this to parallel: no 3D axis
_MIN_DEPTH_M = 0.2
_MAX_DEPTH_M = 200.0
_SNAP_RADIUS_AGREEMENT = 0.15  # snapped silhouettes: left and right cameras' radii within this fraction
_MIXED_SNAP = True  # a measurement that fails the gate is retried with the edges snapped in either view
_TILTED_SNAP = True  # ... and then with outlines at an angle to the masks' edges (snap_edges(tilted=True))
_GATE_SIGMAS = 0.0  # the diameter gate's margin beyond the spec's range, in standard deviations of the
                    # diameter measured from edges with sigma_px noise (diameter_sigma). 0, the bare range:
                    # 3 and 5 were measured on the validation sets and admitted about a false pole
                    # (segments at 15-30 m among them, whose sigma is centimetres) for each pole they recovered
                    # (benchmarks/diameter_gate.py, docs/geometry.md)


# ----------------------------------------------------------------------------------------------- 2D
@dataclass(frozen=True)
class EdgeLine:
    """One silhouette edge of a segment, a straight line in pixels of the original image.

    Attributes:
        line: (3,) float64 homogeneous line ``a u + b v + c = 0`` with ``a^2 + b^2 = 1``, pixels.
        points: (M, 2) float64 inlier edge points ``[u, v]`` (pixel boundaries, distorted image).
        side: ``"left"`` or ``"right"``: which side of the segment (smaller or larger ``u``).
        rms_px: RMS distance of the inliers from the line, pixels.
    """

    line: np.ndarray
    points: np.ndarray = field(repr=False)
    side: str
    rms_px: float

    def u_at(self, v: float) -> float:
        """Column of the line at row ``v`` (pixels)."""
        a, b, c = self.line
        return float(-(b * v + c) / a) if abs(a) > 1e-12 else float("nan")


@dataclass(frozen=True)
class PoleSegment2D:
    """A pole segment in one image, described for the geometry.

    Attributes:
        bbox: ``(x0, y0, x1, y1)`` int pixels, inclusive-exclusive.
        centroid: (2,) float64 ``[u, v]`` mean of the mask's pixel centres.
        area: pixel count.
        axis_angle_deg: the image axis' angle from the image horizontal in [0, 180), measured in image
            coordinates (u right, v down, as ``cv2.moments`` / ``cv2.fitLine``): 90 is vertical, an axis
            whose top leans to the right has an angle above 90.
        axis_point: (2,) float64 a point of the image axis (the centroid projected onto it), pixels.
        axis_direction: (2,) float64 unit direction of the image axis pointing up (negative ``v``).
        left_edge, right_edge: the two silhouette edges, or ``None`` where too few rows show them
            (the segment is cut by the image border or is too short).
        image_size: ``(width, height)`` of the image the mask came from.
        touches_border: True when the mask reaches the left or right image border (some rows cut).
        mask: (H, W) bool, the segment (kept for the seeds' diameter method).
    """

    bbox: tuple[int, int, int, int]
    centroid: np.ndarray
    area: int
    axis_angle_deg: float
    axis_point: np.ndarray
    axis_direction: np.ndarray
    left_edge: EdgeLine | None
    right_edge: EdgeLine | None
    image_size: tuple[int, int]
    touches_border: bool
    mask: np.ndarray | None = field(default=None, repr=False, compare=False)
    #: the other edge hypothesis (with or without holes bridged, see describe_segment), tried by
    #: measure_pole when this one fails the pole spec's diameter gate
    alternative: "PoleSegment2D | None" = field(default=None, repr=False, compare=False)

    @property
    def has_edges(self) -> bool:
        """Both silhouette edges were measured."""
        return self.left_edge is not None and self.right_edge is not None

    def width_px(self, v: float | None = None) -> float | None:
        """Horizontal width between the two edge lines at row ``v`` (default: the centroid's row)."""
        if not self.has_edges:
            return None
        v = float(self.centroid[1]) if v is None else v
        return self.right_edge.u_at(v) - self.left_edge.u_at(v)

    def to_json(self) -> dict:
        """The ``left``/``right`` view of INTERFACE.md: bbox, centroid, axis_angle_deg."""
        return {
            "bbox": [int(x) for x in self.bbox],
            "centroid": [float(self.centroid[0]), float(self.centroid[1])],
            "axis_angle_deg": float(self.axis_angle_deg),
        }


def _row_runs(mask: np.ndarray, max_gap: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Longest run of each row: rows (R,), start (R,) and end (R,) columns (end exclusive).

    Runs of a row separated by at most ``max_gap`` background pixels count as one run (a hole inside
    the silhouette, e.g. a shadowed strip the per-pixel network left out, must not move its edge).
    """
    padded = np.zeros((mask.shape[0], mask.shape[1] + 2), np.int8)
    padded[:, 1:-1] = mask
    diff = np.diff(padded, axis=1)
    sr, sc = np.nonzero(diff == 1)
    er, ec = np.nonzero(diff == -1)  # row-major order: the k-th start pairs with the k-th end
    if sr.size == 0:
        return sr, sc, ec
    if max_gap > 0 and sr.size > 1:
        new = np.r_[True, (sr[1:] != sr[:-1]) | (sc[1:] - ec[:-1] > max_gap)]
        first = np.flatnonzero(new)
        last = np.r_[first[1:] - 1, sr.size - 1]
        sr, sc, ec = sr[first], sc[first], ec[last]
    length = ec - sc
    order = np.lexsort((-length, sr))
    rows_sorted = sr[order]
    first = np.r_[True, rows_sorted[1:] != rows_sorted[:-1]]
    pick = order[first]
    return sr[pick], sc[pick], ec[pick]


def _median(x: np.ndarray) -> float:
    """``np.median`` of a 1D float array, the same value, without its wrapper's overhead (small arrays)."""
    n = x.size
    k = n // 2
    if n % 2:
        return float(np.partition(x, k)[k])
    part = np.partition(x, [k - 1, k])
    return float((part[k - 1] + part[k]) / 2.0)


def _median3(x: np.ndarray) -> np.ndarray:
    """The median of each row of an (N, 3) array: ``np.median(x, 1)``'s values, without a sort."""
    a, b, c = x[:, 0], x[:, 1], x[:, 2]
    return np.maximum(np.minimum(a, b), np.minimum(np.maximum(a, b), c))


def _fit_line_tls(points: np.ndarray, floor: float, iterations: int = 4
                  ) -> tuple[np.ndarray, np.ndarray, float] | None:
    """Robust total-least-squares line through (M, 2) points: (line (3,), inlier mask (M,), rms).

    Points farther than ``max(3 x 1.4826 x MAD, floor)`` from the line are dropped and the line refitted.
    """
    keep = np.ones(len(points), bool)
    line = None
    x, y = points[:, 0], points[:, 1]
    for _ in range(iterations):
        if np.count_nonzero(keep) < 2:
            return None
        px, py = x[keep], y[keep]
        mx, my = px.mean(), py.mean()
        dx, dy = px - mx, py - my
        # the line's normal: the scatter matrix's eigenvector of the smaller eigenvalue, in closed form
        # (the larger one's direction is at 0.5 atan2(2 sxy, sxx - syy)); several times faster than an
        # SVD of the centred points, the same line to 1e-12 and the same inliers (the normal's sign may
        # differ from the SVD's; nothing downstream depends on it)
        theta = 0.5 * math.atan2(2.0 * float(dx @ dy), float(dx @ dx) - float(dy @ dy))
        n0, n1 = -math.sin(theta), math.cos(theta)
        line = np.array([n0, n1, -(n0 * mx + n1 * my)])
        r = np.abs(x * n0 + y * n1 + line[2])
        mad = _median(r[keep])
        new_keep = r <= max(3.0 * 1.4826 * mad, floor)
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
    r = points[keep] @ line[:2] + line[2]
    return line, keep, float(np.sqrt(np.mean(r**2))) if keep.any() else float("nan")


def _silhouette_edges(runs: tuple[np.ndarray, np.ndarray, np.ndarray], bbox: tuple[int, int, int, int],
                      w: int, h: int) -> tuple[EdgeLine | None, EdgeLine | None, bool]:
    """Left and right silhouette edge lines fitted to the ends of the rows' runs (``None`` where fewer
    than the minimum rows show an edge uncut), and whether a run touches the image border."""
    rows, start, end = runs
    touches = bool((start == 0).any() or (end == w).any())
    # drop the ragged ends (the pole's top cap, a cut base) unless the segment is cut by the image there
    n_end = max(2, int(round(_END_ROWS_FRACTION * (bbox[3] - bbox[1]))))
    inner = np.ones(rows.size, bool)
    if bbox[1] > 0:
        inner &= rows >= bbox[1] + n_end
    if bbox[3] < h:
        inner &= rows < bbox[3] - n_end
    edges: dict[str, EdgeLine | None] = {}
    for side, cols, cut in (("left", start - 0.5, start == 0), ("right", end - 0.5, end == w)):
        sel = inner & ~cut
        edges[side] = None
        if sel.sum() >= _MIN_EDGE_POINTS:
            pts = np.stack([cols[sel], rows[sel].astype(np.float64)], 1)
            fit = _fit_line_tls(pts, _OUTLIER_FLOOR_PX)
            if fit is not None and fit[1].sum() >= _MIN_EDGE_POINTS and abs(fit[0][0]) > 0.2:
                line = fit[0] / math.hypot(fit[0][0], fit[0][1])
                edges[side] = EdgeLine(line, pts[fit[1]], side, fit[2])
    return edges["left"], edges["right"], touches


def _pixels(m: np.ndarray, bbox: tuple[int, int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of a mask's pixels, found within its bounding box (image coordinates)."""
    vs, us = np.nonzero(m[bbox[1]:bbox[3], bbox[0]:bbox[2]])
    return vs + bbox[1], us + bbox[0]


def describe_segment(mask: np.ndarray) -> PoleSegment2D:
    """Describe a pole segment: bbox, centroid, image axis and its two silhouette edge lines.

    Args:
        mask: (H, W) bool or integer array, non-zero on the segment (one connected pole segment).

    Returns:
        The :class:`PoleSegment2D`. Edges are ``None`` where fewer than 8 rows show them uncut.

    Raises:
        ValueError: the mask is not 2D or is empty.
    """
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"mask must be (H, W), got shape {mask.shape}")
    m = mask != 0
    rows_any, cols_any = np.flatnonzero(m.any(1)), np.flatnonzero(m.any(0))
    if rows_any.size == 0:
        raise ValueError("mask is empty")
    h, w = m.shape
    bbox = (int(cols_any[0]), int(rows_any[0]), int(cols_any[-1]) + 1, int(rows_any[-1]) + 1)
    vs, us = _pixels(m, bbox)
    centroid = np.array([us.mean(), vs.mean()], dtype=np.float64)
    crop = m[bbox[1]:bbox[3], bbox[0]:bbox[2]]  # the work is on the bounding box, in image coordinates

    def runs_of(max_gap: float = 0.0):
        r, a, b = _row_runs(crop, max_gap)
        return r + bbox[1], a + bbox[0], b + bbox[0]

    runs = runs_of()
    plain = _silhouette_edges(runs, bbox, w, h)
    seg = _segment_from_edges(m, vs, us, bbox, centroid, *plain)
    # a hole inside the silhouette (a shadowed strip the per-pixel network left out) moves the longest
    # run's end; bridging gaps narrower than half the typical width fixes that, but it also joins a
    # same-coloured background piece to the pole. The edges that fit straighter come first; the other
    # hypothesis rides along for measure_pole's diameter gate.
    bridged = _silhouette_edges(runs_of(_HOLE_FRACTION * float(np.median(runs[2] - runs[1]))), bbox, w, h)
    if any(e is None for e in (*plain[:2], *bridged[:2])) or all(
            np.array_equal(a.points, b.points) for a, b in zip(plain[:2], bridged[:2])):
        return seg
    alt = _segment_from_edges(m, vs, us, bbox, centroid, *bridged)
    if bridged[0].rms_px + bridged[1].rms_px < plain[0].rms_px + plain[1].rms_px:
        return replace(alt, alternative=seg)
    return replace(seg, alternative=alt)


def _segment_from_edges(m: np.ndarray, vs: np.ndarray, us: np.ndarray, bbox: tuple[int, int, int, int],
                        centroid: np.ndarray, le: EdgeLine | None, re_: EdgeLine | None, touches: bool
                        ) -> PoleSegment2D:
    """The :class:`PoleSegment2D` of a mask given its silhouette edges (image axis from them)."""
    h, w = m.shape
    if le is not None and re_ is not None:
        # mid-line of the two edges: points halfway between them at two rows
        v_top, v_bot = float(bbox[1]), float(bbox[3] - 1)
        p_top = np.array([(le.u_at(v_top) + re_.u_at(v_top)) / 2, v_top])
        p_bot = np.array([(le.u_at(v_bot) + re_.u_at(v_bot)) / 2, v_bot])
        direction = p_top - p_bot
        direction /= np.linalg.norm(direction)
        anchor = p_bot
    else:
        # principal axis of the pixels (cut silhouettes: 2D description only)
        cov = np.cov(np.stack([us, vs]).astype(np.float64)) if vs.size > 1 else np.eye(2)
        evals, evecs = np.linalg.eigh(cov)
        direction = evecs[:, -1]
        anchor = centroid
    if direction[1] > 0 or (direction[1] == 0 and direction[0] < 0):
        direction = -direction
    axis_point = anchor + ((centroid - anchor) @ direction) * direction
    angle = math.degrees(math.atan2(direction[1], direction[0])) % 180.0
    return PoleSegment2D(bbox, centroid, int(vs.size), float(angle), axis_point, direction, le, re_,
                         (w, h), touches, m)


def refine_edges(seg: PoleSegment2D, image: np.ndarray, min_contrast: float = 0.04) -> PoleSegment2D:
    """Sub-pixel silhouette edges from the image's grey levels (area method), lines refitted.

    For each edge point of the mask (row ``v``, pixel boundary ``u_b``), the six pixels straddling it are
    read as a mix of the inside and outside grey levels (medians of three pixels 3-5 px inside and 4-6 px
    outside); the edge lies where the summed inside coverage puts it (``u_b - 3 + sum of outside
    coverage`` on a left edge). Rows whose contrast is below ``min_contrast`` of full scale, or whose
    windows leave the image, keep the mask's boundary. The result is what :func:`measure_pole` uses when
    it is given the images.

    Args:
        seg: from :func:`describe_segment` (with its edges).
        image: (H, W, 3) or (H, W), uint8 or uint16, the image the mask was taken from.
        min_contrast: minimum |inside - outside| as a fraction of the white level.

    Returns:
        a new :class:`PoleSegment2D` with refined ``left_edge``/``right_edge`` (the rest unchanged).
    """
    from polenet.imageio import as_bgr, white_level

    bgr = as_bgr(image)
    h, w = bgr.shape[:2]
    edges = [e for e in (seg.left_edge, seg.right_edge) if e is not None]
    if not edges:
        return seg
    # grey levels of the edges' neighbourhood only (every window below lies within 7 px of an edge
    # point): cvtColor is per pixel, so the crop's values are the whole image's, at a fraction of the cost
    allp = np.concatenate([e.points for e in edges])
    x0 = max(0, int(np.floor(allp[:, 0].min())) - 8)
    x1 = min(w, int(np.ceil(allp[:, 0].max())) + 9)
    y0 = max(0, int(allp[:, 1].min()))
    y1 = min(h, int(allp[:, 1].max()) + 1)
    crop = cv2.cvtColor(bgr[y0:y1, x0:x1], cv2.COLOR_BGR2GRAY).astype(np.float32) / np.float32(white_level(bgr))

    def gray(rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Grey levels at image rows / columns (inside the crop)."""
        return crop[rows - y0, cols - x0]

    new_edges: dict[str, EdgeLine | None] = {}
    for name in ("left_edge", "right_edge"):
        edge = getattr(seg, name)
        new_edges[name] = edge
        if edge is None:
            continue
        pts = edge.points.copy()
        v = pts[:, 1].astype(int)
        b = np.round(pts[:, 0] + 0.5).astype(int)  # first inside (left) / first outside (right) column
        sign = 1 if edge.side == "left" else -1    # +1: inside is towards larger u
        win = b[:, None] + np.arange(-3, 3)[None, :]
        ins = b[:, None] + (np.arange(3, 6) if sign > 0 else -np.arange(4, 7))[None, :]
        out = b[:, None] + (-np.arange(4, 7) if sign > 0 else np.arange(3, 6))[None, :]
        ok = (np.minimum(ins.min(1), out.min(1)) >= 0) & (np.maximum(ins.max(1), out.max(1)) < w)
        ok &= (win.min(1) >= 0) & (win.max(1) < w)
        vv = v[ok]
        lin = _median3(gray(vv[:, None], ins[ok]))
        lout = _median3(gray(vv[:, None], out[ok]))
        contrast = lin - lout
        good = np.abs(contrast) >= min_contrast
        cov = np.clip((gray(vv[:, None], win[ok]) - lout[:, None]) / np.where(good, contrast, 1.0)[:, None], 0, 1)
        u_new = (b[ok] - 3.5) + (np.sum(1 - cov, 1) if sign > 0 else np.sum(cov, 1))
        idx = np.flatnonzero(ok)[good]
        pts[idx, 0] = u_new[good]
        fit = _fit_line_tls(pts, _OUTLIER_FLOOR_PX)
        if fit is None or fit[1].sum() < _MIN_EDGE_POINTS:
            continue
        line = fit[0] / math.hypot(fit[0][0], fit[0][1])
        new_edges[name] = EdgeLine(line, pts[fit[1]], edge.side, fit[2])
    return replace(seg, **new_edges)


def _colour_step(image: np.ndarray) -> callable:
    """A function giving, at rows ``v`` and pixel boundaries ``c`` (between columns ``c - 1`` and ``c``),
    the colour step across it: the largest channel difference between the pixels one further out on
    each side (``c + 1`` and ``c - 2``), as a fraction of the white level, NaN off the image. An edge
    blurred over two or three pixels counts whole, a shading ramp only its slope. Only the pixels asked
    for are read (no full-image conversion)."""
    from polenet.imageio import as_bgr, white_level

    img = image if image.ndim == 3 else np.dstack([image] * 3)
    bgr = as_bgr(img)
    scale = np.float32(1.0 / white_level(bgr))
    w = bgr.shape[1]

    flat = bgr.reshape(-1)  # one 1D gather per side and channel: several times faster than 2D fancy indexing

    def step(v: np.ndarray, c: np.ndarray) -> np.ndarray:
        ok = (c - 2 >= 0) & (c + 1 < w)
        at = 3 * (v * w + np.clip(c, 2, w - 2))  # (off the image: clipped, then NaN)
        big = None
        for ch in range(3):
            d = np.abs(flat[at + (3 + ch)].astype(np.int32) - flat[at + (ch - 6)])
            big = d if big is None else np.maximum(big, d, out=big)
        out = (big * scale).astype(np.float32)  # integer steps, scaled: the same float32 values
        out[~ok] = np.nan
        return out

    return step


def _column_medians(s: np.ndarray) -> np.ndarray:
    """Median of each column of ``s`` over its finite entries (NaN where none): np.nanmedian, faster."""
    srt = np.sort(s, axis=0)  # NaNs sort last
    k = np.isfinite(s).sum(0)
    lo = np.clip((k - 1) // 2, 0, None)
    hi = np.clip(k // 2, 0, None)
    cols = np.arange(s.shape[1])
    med = 0.5 * (srt[lo, cols] + srt[hi, cols])
    med[k == 0] = np.nan
    return med


_SNAP_MAX_ROWS = 160  # rows read per edge (evenly spaced over its inliers): the median needs no more
_TILTED_ROWS = 48     # rows of those a tilted line's median step is read on (snap_edges(tilted=True))


def snap_edges(seg: PoleSegment2D, image: np.ndarray, min_step: float = 0.04, ratio: float = 3.0,
               tilted: bool = False) -> PoleSegment2D | None:
    """Move a silhouette edge that lies on a shading ramp out to the pole's real outline.

    A per-pixel network trained on lit concrete can leave out a pole's shadowed half: its mask then
    ends where the shading gets dark, a gentle ramp, not at the outline, which is a step against the
    background. For each edge, the colour step across lines parallel to the edge line is read in every
    inlier row, from 2 px inside to ``1.5 x`` the segment's width outside, and its median over rows
    taken. When the step at the edge itself is weak and, further out, the first offset whose step is at
    least ``ratio`` times it (and at least ``min_step`` of full scale) is found, the edge moves there
    (per row, to the strongest step within 2 px), and its line is refitted.

    With ``tilted`` the outline may lie at an angle to the mask's edge line (a mask short of it by a few
    pixels at one end and tens at the other): lines from every offset at the first row to every offset
    at the last are scored by their median step, and of those that qualify the nearest (by mean offset,
    then the strongest within 3 px of it) is taken. Slower (offsets squared); :func:`measure_pole` uses
    it only to retry a measurement that failed the diameter gate.

    Returns:
        a new :class:`PoleSegment2D` with the moved edge(s), or ``None`` when neither edge moved.
        Which hypothesis to keep is :func:`measure_pole`'s (the diameter gate); the sub-pixel
        position is :func:`refine_edges`'.
    """
    if not seg.has_edges:
        return None
    width = seg.width_px()
    if width is None or not math.isfinite(width) or width <= 1:
        return None
    step = _colour_step(image)
    d_max = int(math.ceil(1.5 * width)) + 4
    offsets = np.arange(-2, d_max + 1)
    new_edges: dict[str, EdgeLine] = {}
    for name in ("left_edge", "right_edge"):
        edge = getattr(seg, name)
        out_sign = -1 if edge.side == "left" else 1
        a, b, cc = edge.line
        v_all = np.unique(edge.points[:, 1]).astype(int)
        c0_all = np.round(-(b * v_all + cc) / a + 0.5).astype(int)  # boundary nearest the line per row
        sub = (np.linspace(0, v_all.size - 1, _SNAP_MAX_ROWS).round().astype(int)
               if v_all.size > _SNAP_MAX_ROWS else np.arange(v_all.size))
        v, c0 = v_all[sub], c0_all[sub]  # the offset is chosen on at most _SNAP_MAX_ROWS rows
        c = c0[:, None] + out_sign * offsets[None, :]
        s = step(v[:, None], c)
        valid = np.isfinite(s)
        g = _column_medians(s)
        g[valid.mean(0) < 0.6] = np.nan  # offsets that leave the image in most rows
        g0 = np.nanmax(g[:5])  # offsets -2..2: the edge where the mask puts it
        if not np.isfinite(g0):
            continue
        if tilted:
            line_off = _tilted_outline(s, v, v_all, offsets, max(ratio * g0, min_step))
            if line_off is None:
                continue
            centre, g_line, desc = line_off
        else:
            far = np.flatnonzero((offsets >= 4) & np.isfinite(g) & (g >= max(ratio * g0, min_step)))
            if far.size == 0:
                continue
            k = far[0] + int(np.nanargmax(g[far[0]:far[0] + 4]))
            centre, g_line, desc = np.full(v_all.size, int(offsets[k])), float(g[k]), f"{int(offsets[k]):d} px"
        # per row (all of them): the strongest step within 2 px of the chosen line
        band = centre[:, None] + np.arange(-2, 3)[None, :]
        s_band = step(v_all[:, None], c0_all[:, None] + out_sign * band)
        sb = np.where(np.isfinite(s_band), s_band, -1.0)
        best = band[np.arange(band.shape[0]), np.argmax(sb, 1)]
        keep = sb.max(1) >= 0.5 * g_line
        if keep.sum() < _MIN_EDGE_POINTS:
            continue
        cols = (c0_all + out_sign * best)[keep] - 0.5
        pts = np.stack([cols, v_all[keep].astype(np.float64)], 1)
        fit = _fit_line_tls(pts, _OUTLIER_FLOOR_PX)
        if fit is None or fit[1].sum() < _MIN_EDGE_POINTS or abs(fit[0][0]) <= 0.2:
            continue
        line = fit[0] / math.hypot(fit[0][0], fit[0][1])
        new_edges[name] = EdgeLine(line, pts[fit[1]], edge.side, fit[2])
        log.debug("snap_edges: %s edge moved %s out (step %.3f -> %.3f)", edge.side, desc, g0, g_line)
    if not new_edges:
        return None
    le, re_ = new_edges.get("left_edge", seg.left_edge), new_edges.get("right_edge", seg.right_edge)
    if seg.mask is None:
        return replace(seg, left_edge=le, right_edge=re_, alternative=None)
    vs, us = _pixels(seg.mask, seg.bbox)
    return _segment_from_edges(seg.mask, vs, us, seg.bbox, seg.centroid, le, re_, seg.touches_border)


def _tilted_outline(s: np.ndarray, v: np.ndarray, v_all: np.ndarray, offsets: np.ndarray, floor: float
                    ) -> tuple[np.ndarray, float, str] | None:
    """The nearest strong step line across rows ``v``, among lines whose median step (over the rows where
    it is on the image, at least 60 % of them) reaches ``floor`` and whose far end is 4 px or more out;
    ``s`` is (rows, offsets) of steps. Returns its offset at each of the rows ``v_all`` (pixels), its
    median step and a description, or ``None``."""
    span = max(float(v[-1] - v[0]), 1.0)
    rows = (np.linspace(0, v.size - 1, _TILTED_ROWS).round().astype(int) if v.size > _TILTED_ROWS
            else np.arange(v.size))                                  # the line's median needs few rows
    t = (v[rows] - v[0]) / span                                      # (rows,)
    a = np.arange(0, offsets.size, 2)                                # every other offset: the per-row
    n = a.size                                                       # search refines to the pixel
    # column index along each line (a at the first row, b at the last), per row: (n, n, rows)
    idx = np.rint(a[:, None, None] + (a[None, :, None] - a[:, None, None]) * t[None, None, :]).astype(int)
    vals = s[rows[None, None, :], idx]                               # (n, n, rows)
    flat = vals.reshape(n * n, -1).T                                 # (rows, n*n)
    med = _column_medians(flat)
    med[np.isfinite(flat).mean(0) < 0.6] = np.nan
    lo_off, hi_off = np.meshgrid(offsets[a], offsets[a], indexing="ij")
    lo_off, hi_off = lo_off.ravel(), hi_off.ravel()
    ok = np.isfinite(med) & (med >= floor) & (np.maximum(lo_off, hi_off) >= 4)
    if not ok.any():
        return None
    mean_off = 0.5 * (lo_off + hi_off)
    near = ok & (mean_off <= mean_off[ok].min() + 3)
    k = int(np.flatnonzero(near)[np.argmax(med[near])])
    lo, hi = int(lo_off[k]), int(hi_off[k])
    centre = np.rint(lo + (hi - lo) * (v_all - v[0]) / span).astype(int)
    return centre, float(med[k]), f"{lo:d}..{hi:d} px"


# --------------------------------------------------------------------------------------- helpers
def _undistort(uv: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    """(N, 2) distorted pixels -> (N, 2) normalised coordinates (x/z, y/z), iterated to convergence."""
    uv = np.ascontiguousarray(np.asarray(uv, np.float64).reshape(-1, 1, 2))
    return cv2.undistortPoints(uv, K, D, criteria=_UNDISTORT_CRITERIA).reshape(-1, 2)


def image_line_plane(p0: np.ndarray, p1: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray | None:
    """Unit normal of the plane through a camera's centre and the image line through pixels ``p0``, ``p1``
    (undistorted first), or ``None`` when the two rays are parallel."""
    r = np.c_[_undistort(np.stack([p0, p1]), K, D), np.ones(2)]
    m = np.cross(r[0], r[1])
    norm = float(np.linalg.norm(m))
    return m / norm if norm >= 1e-12 else None


def _normalised_line(edge: EdgeLine, K: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Refit an edge in normalised coordinates: (line (3,) with |(a,b)| = 1, end points (2, 2))."""
    pts = _undistort(edge.points, K, D)
    fit = _fit_line_tls(pts, _OUTLIER_FLOOR_PX / float(K[0, 0]))
    if fit is None:
        return None
    line = fit[0] / math.hypot(fit[0][0], fit[0][1])
    inl = pts[fit[1]]
    t = inl @ np.array([-line[1], line[0]])
    ends = inl[[int(np.argmin(t)), int(np.argmax(t))]]
    ends = ends - (ends @ line[:2] + line[2])[:, None] * line[:2]  # onto the line
    return line, ends


def _line_through(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    # the cross product of (p, 1) and (q, 1), written out (np.cross's own arithmetic, without its overhead)
    p0, p1, q0, q1 = float(p[0]), float(p[1]), float(q[0]), float(q[1])
    line = np.array([p1 - q1, q0 - p0, p0 * q1 - p1 * q0])
    return line / math.hypot(line[0], line[1])


def inclination_deg(axis: np.ndarray) -> float:
    """Angle between a unit axis (left camera frame) and the camera's up direction -y, degrees."""
    axis = np.asarray(axis, np.float64)
    return math.degrees(math.acos(max(-1.0, min(1.0, -axis[1] / np.linalg.norm(axis)))))


@dataclass(frozen=True)
class _Cameras:
    K: tuple[np.ndarray, np.ndarray]
    D: tuple[np.ndarray, np.ndarray]
    R: np.ndarray
    T: np.ndarray


def _solve_planes(lines: Sequence[np.ndarray], c_left: np.ndarray, c_right: np.ndarray, cams: _Cameras
                  ) -> dict | None:
    """3D axis, position and radius from the four normalised edge lines (left-l, left-r, right-l, right-r).

    Args:
        lines: four (3,) lines in normalised coordinates, each the image of a plane through its camera
            centre with normal = the line (``n . X = 0`` in that camera's frame).
        c_left, c_right: (3,) homogeneous normalised centroids of the left and right segment (orient the
            tangent planes' normals towards the segment's inside).

    Returns:
        ``position`` (3,), ``axis`` (3,), ``radius``, ``radius_left``, ``radius_right`` and
        ``plane_angle_deg``, or ``None`` when the planes do not give an axis (see :func:`_solve_planes_many`).
    """
    out, ok = _solve_planes_many(np.asarray(lines, np.float64)[None], c_left, c_right, cams)
    if not ok[0]:
        return None
    return {"position": out["position"][0], "axis": out["axis"][0], "radius": float(out["radius"][0]),
            "radius_left": float(out["radius_left"][0]), "radius_right": float(out["radius_right"][0]),
            "plane_angle_deg": float(out["plane_angle_deg"][0])}


def _solve_planes_many(lines: np.ndarray, c_left: np.ndarray, c_right: np.ndarray, cams: _Cameras
                       ) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """:func:`_solve_planes` for ``N`` sets of four lines at once, ``lines`` ``(N, 4, 3)``: arrays of the
    same fields with a leading ``N`` and ``ok`` ``(N,)``, False where a set gives no axis (a bisecting
    plane undefined, the two planes within ``_MIN_PLANE_ANGLE_DEG`` of parallel, or the axis parallel
    to the left centroid's ray); those rows hold NaN or meaningless values."""
    n = lines / np.linalg.norm(lines, axis=-1, keepdims=True)
    c = np.stack([c_left, c_left, c_right, c_right])  # (4, 3)
    n = np.where((n * c).sum(-1, keepdims=True) > 0, n, -n)  # tangent-plane normals towards the inside
    bis_l, bis_r = n[:, 0] - n[:, 1], n[:, 2] - n[:, 3]
    nl, nr = np.linalg.norm(bis_l, axis=-1), np.linalg.norm(bis_r, axis=-1)
    ok = (nl >= 1e-12) & (nr >= 1e-12)
    with np.errstate(divide="ignore", invalid="ignore"):
        bis_l = bis_l / nl[:, None]
        bis_r = bis_r / nr[:, None]
        # right plane n_r . (R X + T) = 0  ->  (R^T n_r) . X = -n_r . T, in the left frame
        nr_left = bis_r @ cams.R
        dr = -(bis_r @ cams.T)
        direction = np.cross(bis_l, nr_left)
        sin_angle = np.linalg.norm(direction, axis=-1)
        ok &= sin_angle >= math.sin(math.radians(_MIN_PLANE_ANGLE_DEG))
        direction = direction / np.where(ok, sin_angle, 1.0)[:, None]
        # a point on both planes: minimum-norm solution of [bis_l; nr_left] X = [0; dr]
        A = np.stack([bis_l, nr_left], 1)  # (N, 2, 3)
        AAT = A @ A.transpose(0, 2, 1)
        AAT[~ok] = np.eye(2)
        rhs = np.stack([np.zeros_like(dr), dr], -1)
        x0 = np.einsum("nij,ni->nj", A, np.linalg.solve(AAT, rhs[..., None])[..., 0])
        # the axis point nearest to the left centroid's ray t * c_left
        ray = c_left / np.linalg.norm(c_left)
        b = direction @ ray
        denom = 1.0 - b * b
        ok &= denom >= 1e-12
        s = (b * (x0 @ ray) - (direction * x0).sum(-1)) / np.where(ok, denom, 1.0)  # parameter along the axis
        position = x0 + s[:, None] * direction
        direction = np.where(direction[:, 1:2] > 0, -direction, direction)
        # radius: distance of the position to each tangent plane (left frame for 0, 1; right frame for 2, 3)
        p_right = position @ cams.R.T + cams.T
        dists = np.abs(np.stack([(n[:, 0] * position).sum(-1), (n[:, 1] * position).sum(-1),
                                 (n[:, 2] * p_right).sum(-1), (n[:, 3] * p_right).sum(-1)], -1))
    return {"position": position, "axis": direction, "radius": dists.mean(-1),
            "radius_left": dists[:, :2].mean(-1), "radius_right": dists[:, 2:].mean(-1),
            "plane_angle_deg": np.degrees(np.arcsin(np.minimum(1.0, sin_angle)))}, ok


# ---------------------------------------------------------------------------------------- pairing
#: the depths (z, metres) a left segment's partner is looked for at (:func:`pair_segments`, :func:`partner_window`)
PAIR_DEPTH_RANGE_M = (0.5, 60.0)


def partner_window(boxes: Sequence[Sequence[float]], rig: StereoRig,
                   depth_range_m: tuple[float, float] = PAIR_DEPTH_RANGE_M) -> tuple[int, int] | None:
    """The right image's columns ``[x0, x1)`` where the partners of left segments can lie.

    Each left box ``(x0, y0, x1, y1)`` (pixels, exclusive ends) is seen at every depth of
    ``depth_range_m``: its four corners' rays, at the near and the far depth, are projected into the right
    image (the rig's full model, distortion included), and the columns they span, cut to the image, are
    the window (the detector widens it by the network's reach). A right segment whose centroid's
    epipolar segment :func:`pair_segments` would accept lies in it (its pixels are those of a pole in
    that depth range). ``None``: no window narrower than the image (a rig that maps a corner behind the
    right camera, or boxes and depths that cover every column).
    """
    w = rig.image_size[0]
    if not len(boxes):
        return None
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    corners = np.concatenate([b[:, [0, 1]], b[:, [2, 1]], b[:, [0, 3]], b[:, [2, 3]]])
    rays = np.c_[_undistort(corners, rig.K1, rig.D1), np.ones(len(corners))]
    pts = np.concatenate([rays * depth_range_m[0], rays * depth_range_m[1]])
    if np.any((pts @ rig.R.T + rig.T.reshape(1, 3))[:, 2] <= 0):
        return None
    proj, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), cv2.Rodrigues(rig.R)[0], rig.T, rig.K2, rig.D2)
    u = proj.reshape(-1, 2)[:, 0]
    if not np.all(np.isfinite(u)):
        return None
    x0 = max(0, int(math.floor(float(u.min()))))
    x1 = min(w, int(math.ceil(float(u.max()))) + 1)
    if x0 <= 0 and x1 >= w:
        return None
    return (x0, max(x1, x0 + 1))


def pair_segments(left_segments: Sequence[PoleSegment2D], right_segments: Sequence[PoleSegment2D],
                  rig: StereoRig, depth_range_m: tuple[float, float] = PAIR_DEPTH_RANGE_M,
                  max_angle_diff_deg: float = 15.0, max_width_ratio: float = 1.6) -> list[int | None]:
    """For each left segment, the index of the right segment showing the same pole, or ``None``.

    A right segment is a candidate when (1) the epipolar line of the left centroid crosses the right
    segment's axis inside the right segment's rows at a point whose triangulated depth is in
    ``depth_range_m`` (positive disparity, in front of both cameras), (2) the image axes differ by less
    than ``max_angle_diff_deg``, and (3) the widths at the matched rows differ by less than a factor
    ``max_width_ratio``. Candidates are assigned greedily by cost (angle and width mismatch, vertical
    offset of the centroids along the epipolar line), each right segment at most once.

    Args:
        left_segments, right_segments: from :func:`describe_segment` on the left and right masks.
        rig: the stereo rig.

    Returns:
        list of the same length as ``left_segments``.
    """
    n_l, n_r = len(left_segments), len(right_segments)
    result: list[int | None] = [None] * n_l
    if n_l == 0 or n_r == 0:
        return result
    z_near, z_far = depth_range_m
    costs = []
    for i, ls in enumerate(left_segments):
        ray = np.r_[_undistort(ls.centroid[None], rig.K1, rig.D1)[0], 1.0]
        pts = np.stack([ray * z_near, ray * z_far])
        proj, _ = cv2.projectPoints(pts, cv2.Rodrigues(rig.R)[0], rig.T, rig.K2, rig.D2)
        a, b = proj.reshape(2, 2)
        w_l = ls.width_px()
        for j, rs in enumerate(right_segments):
            # intersection of the epipolar segment a-b with the right axis line
            p, d = rs.axis_point, rs.axis_direction
            M = np.array([b - a, -d]).T
            if abs(np.linalg.det(M)) < 1e-9:
                continue
            t, s = np.linalg.solve(M, p - a)
            if not (0.0 <= t <= 1.0):
                continue  # outside the depth range (or negative disparity)
            q = a + t * (b - a)
            x0, y0, x1, y1 = rs.bbox
            if not (y0 - 2 <= q[1] <= y1 + 2):
                continue
            da = abs((ls.axis_angle_deg - rs.axis_angle_deg + 90.0) % 180.0 - 90.0)
            if da > max_angle_diff_deg:
                continue
            w_r = rs.width_px(float(q[1]))
            width_cost = 0.0
            if w_l is not None and w_r is not None and w_l > 0 and w_r > 0:
                ratio = max(w_l / w_r, w_r / w_l)
                if ratio > max_width_ratio:
                    continue
                width_cost = ratio - 1.0
            cost = da / max_angle_diff_deg + width_cost + abs(rs.centroid[1] - ls.centroid[1]) / max(
                1.0, float(ls.bbox[3] - ls.bbox[1]))
            costs.append((cost, i, j))
    used: set[int] = set()
    for cost, i, j in sorted(costs):
        if result[i] is None and j not in used:
            result[i] = j
            used.add(j)
    return result


# ----------------------------------------------------------------------------------- measurement
@dataclass
class PoleMeasurement:
    """The 3D pole of INTERFACE.md (fields ``None`` where not measured).

    Attributes:
        left, right: the 2D segments (``right`` is ``None`` for a single photo or an unpaired segment).
        position: (3,) metres, left camera frame: the point of the pole's axis (centre of the
            cross-section) at the height of the left centroid, or ``None``.
        position_cov: (3, 3) m², first-order covariance of ``position`` from ``sigma_px`` edge noise.
        axis: (3,) unit vector along the pole pointing up (negative y), or ``None``.
        axis_cov: (3, 3) first-order covariance of ``axis`` (unit vector, so rank 2), each edge line's
            end points moved by the larger of ``sigma_px`` and that edge's RMS scatter about its line.
        inclination_deg: angle of ``axis`` from the left camera's -y axis, degrees, in [0, 180).
        diameter: metres at the position's height, or ``None``.
        diameter_ok: whether ``diameter`` is inside the spec's [min, max] (``None`` when no diameter).
        method: ``"planes"`` or ``"seeds"``.
        reason: why the 3D fields are ``None`` (empty when measured).
        extra: diagnostics (per-camera radii, angle between the planes, the seeds' numbers).
    """

    left: PoleSegment2D
    right: PoleSegment2D | None
    position: np.ndarray | None = None
    position_cov: np.ndarray | None = None
    axis: np.ndarray | None = None
    axis_cov: np.ndarray | None = None
    inclination_deg: float | None = None
    diameter: float | None = None
    diameter_ok: bool | None = None
    method: str = "planes"
    reason: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def measured(self) -> bool:
        return self.position is not None

    def radii_agree(self, tolerance: float) -> bool:
        """Whether the left and the right camera's radii (``extra``) differ by at most ``tolerance`` of
        the larger: a round pole looks equally wide to both; ``False`` when either is missing."""
        r_l, r_r = self.extra.get("radius_left_m"), self.extra.get("radius_right_m")
        return r_l is not None and r_r is not None and abs(r_l - r_r) <= tolerance * max(r_l, r_r)

    def to_json(self) -> dict:
        """The pole's INTERFACE.md fields (without ``score``), plain JSON values, ``None`` for null."""
        def vec(x):
            return None if x is None else [float(v) for v in np.asarray(x).reshape(-1)]

        return {
            "left": self.left.to_json(),
            "right": None if self.right is None else self.right.to_json(),
            "position": vec(self.position),
            "position_cov": None if self.position_cov is None
            else [[float(v) for v in row] for row in np.asarray(self.position_cov)],
            "axis": vec(self.axis),
            "inclination_deg": None if self.inclination_deg is None else float(self.inclination_deg),
            "diameter": None if self.diameter is None else float(self.diameter),
        }


def _planes_estimate(left: PoleSegment2D, right: PoleSegment2D, rig: StereoRig, sigma_px: float
                     ) -> tuple[dict | None, np.ndarray | None, str]:
    cams = _Cameras((rig.K1, rig.K2), (rig.D1, rig.D2), rig.R, rig.T)
    fits = []
    for seg, K, D in ((left, rig.K1, rig.D1), (right, rig.K2, rig.D2)):
        for edge in (seg.left_edge, seg.right_edge):
            f = _normalised_line(edge, K, D)
            if f is None:
                return None, None, "an edge line could not be fitted"
            fits.append((f, K))
    c_l = np.r_[_undistort(left.centroid[None], rig.K1, rig.D1)[0], 1.0]
    c_r = np.r_[_undistort(right.centroid[None], rig.K2, rig.D2)[0], 1.0]
    lines = [f[0][0] for f in fits]
    est = _solve_planes(lines, c_l, c_r, cams)
    if est is None:
        return None, None, "the back-projected axis planes are (nearly) parallel"
    # first-order covariance: each edge line's two end points moved by sigma_px across the line
    edges = (left.left_edge, left.right_edge, right.left_edge, right.right_edge)
    trials, scales = [], []
    for k, ((line, ends), K) in enumerate(fits):
        delta = sigma_px / float(0.5 * (K[0, 0] + K[1, 1]))  # pixels -> normalised units
        # the axis' covariance takes each edge's own scatter about its line where that is larger than
        # sigma_px (a ragged mask edge): the direction of a 3D axis from two nearly parallel planes is
        # what that scatter moves most (docs/geometry.md)
        scales.append(max(1.0, float(edges[k].rms_px) / sigma_px) if sigma_px > 0 else 1.0)
        for e in range(2):
            for sgn in (1.0, -1.0):
                moved = ends.copy()
                moved[e] = moved[e] + sgn * delta * line[:2]
                trial = np.array(lines)
                trial[k] = _line_through(moved[0], moved[1])
                trials.append(trial)
    # the 16 moved solutions at once: (edge k, end e, sign) in row k * 4 + e * 2 + (0: +, 1: -)
    moved_est, ok = _solve_planes_many(np.stack(trials), c_l, c_r, cams)
    if not ok.all():
        return est, None, ""
    pos = moved_est["position"].reshape(8, 2, 3)
    ax = moved_est["axis"].reshape(8, 2, 3)
    ax = ax * np.sign(ax @ est["axis"])[..., None]
    cols = ((pos[:, 0] - pos[:, 1]) / 2.0).T
    acols = (np.repeat(scales, 2)[:, None] * (ax[:, 0] - ax[:, 1]) / 2.0).T
    J = cols  # (3, 8): position change per sigma of each end point
    Ja = acols
    est["axis_cov"] = Ja @ Ja.T
    return est, J @ J.T, ""


def _seeds_estimate(left: PoleSegment2D, right: PoleSegment2D, left_bgr: np.ndarray, right_bgr: np.ndarray,
                    rig: StereoRig) -> dict:
    """The seeds' method: triangulated centroids; edge points on the perpendicular, NCC-matched."""
    from polenet.imageio import to_gray_u8
    from polenet.stereo import match_points, triangulate

    out: dict = {"position": None, "diameter": None}
    pos = triangulate(left.centroid[None], right.centroid[None], rig)[0]
    if np.all(np.isfinite(pos)):
        out["position"] = pos
    if not left.has_edges:
        return out
    # the perpendicular to the image axis through the centroid meets the two edge lines
    c = left.centroid
    perp = np.array([-left.axis_direction[1], left.axis_direction[0]])
    pts = []
    for edge in (left.left_edge, left.right_edge):
        a, b, cc = edge.line
        den = a * perp[0] + b * perp[1]
        if abs(den) < 1e-12:
            return out
        t = -(a * c[0] + b * c[1] + cc) / den
        pts.append(c + t * perp)
    left_uv = np.array(pts)
    right_uv, score = match_points(to_gray_u8(left_bgr), to_gray_u8(right_bgr), left_uv, rig)
    xyz = triangulate(left_uv, right_uv, rig)
    if np.all(np.isfinite(xyz)):
        out["diameter"] = float(np.linalg.norm(xyz[0] - xyz[1]))
        out["edge_points"] = xyz
    return out


def measure_pole(left_seg: PoleSegment2D, right_seg: PoleSegment2D | None, left_bgr: np.ndarray | None,
                 right_bgr: np.ndarray | None, rig: StereoRig | None, spec: PoleSpec | None = None,
                 sigma_px: float = 0.25, method: str = "planes", refine: bool = True,
                 texture: bool = True, texture_position: bool = True) -> PoleMeasurement:
    """Measure a pole in 3D from its left and right segments (see :func:`_measure_pole`).

    When the measurement fails the spec's diameter gate and a segment carries a second edge hypothesis
    (``alternative``: holes inside the silhouette bridged or not), the other combinations are measured
    too and the first that passes the gate is returned; failing those, the silhouettes with their edges
    snapped (:func:`snap_edges`) in either view, or both, whatever sides moved, when they pass the gate
    and the cameras' radii agree (``_MIXED_SNAP``), and last with outlines at an angle to the masks'
    edges (``snap_edges(tilted=True)``, ``_TILTED_SNAP``). With ``texture`` (and both images) the axis'
    tilt towards the cameras is then re-measured from the pole's surface texture
    (:func:`texture_axis`, :func:`fuse_texture_axis`; ``extra["axis_tilt"]`` says how it was set), and
    with ``texture_position`` also the axis point's depth along the left centroid's ray
    (:func:`fuse_texture_position`; ``extra["position_depth"]``).
    """
    m = _measure_pole_gated(left_seg, right_seg, left_bgr, right_bgr, rig, spec, sigma_px, method, refine)
    if (texture and m.measured and m.axis is not None and right_seg is not None and left_bgr is not None
            and right_bgr is not None and m.position is not None):
        seg = m.left if m.left is not None else left_seg
        tx = texture_axis(seg, left_bgr, right_bgr, rig, float(m.position[2]))
        if tx is None:
            m.extra["axis_tilt"] = "silhouettes (no texture axis: too few matches)"
        else:
            m.axis, m.axis_cov, how = fuse_texture_axis(m.axis, m.axis_cov, tx)
            m.inclination_deg = inclination_deg(m.axis)
            m.extra["axis_tilt"] = how
            m.extra["axis_texture_sigma_deg"] = math.degrees(tx.sigma)
            if texture_position and m.diameter is not None:
                m.position, m.position_cov, m.extra["position_depth"] = fuse_texture_position(
                    m.position, m.position_cov, tx, seg, rig, 0.5 * float(m.diameter))
    return m


def fuse_texture_position(position: np.ndarray, position_cov: np.ndarray | None, texture: TextureAxis,
                          seg: PoleSegment2D, rig: StereoRig, radius_m: float
                          ) -> tuple[np.ndarray, np.ndarray | None, str]:
    """The silhouettes' axis point and the texture's, combined along the left centroid's ray.

    The texture's surface line meets the ray through the left centroid (on the pole's image axis) at
    the pole's front surface; the axis lies ``r / sin(angle between ray and line)`` behind it (``r`` the
    silhouettes' radius). Along that ray the two depths are averaged by inverse variance (the
    silhouettes' from ``position_cov``; the texture's, its line's per-point residual and 5 mm for the radius)
    where they agree within 3 combined sigmas; else the more certain one is kept. A ragged mask edge
    moves the silhouettes' point along the ray by decimetres (a 1280x720 rig, docs/geometry.md), the
    texture's by its matching noise.

    Returns:
        ``(position (3,), position_cov, how)`` with ``how`` ``"fused"``, ``"texture"`` or ``"silhouettes"``.
    """
    p = np.asarray(position, np.float64)
    if position_cov is None:
        return p, position_cov, "silhouettes"
    rhat = np.r_[_undistort(np.asarray(seg.centroid, np.float64)[None], rig.K1, rig.D1)[0], 1.0]
    rhat /= np.linalg.norm(rhat)
    d = np.asarray(texture.direction, np.float64)
    c = np.asarray(texture.line_point, np.float64)
    A = np.array([[1.0, -(rhat @ d)], [rhat @ d, -(d @ d)]])
    if abs(np.linalg.det(A)) < 1e-9:
        return p, position_cov, "silhouettes"
    lam, _ = np.linalg.solve(A, np.array([rhat @ c, d @ c]))
    sin = math.sqrt(max(1.0 - float(rhat @ d) ** 2, 1e-6))
    p_t = (lam + radius_m / sin) * rhat
    delta = float((p_t - p) @ rhat)
    s_t2 = texture.line_point_sigma ** 2 + _TEXTURE_RADIUS_SIGMA_M ** 2
    C = np.asarray(position_cov, np.float64)
    s_p2 = max(float(rhat @ C @ rhat), 1e-12)
    if abs(delta) <= 3.0 * math.sqrt(s_p2 + s_t2):
        w, var, how = s_p2 / (s_p2 + s_t2), s_p2 * s_t2 / (s_p2 + s_t2), "fused"
    elif s_t2 < s_p2:
        w, var, how = 1.0, s_t2, "texture"
    else:
        return p, position_cov, "silhouettes"
    new = p + w * delta * rhat
    cov = C + (var - s_p2) * np.outer(rhat, rhat)
    evals, evecs = np.linalg.eigh(0.5 * (cov + cov.T))
    cov = (evecs * np.clip(evals, 0.0, None)) @ evecs.T
    return new, cov, how


def _measure_pole_gated(left_seg: PoleSegment2D, right_seg: PoleSegment2D | None, left_bgr: np.ndarray | None,
                        right_bgr: np.ndarray | None, rig: StereoRig | None, spec: PoleSpec | None,
                        sigma_px: float, method: str, refine: bool) -> PoleMeasurement:
    snapped = (None, None)
    if refine and right_seg is not None and left_bgr is not None and right_bgr is not None:
        snapped = (snap_edges(left_seg, left_bgr), snap_edges(right_seg, right_bgr))
        # a shadowed half is the pole's surface under the light, seen alike by both cameras: the same
        # edge moves in both views. A background edge (a window beside a pole the colour of its wall)
        # sits at another depth and shifts against the pole between the views: seen in one view only
        # on the synthetic scenes; and the snapped silhouettes must agree on the radius in both views
        sides = [None if s is None else (s.left_edge is not seg.left_edge, s.right_edge is not seg.right_edge)
                 for s, seg in zip(snapped, (left_seg, right_seg))]
        if sides[0] is not None and sides[0] == sides[1]:
            ms = _measure_pole(snapped[0], snapped[1], left_bgr, right_bgr, rig, spec, sigma_px, method, refine)
            if ms.measured and ms.diameter_ok is not False and ms.radii_agree(_SNAP_RADIUS_AGREEMENT):
                ms.left, ms.right = left_seg, right_seg  # the 2D report stays the mask's
                ms.extra["edges_snapped"] = list(sides[0])
                return ms
    m = _measure_pole(left_seg, right_seg, left_bgr, right_bgr, rig, spec, sigma_px, method, refine)
    if m.diameter_ok is not False or right_seg is None:
        return m
    lefts = [left_seg] + ([left_seg.alternative] if left_seg.alternative is not None else [])
    rights = [right_seg] + ([right_seg.alternative] if right_seg.alternative is not None else [])
    for ls in lefts:
        for rs in rights:
            if ls is left_seg and rs is right_seg:
                continue
            alt = _measure_pole(ls, rs, left_bgr, right_bgr, rig, spec, sigma_px, method, refine)
            if alt.diameter_ok:
                return alt
    if not (refine and left_bgr is not None and right_bgr is not None):
        return m

    def retry(sl: PoleSegment2D | None, sr: PoleSegment2D | None, how: str) -> PoleMeasurement | None:
        """The gate failed with the masks' edges: the snapped silhouettes in both views, then each view's
        alone, whatever sides moved; the first that passes the gate with the radii agreeing."""
        combos = []
        if sl is not None or sr is not None:
            combos.append((left_seg if sl is None else sl, right_seg if sr is None else sr))
        if sl is not None and sr is not None:
            combos += [(sl, right_seg), (left_seg, sr)]
        for ls, rs in combos:
            ms = _measure_pole(ls, rs, left_bgr, right_bgr, rig, spec, sigma_px, method, refine)
            if ms.measured and ms.diameter_ok and ms.radii_agree(_SNAP_RADIUS_AGREEMENT):
                ms.left, ms.right = left_seg, right_seg  # the 2D report stays the masks'
                ms.extra["edges_snapped"] = how
                return ms
        return None

    found = retry(*snapped, "mixed") if _MIXED_SNAP else None
    if found is None and _TILTED_SNAP:  # last: outlines at an angle to the masks' edge lines
        found = retry(snap_edges(left_seg, left_bgr, tilted=True), snap_edges(right_seg, right_bgr, tilted=True),
                      "tilted")
    return m if found is None else found


def _measure_pole(left_seg: PoleSegment2D, right_seg: PoleSegment2D | None, left_bgr: np.ndarray | None,
                  right_bgr: np.ndarray | None, rig: StereoRig | None, spec: PoleSpec | None = None,
                  sigma_px: float = 0.25, method: str = "planes", refine: bool = True) -> PoleMeasurement:
    """Measure a pole in 3D from its left and right segments.

    Args:
        left_seg, right_seg: from :func:`describe_segment`; ``right_seg`` ``None`` when the pole was not
            found in the right image (then every 3D field is ``None``).
        left_bgr, right_bgr: (H, W, 3) uint8/uint16 images; used by ``method="seeds"`` only (may be
            ``None`` for ``"planes"``).
        rig: the stereo rig, or ``None`` (no calibration: 3D fields ``None``).
        spec: the pole spec, for the diameter gate (``diameter_ok``); ``None`` skips the gate.
        sigma_px: standard deviation of each edge line's end points across the line, pixels.
        method: ``"planes"`` (default) or ``"seeds"``.
        refine: refine the silhouette edges to sub-pixel from the images (:func:`refine_edges`) when
            both images are given.

    Returns:
        A :class:`PoleMeasurement`; ``reason`` says why the 3D fields are ``None`` when they are.
    """
    if method not in ("planes", "seeds"):
        raise ValueError(f"method must be 'planes' or 'seeds', got {method!r}")
    m = PoleMeasurement(left=left_seg, right=right_seg, method=method)
    if rig is None or right_seg is None:
        m.reason = "no calibration" if rig is None else "no right segment"
        return m
    if not (left_seg.has_edges and right_seg.has_edges):
        m.reason = "silhouette cut by the image border (an edge is not visible)"
        return m
    geo_left, geo_right = left_seg, right_seg
    if refine and left_bgr is not None and right_bgr is not None:
        geo_left, geo_right = refine_edges(left_seg, left_bgr), refine_edges(right_seg, right_bgr)
    est, cov, why = _planes_estimate(geo_left, geo_right, rig, sigma_px)
    if est is None:
        m.reason = why
        return m
    pos = est["position"]
    if not (_MIN_DEPTH_M <= pos[2] <= _MAX_DEPTH_M) or not np.all(np.isfinite(pos)):
        m.reason = f"axis depth {pos[2]:.3g} m is out of range (zero or negative disparity)"
        return m
    m.axis_cov = est.get("axis_cov")
    m.extra = {"radius_left_m": est["radius_left"], "radius_right_m": est["radius_right"],
               "plane_angle_deg": est["plane_angle_deg"]}
    if method == "planes":
        m.position, m.position_cov, m.diameter = pos, cov, 2.0 * est["radius"]
        m.axis = est["axis"]
    else:
        if left_bgr is None or right_bgr is None:
            raise ValueError("method='seeds' needs the left and right images")
        seeds = _seeds_estimate(left_seg, right_seg, left_bgr, right_bgr, rig)
        m.position, m.diameter = seeds["position"], seeds["diameter"]
        m.axis = est["axis"]
        if m.position is not None:
            from polenet.stereo import triangulation_covariance

            m.position_cov = triangulation_covariance(left_seg.centroid[None], right_seg.centroid[None], rig,
                                                      sigma_px)[0]
        if m.position is None:
            m.reason = "centroids could not be triangulated"
    if m.axis is not None:
        m.inclination_deg = inclination_deg(m.axis)
    if m.diameter is not None and spec is not None:
        sd = diameter_sigma(float(m.diameter), float(pos[2]), rig, sigma_px)
        m.extra["diameter_sigma_m"] = sd
        tol = _GATE_SIGMAS * sd
        m.diameter_ok = bool(spec.diameter_min_m - tol <= m.diameter <= spec.diameter_max_m + tol)
    return m


def diameter_sigma(diameter: float, depth: float, rig: StereoRig, sigma_px: float) -> float:
    """First-order standard deviation (metres) of a stereo diameter ``diameter`` measured at depth ``depth``.

    The diameter is ``Z w / f`` with ``w`` the silhouette's width in pixels (two edges, each with
    ``sigma_px`` noise: ``var(w) = 2 sigma_px^2``) and ``Z`` from a disparity with the same noise in both
    views (``sigma_Z / Z = sqrt(2) sigma_px / disparity``, disparity ``f B / Z``); the two in quadrature:
    ``sqrt(2) sigma_px (Z / f) sqrt(1 + (diameter / B)^2)``. The diameter gate widens the spec's range by
    ``_GATE_SIGMAS`` of it (0 by default: the bare range), so that with a margin a pole measured a few
    millimetres beyond its spec is not dropped (at 5 m, f = 600 px, B = 0.12 m and 0.25 px: 5.7 mm for
    a 0.2 m pole). Recorded in ``extra["diameter_sigma_m"]`` whatever the margin.
    """
    f = rig.focal_px
    b = max(rig.baseline, 1e-9)
    return float(math.sqrt(2.0) * sigma_px * (depth / f) * math.sqrt(1.0 + (diameter / b) ** 2))


# ------------------------------------------------------------------------ the axis from surface texture
_TEXTURE_POINTS = 48        # rows sampled along the image axis
_TEXTURE_WINDOW_H = 11      # correlation window height, pixels (its width follows the pole's width)
_TEXTURE_MIN_NCC = 0.6      # a sample whose best normalised correlation is lower is not used
_TEXTURE_MIN_MARGIN = 0.05  # ... or whose second peak (3 px or more away) comes this close
_TEXTURE_MIN_POINTS = 8     # fewer matched samples: no texture axis
_TEXTURE_SEARCH = 0.35      # disparities searched: the centroid's depth x (1 -+ this)
_TEXTURE_DISP_SIGMA_PX = 0.1  # floor of a sample's disparity noise, pixels
_TEXTURE_MODEL_SIGMA_DEG = 0.5  # the surface line's own departure from the axis (a pole's taper, its shading)
_TEXTURE_RADIUS_SIGMA_M = 0.005  # the radius that puts the axis behind the texture's surface line


class TextureAxis(NamedTuple):
    """What :func:`texture_axis` measures."""

    direction: np.ndarray      #: (3,) unit, up, in the left axis plane
    sigma: float               #: its tilt's standard deviation in that plane, radians
    n_points: int              #: surface points used
    plane_normal: np.ndarray   #: (3,) unit normal of the left axis plane
    line_point: np.ndarray     #: (3,) the fitted surface line's centre (the points' mean), metres
    line_point_sigma: float    #: the points' residual about the line (at least the disparity floor's), metres;
    #: not divided by their number (overlapping windows: correlated errors)


def match_along_epipolar(uv: np.ndarray, left_image: np.ndarray, right_image: np.ndarray, rig: StereoRig,
                         near: float, far: float, half_h: int, half_w: int,
                         min_ncc: float = _TEXTURE_MIN_NCC, min_margin: float = _TEXTURE_MIN_MARGIN) -> np.ndarray:
    """Left pixels matched into the right image along their epipolar segments (depths ``near`` .. ``far``).

    Each ``(2 half_h + 1) x (2 half_w + 1)`` left window is correlated (``cv2.TM_CCOEFF_NORMED``) with the
    right image sampled along the segment between the projections of the pixel's ray at ``near`` and
    ``far`` metres (all strips in one ``cv2.remap``); the best shift is refined by a parabola. A sample is
    refused (NaN) when its window is flat (grey standard deviation under 2 levels), its best correlation
    is under ``min_ncc`` or at an end of the segment, a second peak 3 px or more away comes within
    ``min_margin`` of it, or its segment is shorter than 2 px or longer than 400 px.

    Returns:
        ``(N, 2)`` float64 right pixels, NaN where refused.
    """
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    right_uv = np.full((len(uv), 2), np.nan)
    if not len(uv):
        return right_uv
    rays = np.c_[_undistort(uv, rig.K1, rig.D1), np.ones(len(uv))]
    rvec = cv2.Rodrigues(rig.R)[0]
    ends = np.concatenate([rays * near, rays * far])
    proj, _ = cv2.projectPoints(ends.reshape(-1, 1, 3), rvec, rig.T, rig.K2, rig.D2)
    proj = proj.reshape(2, len(uv), 2)
    dy, dx = np.mgrid[-half_h:half_h + 1, -half_w:half_w + 1].astype(np.float32)
    a_all, b_all = proj[0], proj[1]
    lengths = np.linalg.norm(b_all - a_all, axis=1)
    usable = (lengths >= 2.0) & (lengths <= 400.0)
    if not usable.any():
        return right_uv
    idx = np.flatnonzero(usable)
    e = (b_all[idx] - a_all[idx]) / lengths[idx, None]
    nrm = np.stack([-e[:, 1], e[:, 0]], 1)
    # every sample's strip along its epipolar segment, in one remap: strip k, column j is the point
    # a_k + (j - half_w) e_k, its rows across the segment; shorter segments are padded at their far end
    n_cols = int(math.ceil(float(lengths[idx].max()))) + 2 * half_w + 1
    steps = np.arange(n_cols, dtype=np.float32) - half_w
    rows_off = np.arange(-half_h, half_h + 1, dtype=np.float32)
    a = a_all[idx].astype(np.float32)
    mx = (a[:, 0, None, None] + steps[None, None, :] * e[:, 0, None, None] + rows_off[None, :, None] * nrm[:, 0, None, None])
    my = (a[:, 1, None, None] + steps[None, None, :] * e[:, 1, None, None] + rows_off[None, :, None] * nrm[:, 1, None, None])
    k_h = 2 * half_h + 1
    px = (uv[idx, 0, None, None] + dx[None]).astype(np.float32).reshape(-1, dx.shape[1])
    py = (uv[idx, 1, None, None] + dy[None]).astype(np.float32).reshape(-1, dx.shape[1])
    # only the crops that the samples read are made grey (the images may be BGR)
    r_crop, (rx0, ry0) = _grey_crop(right_image, mx, my)
    l_crop, (lx0, ly0) = _grey_crop(left_image, px, py)
    strips = cv2.remap(r_crop, (mx - rx0).reshape(-1, n_cols).astype(np.float32),
                       (my - ry0).reshape(-1, n_cols).astype(np.float32), cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE).reshape(len(idx), k_h, n_cols)
    patches = cv2.remap(l_crop, px - lx0, py - ly0, cv2.INTER_LINEAR).reshape(len(idx), k_h, -1)
    textured = patches.reshape(len(idx), -1).std(1) >= 2.0
    for q, k in enumerate(idx):
        if not textured[q]:
            continue
        valid = int(math.ceil(float(lengths[k]))) + 1           # shifts inside this sample's own segment
        score = cv2.matchTemplate(strips[q, :, :valid + 2 * half_w], patches[q], cv2.TM_CCOEFF_NORMED)[0]
        j = int(np.argmax(score))
        best = float(score[j])
        if best < min_ncc or j == 0 or j == len(score) - 1:
            continue
        second = max(float(score[:max(j - 2, 0)].max(initial=-1.0)), float(score[j + 3:].max(initial=-1.0)))
        if second > best - min_margin:
            continue
        cm, cp = float(score[j - 1]), float(score[j + 1])
        den = cm - 2.0 * best + cp
        off = 0.5 * (cm - cp) / den if den < 0 else 0.0
        right_uv[k] = a_all[k] + (j + float(np.clip(off, -0.5, 0.5))) * e[q]
    return right_uv


def texture_axis(seg: PoleSegment2D, left_image: np.ndarray, right_image: np.ndarray, rig: StereoRig,
                 depth_m: float) -> "TextureAxis | None":
    """The pole's 3D direction from its surface texture: points along the image axis matched in the right image.

    The silhouettes fix the plane through the left camera and the pole's image axis precisely, but the
    axis' tilt inside that plane (towards or away from the cameras) comes from intersecting it with the
    right camera's plane, which is nearly parallel to it: a ragged mask edge turns it by degrees
    (docs/geometry.md). Points of the pole's surface along its image axis, matched by normalised
    correlation along their epipolar lines (searched over depths ``depth_m`` x (1 -+ 0.35)), triangulated
    and fitted with a line (twice refitted without the points beyond 3 robust sigmas), measure that tilt
    from the disparity's change along the pole instead. The visible surface line of a cylinder is
    parallel to its axis (of a tapered pole, within its taper, 0.4 degrees for the spec's poles).

    Args:
        seg: the left segment (``axis_point``, ``axis_direction``, ``mask``, edge widths).
        left_image, right_image: (H, W) uint8 grey images, or the BGR images (uint8/uint16): only the
            crops the samples read are made grey.
        rig: the stereo rig.
        depth_m: the pole's depth at its centroid (from the silhouettes), metres.

    Returns:
        a :class:`TextureAxis`: the unit direction (up, negative y) projected into the left axis plane, the standard deviation of its tilt in that plane (from the
        fit's residuals, at least that of ``_TEXTURE_DISP_SIGMA_PX`` per point, combined with the
        model's own ``_TEXTURE_MODEL_SIGMA_DEG``), the points used, the plane's unit normal, the
        surface line's centre and its standard deviation; ``None`` with fewer than
        ``_TEXTURE_MIN_POINTS`` matches, a mask too short or no left plane.
    """
    from polenet.stereo import triangulate

    if seg.mask is None or not (depth_m > 0 and math.isfinite(depth_m)):
        return None
    mask = seg.mask
    h, w = mask.shape
    ys = np.flatnonzero(mask.any(1))
    if len(ys) < 2 * _TEXTURE_WINDOW_H:
        return None
    ap, ad = np.asarray(seg.axis_point, np.float64), np.asarray(seg.axis_direction, np.float64)
    if abs(ad[1]) < 0.3:
        return None
    half_h = _TEXTURE_WINDOW_H // 2
    width = seg.width_px() or 0.0
    half_w = int(np.clip(0.25 * width, 2, 5))
    vs = np.linspace(ys.min() + half_h + 1, ys.max() - half_h - 1, _TEXTURE_POINTS)
    us = ap[0] + (vs - ap[1]) / ad[1] * ad[0]
    inside = (us >= half_w + 1) & (us < w - half_w - 2)
    ui, vi = np.round(us).astype(int), np.round(vs).astype(int)
    inside &= mask[np.clip(vi, 0, h - 1), np.clip(ui, 0, w - 1)]
    uv = np.stack([us, vs], 1)[inside]
    if len(uv) < _TEXTURE_MIN_POINTS:
        return None
    near, far = depth_m * (1.0 - _TEXTURE_SEARCH), depth_m * (1.0 + _TEXTURE_SEARCH)
    right_uv = match_along_epipolar(uv, left_image, right_image, rig, near, far, half_h, half_w)
    good = np.all(np.isfinite(right_uv), 1)
    if good.sum() < _TEXTURE_MIN_POINTS:
        return None
    X = triangulate(uv[good], right_uv[good], rig)
    X = X[np.all(np.isfinite(X), 1)]
    if len(X) < _TEXTURE_MIN_POINTS:
        return None
    keep = np.ones(len(X), bool)
    for _ in range(3):
        c = X[keep].mean(0)
        d = np.linalg.svd(X[keep] - c, full_matrices=False)[2][0]
        r = np.linalg.norm(np.cross(X - c, d), axis=1)
        scale = max(1.4826 * float(np.median(r[keep])), 0.003)
        new = r <= 3.0 * scale
        if new.sum() < _TEXTURE_MIN_POINTS or np.array_equal(new, keep):
            break
        keep = new
    if keep.sum() < _TEXTURE_MIN_POINTS:
        return None
    c = X[keep].mean(0)
    d = np.linalg.svd(X[keep] - c, full_matrices=False)[2][0]
    s = (X[keep] - c) @ d
    sxx = float(np.sum((s - s.mean()) ** 2))
    if sxx < 1e-4:
        return None
    # the left plane of the image axis
    m = image_line_plane(ap, ap + 50.0 * ad, rig.K1, rig.D1)
    if m is None:
        return None
    dp = d - (d @ m) * m
    if np.linalg.norm(dp) < 0.5:
        return None
    dp /= np.linalg.norm(dp)
    if dp[1] > 0:
        dp = -dp
    res = np.linalg.norm(np.cross(X[keep] - c, d), axis=1)
    dof = max(int(keep.sum()) - 2, 1)
    s_res = math.sqrt(float(np.sum(res ** 2)) / dof)
    s_floor = float(c[2]) ** 2 * _TEXTURE_DISP_SIGMA_PX / (rig.focal_px * rig.baseline)
    sigma = math.hypot(max(s_res, s_floor) / math.sqrt(sxx), math.radians(_TEXTURE_MODEL_SIGMA_DEG))
    return TextureAxis(dp, float(sigma), int(keep.sum()), m, c, max(s_res, s_floor))


def _grey_crop(image: np.ndarray, mx: np.ndarray, my: np.ndarray) -> tuple[np.ndarray, tuple[int, int]]:
    """The uint8 grey crop of ``image`` (grey or BGR) that holds the sample coordinates, and its origin."""
    from polenet.imageio import to_gray_u8

    h, w = image.shape[:2]
    x0 = int(np.clip(math.floor(float(mx.min())) - 2, 0, w - 1))
    x1 = int(np.clip(math.ceil(float(mx.max())) + 3, x0 + 1, w))
    y0 = int(np.clip(math.floor(float(my.min())) - 2, 0, h - 1))
    y1 = int(np.clip(math.ceil(float(my.max())) + 3, y0 + 1, h))
    crop = image[y0:y1, x0:x1]
    grey = crop if crop.ndim == 2 and crop.dtype == np.uint8 else to_gray_u8(crop)
    return np.ascontiguousarray(grey), (x0, y0)


def fuse_texture_axis(axis: np.ndarray, axis_cov: np.ndarray | None, texture: TextureAxis
                      ) -> tuple[np.ndarray, np.ndarray, str]:
    """The silhouettes' axis and the texture's (:func:`texture_axis`) combined inside the left axis plane.

    Both lie in the plane through the left camera and the pole's image axis; what differs is the tilt
    inside it. With ``e1`` the silhouettes' axis in the plane and ``e2`` the plane's direction across
    it, the texture's tilt ``theta_t`` (sigma ``sigma_t``) and the silhouettes' (0, sigma ``sqrt(e2' C
    e2)`` from ``axis_cov``) are averaged by inverse variance where they agree within 3 combined sigmas;
    where they do not, the texture's is taken (the silhouettes' tilt fails by tens of degrees with a
    ragged mask edge while its covariance, made from the edges' scatter, says a few).

    Returns:
        ``(axis (3,), axis_cov (3, 3), how)``, ``how`` one of ``"fused"``, ``"texture"``, ``"silhouettes"``
        (the silhouettes' axis lies along the plane's normal: no tilt to combine).
    """
    d_t, s_t, mn = texture.direction, texture.sigma, texture.plane_normal
    a = np.asarray(axis, np.float64)
    e1 = a - (a @ mn) * mn
    if np.linalg.norm(e1) < 1e-6:
        return a, axis_cov, "silhouettes"
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(mn, e1)
    theta_t = math.atan2(float(d_t @ e2), float(d_t @ e1))
    if axis_cov is None:
        s_p2 = math.inf
        s_perp2 = 0.0
    else:
        C = np.asarray(axis_cov, np.float64)
        s_p2 = max(float(e2 @ C @ e2), 1e-12)
        s_perp2 = max(float(mn @ C @ mn), 0.0)
    s_t2 = max(s_t, 1e-6) ** 2
    if math.isfinite(s_p2) and abs(theta_t) <= 3.0 * math.sqrt(s_p2 + s_t2):
        theta, var, how = theta_t * s_p2 / (s_p2 + s_t2), s_p2 * s_t2 / (s_p2 + s_t2), "fused"
    else:
        theta, var, how = theta_t, s_t2, "texture"
    new = math.cos(theta) * e1 + math.sin(theta) * e2
    new /= np.linalg.norm(new)
    if new[1] > 0:
        new = -new
    e2n = np.cross(mn, new)
    cov = var * np.outer(e2n, e2n) + s_perp2 * np.outer(mn, mn)
    return new, cov, how
