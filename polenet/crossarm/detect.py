"""The cross-arm and its bolt holes in one image (NumPy + OpenCV only).

Pixels are ``[u, v]`` of the original (distorted) image. The method follows the seeds' cross-arm paper:

1. a search window over the pole's upper part, sized from the spec and the pole's depth;
2. near-horizontal lines (-10..10 degrees) from ``cv2.HoughLinesP`` on ``cv2.Canny``; the arm is the
   group of parallel lines, no taller than a few face heights, with the most total length, that
   crosses (or comes close to) the pole's image axis; its band is the region of interest;
3. holes: dark blobs in that band, found by thresholding a black-hat (closing minus image) whose
   structuring element is about twice the expected hole size, then kept by size (from the spec's
   ``hole_diameter_m`` and the depth) and circularity ``4 pi A / P^2``, and finally by collinearity
   (the holes of one arm lie on one line).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np

from polenet.imageio import to_gray_u8
from polenet.runtime.pole import PoleSegment2D

__all__ = ["Arm2D", "find_arm_2d", "find_holes", "hole_blackhat"]

log = logging.getLogger(__name__)

_MAX_LINE_ANGLE_DEG = 10.0
_MIN_CIRCULARITY = 0.55
# accepted blob area / expected hole area: a hole seen obliquely, or whose bore is lit, shows a
# smaller dark opening than its diameter (measured on the synthetic scenes: down to ~0.15)
_HOLE_AREA_RANGE = (0.08, 4.0)
_MIN_HOLE_AREA_PX = 1.0            # a hole of 1-2 px (22 mm at 10-15 m) thresholds to a pixel or two
_MIN_AREA_FOR_SHAPE = 8            # below this many pixels circularity says nothing
_HOLE_SEARCH_EXTENSION = 0.15     # holes are looked for this fraction of the arm's length beyond its lines
_PARALLEL_DEG = 4.0                # the arm's edge lines differ in image angle by less than this
_CANDIDATE_GROUPS = 24             # longest line groups tried as the arm
_GROUP_SPAN_FACES = 2.0            # height of the arm's line group, in front-face heights
_MIN_BAND_FACES = 0.5              # an arm's band is at least this many face heights thick
_MAX_ARM_LENGTHS = 1.5             # and its edge lines at most this many arm lengths long
_MIN_BLACKHAT = 10.0              # grey levels (8-bit): a hole is at least this much darker


@dataclass
class Arm2D:
    """A cross-arm seen in one image.

    Attributes:
        bbox: ``(x0, y0, x1, y1)`` int pixels, inclusive-exclusive: the arm's band.
        lines: (K, 4) float64 Hough segments ``[u0, v0, u1, v1]`` of the arm's edges.
        band_line: (3,) homogeneous line ``a u + b v + c = 0`` (``a^2 + b^2 = 1``) along the middle of the
            edge group, pixels.
        holes: (M, 2) float64 hole centres ``[u, v]`` (sub-pixel, black-hat weighted), sorted by ``u``.
        hole_areas: (M,) pixel areas of the hole blobs.
        expected_hole_px: the expected hole diameter in pixels at the pole's depth.
        face_height_px: the expected front-face height in pixels at the pole's depth.
        axis_point: (2,) the band line's point on the pole's image axis column ``[u, v]``.
    """

    bbox: tuple[int, int, int, int]
    lines: np.ndarray = field(repr=False)
    band_line: np.ndarray
    holes: np.ndarray
    hole_areas: np.ndarray
    expected_hole_px: float
    face_height_px: float
    axis_point: np.ndarray | None = None


def _line_angle_deg(seg: np.ndarray) -> np.ndarray:
    """Angle of (K, 4) segments from the horizontal, in (-90, 90]."""
    a = np.degrees(np.arctan2(seg[:, 3] - seg[:, 1], seg[:, 2] - seg[:, 0]))
    return (a + 90.0) % 180.0 - 90.0


def _v_at(seg: np.ndarray, u: float) -> np.ndarray:
    """Row of each (K, 4) segment's line at column ``u``."""
    du = seg[:, 2] - seg[:, 0]
    t = np.where(np.abs(du) > 1e-9, (u - seg[:, 0]) / np.where(np.abs(du) > 1e-9, du, 1.0), 0.0)
    return seg[:, 1] + t * (seg[:, 3] - seg[:, 1])


def find_arm_2d(image: np.ndarray, pole: PoleSegment2D, depth_m: float | None, focal_px: float,
                length_m: float, height_m: float, hole_diameter_m: float,
                angle_range_deg: tuple[float, float] = (-_MAX_LINE_ANGLE_DEG, _MAX_LINE_ANGLE_DEG),
                band_v_hint: tuple[float, float] | None = None,
                angle_range_at: Callable[[float, float], tuple[float, float] | None] | None = None
                ) -> Arm2D | None:
    """Find the cross-arm of ``pole`` in one image, and its holes.

    Args:
        image: (H, W, 3) BGR or (H, W) grey, uint8 or uint16.
        pole: the pole's segment in this image.
        depth_m: the pole's depth (z, metres) or ``None`` (sizes then come from the pole's pixel width,
            taken as 0.25 m).
        focal_px: the camera's focal length, pixels.
        length_m, height_m, hole_diameter_m: the spec's cross-arm length, front-face height, hole size.
        angle_range_deg: accepted image angles of the arm's edges, degrees from the image horizontal
            in (-90, 90] (image coordinates, v down). The seeds' rule is -10..10; seen from below or
            from the side an arm's image can be steeper, and :func:`polenet.crossarm.measure_crossarm`
            predicts the range from the pole's 3D axis (:func:`arm_angle_range`).
        band_v_hint: ``(v, tolerance)``: the arm's row at the pole's image axis is expected within
            ``tolerance`` pixels of ``v`` (the right image's arm, transferred from the left one).
        angle_range_at: ``(u, v) -> (lo, hi)``: the image angles an arm bolted to the pole at the axis
            point ``[u, v]`` can have (from the pole's 3D axis, :func:`polenet.crossarm.geometry.
            arm_angle_range_at`); a group of lines outside it is a cable or a roof line, not the arm.
            ``None`` (no 3D pole): ``angle_range_deg`` alone.

    Returns:
        The :class:`Arm2D`, or ``None`` when no group of near-horizontal lines crosses the pole's upper
        part.
    """
    gray = to_gray_u8(image) if image.ndim == 3 or image.dtype != np.uint8 else image
    h, w = gray.shape
    if depth_m is None or not math.isfinite(depth_m) or depth_m <= 0:
        width = pole.width_px() or float(pole.bbox[2] - pole.bbox[0])
        depth_m = 0.25 * focal_px / max(width, 1.0)
    scale = focal_px / depth_m                       # pixels per metre at the pole
    face_px = height_m * scale
    arm_px = length_m * scale
    hole_px = hole_diameter_m * scale
    x0, y0, x1, y1 = pole.bbox
    axis_u = float(pole.axis_point[0])
    # search window: the upper part of the pole, the arm's expected length either side of the axis
    wu0 = int(max(0, math.floor(axis_u - 0.75 * arm_px)))
    wu1 = int(min(w, math.ceil(axis_u + 0.75 * arm_px)))
    wv0 = int(max(0, math.floor(y0 - 3 * face_px)))
    wv1 = int(min(h, math.ceil(y0 + 0.6 * (y1 - y0) + face_px)))
    if wu1 - wu0 < 8 or wv1 - wv0 < 8:
        return None
    roi = gray[wv0:wv1, wu0:wu1]
    edges = cv2.Canny(cv2.GaussianBlur(roi, (3, 3), 0), 30, 90)
    min_len = max(10.0, 0.2 * arm_px)
    lines = cv2.HoughLinesP(edges, 1, np.pi / 360, threshold=int(max(10, 0.1 * arm_px)),
                            minLineLength=min_len, maxLineGap=max(3.0, 0.05 * arm_px))
    lines = np.zeros((0, 4)) if lines is None else lines.reshape(-1, 4).astype(np.float64)
    if lines.size == 0:
        return None
    lines[:, [0, 2]] += wu0
    lines[:, [1, 3]] += wv0
    ang_all = _line_angle_deg(lines)
    lines = lines[(ang_all >= angle_range_deg[0]) & (ang_all <= angle_range_deg[1])]
    if len(lines) == 0:
        return None
    # the line must reach to within a pole width of the pole's axis (the arm is bolted to the pole)
    pole_w = pole.width_px() or float(x1 - x0)
    reach = np.minimum(lines[:, 0], lines[:, 2]) - pole_w <= axis_u
    reach &= np.maximum(lines[:, 0], lines[:, 2]) + pole_w >= axis_u
    lines = lines[reach]
    if len(lines) == 0:
        return None
    v_axis = _v_at(lines, axis_u)
    lengths = np.hypot(lines[:, 2] - lines[:, 0], lines[:, 3] - lines[:, 1])
    # group: the window of 2 face heights (the front face and the bottom or top face, which the spec
    # makes as deep as the face is high) with the most line length
    span = max(3.0, _GROUP_SPAN_FACES * face_px)
    allowed = np.ones(len(v_axis), bool)
    if band_v_hint is not None:
        allowed = np.abs(v_axis - band_v_hint[0]) <= band_v_hint[1]
    angles = _line_angle_deg(lines)
    groups: dict[bytes, float] = {}
    for k in np.flatnonzero(allowed):
        # each line seeds a group: the lines parallel to it (a cable crossing the arm is not an edge)
        # in the window of rows below it; seeding by every line, not by the window's longest, keeps
        # the arm's short, pole-interrupted edges from being absorbed by a longer cable crossing them
        sel = (v_axis >= v_axis[k]) & (v_axis <= v_axis[k] + span) & allowed
        sel &= np.abs(angles - angles[k]) <= _PARALLEL_DEG
        groups.setdefault(sel.tobytes(), float(lengths[sel].sum()))
    if not groups:
        return None
    # the few longest groups are candidates; the one whose band holds the most holes wins (window
    # frames, walls and street lines are long and straight too, but have no row of holes)
    ranked = sorted(groups.items(), key=lambda kv: -kv[1])[:_CANDIDATE_GROUPS]
    best = None
    blackhat = hole_blackhat(gray, hole_px)
    for key, score in ranked:
        sel = np.frombuffer(key, dtype=bool)
        shaped = _arm_shaped(lines[sel], v_axis[sel], face_px, arm_px)
        if shaped is None:
            continue
        if angle_range_at is not None:
            rng = angle_range_at(axis_u, 0.5 * float(v_axis[sel].min() + v_axis[sel].max()))
            ang = float(np.average(angles[sel], weights=lengths[sel]))
            if rng is not None and not (rng[0] <= ang <= rng[1]):
                continue
        cand = _band_and_holes(gray, lines[sel], v_axis[sel], lengths[sel], axis_u, pole_w, face_px,
                               arm_px, hole_px, blackhat)
        # a band with both of its edges found comes first; one edge (the other of low contrast) only
        # where no two-edged band is there
        rank = (shaped, len(cand[3]), score)
        if log.isEnabledFor(logging.DEBUG):
            log.debug("group %s: %d holes, length %.0f", np.round(lines[sel]).astype(int).tolist(), len(cand[3]), score)
        if best is None or rank > best[0]:
            best = (rank, sel, cand)
    if best is None:
        return None
    _, sel, (band_line, bbox, mid_v, holes, areas) = best
    group = lines[sel]
    return Arm2D(bbox, group, band_line, holes, areas, hole_px, face_px, np.array([axis_u, mid_v]))


def _arm_shaped(group: np.ndarray, v_axis: np.ndarray, face_px: float, arm_px: float) -> bool | None:
    """Whether a group of parallel edge lines can be the edges of an arm.

    Its lines cannot be much longer than the arm (``length_m`` at the pole's depth; 1.5 x for a near
    end seen closer than the pole): ``None`` (not an arm: a horizon, a roof line, a kerb). Otherwise
    ``True`` when it holds both sides of a band at least half a face height thick across (the arm has
    a square section, ``height_m`` = ``depth_m``, so any view shows at least one face height between two
    edges; a face seen from below foreshortens, the bottom face then adds its own height), ``False``
    for a single edge (the arm's other edge of low contrast, or a cable).
    """
    ang = np.radians(np.median(_line_angle_deg(group)))
    thickness = float(np.ptp(v_axis)) * abs(math.cos(ang))
    d = np.array([math.cos(ang), math.sin(ang)])
    along = np.concatenate([group[:, :2] @ d, group[:, 2:] @ d])
    if float(np.ptp(along)) > _MAX_ARM_LENGTHS * arm_px:
        return None
    return bool(thickness >= max(1.5, _MIN_BAND_FACES * face_px))


def _band_and_holes(gray: np.ndarray, group: np.ndarray, vg: np.ndarray, lengths: np.ndarray, axis_u: float,
                    pole_w: float, face_px: float, arm_px: float, hole_px: float, blackhat: np.ndarray):
    """Band line, box, mid row at the axis, holes and their areas of one group of edge lines."""
    h, w = gray.shape
    # band line: length-weighted mean direction through the group's mid-row at the axis
    ang = np.radians(np.average(_line_angle_deg(group), weights=lengths))
    mid_v = 0.5 * (vg.min() + vg.max())
    d = np.array([math.cos(ang), math.sin(ang)])
    n = np.array([-d[1], d[0]])
    band_line = np.array([n[0], n[1], -(n @ np.array([axis_u, mid_v]))])
    u_lo = float(min(group[:, [0, 2]].min(), axis_u - pole_w))
    u_hi = float(max(group[:, [0, 2]].max(), axis_u + pole_w))
    half_band = 0.5 * (vg.max() - vg.min()) + 0.75 * face_px + 2.0
    v_lo = float(min(group[:, [1, 3]].min(), mid_v) - 0.75 * face_px - 2.0)
    v_hi = float(max(group[:, [1, 3]].max(), mid_v) + 0.75 * face_px + 2.0)
    bbox = (int(max(0, math.floor(u_lo))), int(max(0, math.floor(v_lo))),
            int(min(w, math.ceil(u_hi) + 1)), int(min(h, math.ceil(v_hi) + 1)))
    # Hough segments often stop short of the arm's ends: look for holes a little beyond them, along
    # the band, then let the holes widen the reported box
    ext = _HOLE_SEARCH_EXTENSION * arm_px
    du = ext * abs(d[0])
    search = (int(max(0, math.floor(u_lo - du))), int(max(0, math.floor(v_lo - ext * abs(d[1])))),
              int(min(w, math.ceil(u_hi + du) + 1)), int(min(h, math.ceil(v_hi + ext * abs(d[1])) + 1)))
    holes, areas = find_holes(gray, search, band_line, half_band, hole_px, stats_bbox=bbox,
                              blackhat_image=blackhat)
    if len(holes):
        r = hole_px
        bbox = (int(max(0, min(bbox[0], math.floor(holes[:, 0].min() - r)))),
                int(max(0, min(bbox[1], math.floor(holes[:, 1].min() - r)))),
                int(min(w, max(bbox[2], math.ceil(holes[:, 0].max() + r) + 1))),
                int(min(h, max(bbox[3], math.ceil(holes[:, 1].max() + r) + 1))))
    return band_line, bbox, mid_v, holes, areas


def hole_blackhat(gray: np.ndarray, hole_px: float) -> np.ndarray:
    """Black-hat (closing minus image) with an elliptic element about twice the hole size: (H, W) float32."""
    k = int(2 * round(max(1.0, hole_px)) + 3) | 1
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    return cv2.morphologyEx(gray, cv2.MORPH_BLACKHAT, kernel).astype(np.float32)


def find_holes(gray: np.ndarray, bbox: tuple[int, int, int, int], band_line: np.ndarray, half_band: float,
               hole_px: float, stats_bbox: tuple[int, int, int, int] | None = None,
               blackhat_image: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Dark, round, hole-sized blobs inside the arm's band, collinear along the arm.

    Args:
        gray: (H, W) uint8 image.
        bbox: the arm's ``(x0, y0, x1, y1)``.
        band_line: (3,) line along the arm's band (pixels); blobs farther than ``half_band`` are dropped.
        half_band: half height of the band, pixels.
        hole_px: expected hole diameter, pixels.
        stats_bbox: the box whose band pixels set the threshold (default: all of ``bbox``); the arm's
            own box, so that sky or walls beyond its ends do not move it.
        blackhat_image: (H, W) float32 :func:`hole_blackhat` of the whole image, when the caller
            searches several bands of one image (computed here otherwise).

    Returns:
        ``(holes (M, 2), areas (M,))``: sub-pixel centres ``[u, v]`` sorted by ``u``, and pixel areas.
    """
    x0, y0, x1, y1 = bbox
    pad = int(math.ceil(2 * hole_px)) + 2
    px0, py0 = max(0, x0 - pad), max(0, y0 - pad)
    px1, py1 = min(gray.shape[1], x1 + pad), min(gray.shape[0], y1 + pad)
    roi = gray[py0:py1, px0:px1]
    empty = (np.zeros((0, 2)), np.zeros(0))
    if roi.size == 0:
        return empty
    if blackhat_image is not None:
        blackhat = blackhat_image[py0:py1, px0:px1]
    else:
        blackhat = hole_blackhat(roi, hole_px)
    # inside the band only (image columns and rows broadcast, not a full grid of each)
    uu = np.arange(px0, px1)[None, :]
    vv = np.arange(py0, py1)[:, None]
    in_band = np.abs(band_line[0] * uu + band_line[1] * vv + band_line[2]) <= half_band
    stats_region = in_band
    if stats_bbox is not None:
        sx0, sy0, sx1, sy1 = stats_bbox
        stats_region = in_band & ((uu >= sx0) & (uu < sx1)) & ((vv >= sy0) & (vv < sy1))
    vals = blackhat[stats_region] if stats_region.any() else blackhat[in_band]
    if vals.size == 0:
        return empty
    med = float(np.median(vals))
    mad = float(np.median(np.abs(vals - med))) * 1.4826
    thr = max(med + 5.0 * mad, _MIN_BLACKHAT)
    binary = ((blackhat > thr) & in_band).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
    expected_area = math.pi * (hole_px / 2) ** 2
    # the size and surround tests of every blob at once; the shape test (a contour each) on the rest
    area_all = stats[:, cv2.CC_STAT_AREA]
    cand = np.flatnonzero((area_all >= max(_MIN_HOLE_AREA_PX, _HOLE_AREA_RANGE[0] * expected_area))
                          & (area_all <= _HOLE_AREA_RANGE[1] * expected_area + 2))
    cand = cand[cand >= 1]
    if cand.size:
        inside_all = np.bincount(labels.ravel(), weights=roi.ravel().astype(np.float64), minlength=n)[cand] / area_all[cand]
        cand_size = np.maximum(stats[cand, cv2.CC_STAT_WIDTH], stats[cand, cv2.CC_STAT_HEIGHT])
        cand_cu = stats[cand, cv2.CC_STAT_LEFT] + 0.5 * stats[cand, cv2.CC_STAT_WIDTH]
        cand_cv = stats[cand, cv2.CC_STAT_TOP] + 0.5 * stats[cand, cv2.CC_STAT_HEIGHT]
        cand = cand[_surrounded_many(roi, inside_all, cand_size, cand_cu, cand_cv, max(hole_px, 2.0))]
    centres, areas = [], []
    for i in cand:
        area = int(stats[i, cv2.CC_STAT_AREA])
        # work in the blob's box, one pixel wider (grown)
        bx, by = int(stats[i, cv2.CC_STAT_LEFT]), int(stats[i, cv2.CC_STAT_TOP])
        bw, bh = int(stats[i, cv2.CC_STAT_WIDTH]), int(stats[i, cv2.CC_STAT_HEIGHT])
        x0b, y0b = max(0, bx - 1), max(0, by - 1)
        x1b, y1b = min(roi.shape[1], bx + bw + 1), min(roi.shape[0], by + bh + 1)
        comp = (labels[y0b:y1b, x0b:x1b] == i).astype(np.uint8)
        if area >= _MIN_AREA_FOR_SHAPE:  # below that circularity says nothing
            contours, _ = cv2.findContours(comp, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            # the contour runs through the boundary pixels' centres: add the half-pixel ring (pi) back
            perimeter = cv2.arcLength(contours[0], True) + math.pi
            if 4 * math.pi * area / perimeter**2 < _MIN_CIRCULARITY:
                continue
        # sub-pixel centre: black-hat weighted centroid over the blob grown by one pixel
        grown = cv2.dilate(comp, np.ones((3, 3), np.uint8)).astype(bool)
        wgt = np.clip(blackhat[y0b:y1b, x0b:x1b] - 0.5 * thr, 0, None) * grown
        s = wgt.sum()
        if s <= 0:
            continue
        gu = np.broadcast_to(uu[:, x0b:x1b], wgt.shape)
        gv = np.broadcast_to(vv[y0b:y1b, :], wgt.shape)
        centres.append([(wgt * gu).sum() / s, (wgt * gv).sum() / s])
        areas.append(area)
    if not centres:
        return empty
    centres = np.array(centres)
    areas = np.array(areas, np.float64)
    centres, areas = _collinear(centres, areas, tol=max(1.5, 0.5 * hole_px),
                                direction=np.array([band_line[1], -band_line[0]]))
    order = np.argsort(centres[:, 0])
    return centres[order], areas[order]


_RING_ANGLES = np.linspace(0, 2 * np.pi, 12, endpoint=False)
_RING_COS, _RING_SIN = np.cos(_RING_ANGLES), np.sin(_RING_ANGLES)


def _surrounded_many(roi: np.ndarray, inside: np.ndarray, size: np.ndarray, cu: np.ndarray, cv_: np.ndarray,
                     hole_px: float) -> np.ndarray:
    """A hole is darker than its surroundings in every direction (a dark strip or edge is not), for K
    blobs at once: (K,) bool.

    Samples 12 points on a ring around each blob's box centre (``cu``, ``cv_``, ROI pixels), of radius
    ``max(hole_px, size / 2 + 2)`` (``size`` the box's larger side); the darkest of them must still be
    brighter than the blob's mean ``inside`` by half the median contrast.
    """
    h, w = roi.shape
    rad = np.maximum(hole_px, 0.5 * (np.asarray(size, np.float64) - 1) + 2.0)[:, None]
    us = np.round(np.asarray(cu, np.float64)[:, None] - 0.5 + rad * _RING_COS).astype(int)
    vs = np.round(np.asarray(cv_, np.float64)[:, None] - 0.5 + rad * _RING_SIN).astype(int)
    np.clip(us, 0, w - 1, out=us)
    np.clip(vs, 0, h - 1, out=vs)
    ring = np.sort(roi[vs, us], axis=1).astype(np.float64)  # 12 values: the median is the middle two's mean
    contrast = 0.5 * (ring[:, 5] + ring[:, 6]) - inside
    return (contrast > 0) & (ring[:, 0] - inside > 0.5 * contrast)


def _collinear(pts: np.ndarray, areas: np.ndarray, tol: float, direction: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """The largest subset of points on one line within 10 degrees of ``direction`` (all pairs tried)."""
    if len(pts) <= 2:
        return pts, areas
    best = np.ones(len(pts), bool) if len(pts) == 1 else None
    best_count = 0
    for i in range(len(pts)):
        for j in range(i + 1, len(pts)):
            d = pts[j] - pts[i]
            if abs(d @ direction) < math.cos(math.radians(_MAX_LINE_ANGLE_DEG)) * np.linalg.norm(d):
                continue
            n = np.array([-d[1], d[0]]) / np.linalg.norm(d)
            inl = np.abs((pts - pts[i]) @ n) <= tol
            if inl.sum() > best_count:
                best, best_count = inl, int(inl.sum())
    if best is None:
        return pts[:1], areas[:1]
    return pts[best], areas[best]
