"""Collinear fragments of one pole joined into one segment, re-scored by the model.

A pole's silhouette is often cut across: by its own cross-arm, by the shading boundary on a round
surface, by wires, signs or branches in front of it. Each piece is then a segment of its own, scored
alone, and the pole is reported as its top half (a box that misses the labelled pole at IoU 0.5) or
not at all, and its lower half as a false positive. This is the grouping the seeds' Hough stage
(lines at 80-100 degrees) stands for: segments that lie on one near-vertical line, of about one width,
with small gaps between them, are one candidate body.

:func:`merge_collinear` grows each segment that the model accepts (score at least the decision
threshold) by the fragments on its image axis, one at a time, nearest first, and keeps a merge only
when the model, re-run on the merged segment's features (Hu invariants, area, orientation and the
pixel score of the union), still accepts it. The classifier decides; the geometry only proposes.
NumPy and OpenCV only.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from polenet.runtime.features import crop_features

__all__ = ["merge_collinear", "MERGE_DEFAULTS"]

#: the proposal rule (see :func:`merge_collinear`)
MERGE_DEFAULTS = {
    "max_tilt_deg": 25.0,      # the seed's image axis within this of vertical (the Hough stage's 80-100 deg, widened for roll)
    "offset_widths": 0.6,      # a fragment's centre line within this many seed widths of the seed's line
    "min_offset_px": 2.0,
    "width_ratio": (0.4, 2.5),  # a fragment's median width against the seed's
    "max_angle_deg": 20.0,     # an elongated fragment's own axis within this of the seed's
    "gap_widths": 3.0,         # the gap along the axis at most this many widths ...
    "gap_length": 0.25,        # ... or this fraction of the seed's length, whichever is larger
}


@dataclass
class _Shape:
    v0: float      # first row
    v1: float      # last row + 1
    a: float       # centre line u = a (v - vc) + uc
    uc: float
    vc: float
    width: float   # median row width, px
    n: int         # rows with pixels

    @property
    def length(self) -> float:
        return self.v1 - self.v0

    def u_at(self, v: float) -> float:
        return self.a * (v - self.vc) + self.uc

    @property
    def tilt_deg(self) -> float:
        return float(np.degrees(np.arctan(abs(self.a))))


def _shape(labels: np.ndarray, stat: np.ndarray, label: int) -> _Shape | None:
    x, y, w, h = (int(v) for v in stat[:4])
    crop = labels[y:y + h, x:x + w] == label
    counts = crop.sum(1)
    rows = np.nonzero(counts)[0]
    if len(rows) < 2:
        return None
    cols = np.arange(w, dtype=np.float64)
    centres = (crop[rows] * cols).sum(1) / counts[rows] + x
    first = crop[rows].argmax(1)
    last = w - 1 - crop[rows][:, ::-1].argmax(1)
    widths = (last - first + 1).astype(np.float64)
    vs = rows.astype(np.float64) + y
    wts = counts[rows].astype(np.float64)
    vc = float(np.average(vs, weights=wts))
    uc = float(np.average(centres, weights=wts))
    dv = vs - vc
    den = float((wts * dv * dv).sum())
    a = float((wts * dv * (centres - uc)).sum() / den) if den > 1e-9 else 0.0
    return _Shape(v0=float(y + rows[0]), v1=float(y + rows[-1] + 1), a=a, uc=uc, vc=vc,
                  width=float(np.median(widths)), n=len(rows))


def _proposes(seed: _Shape, frag: _Shape, p: dict) -> float | None:
    """The gap between the seed and a fragment on its line (px), or ``None`` when it is not one."""
    if seed.tilt_deg > p["max_tilt_deg"]:
        return None
    lo, hi = p["width_ratio"]
    if not lo <= frag.width / max(seed.width, 1.0) <= hi:
        return None
    if abs(frag.uc - seed.u_at(frag.vc)) > max(p["offset_widths"] * seed.width, p["min_offset_px"]):
        return None
    if frag.length >= 2.0 * frag.width and frag.n >= 4:
        if abs(np.degrees(np.arctan(frag.a) - np.arctan(seed.a))) > p["max_angle_deg"]:
            return None
    gap = max(frag.v0 - seed.v1, seed.v0 - frag.v1, 0.0)
    if gap > max(p["gap_widths"] * seed.width, p["gap_length"] * seed.length):
        return None
    return gap


def merge_collinear(labels: np.ndarray, stats: np.ndarray, scores: np.ndarray, threshold: float,
                    score_fn: Callable[[np.ndarray], np.ndarray], pole_prob: np.ndarray | None = None,
                    params: dict | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[list[int]]]:
    """Join the fragments of accepted near-vertical segments that lie on their image axis.

    Args:
        labels: ``(H, W)`` int32 labels ``1..n`` (:func:`~polenet.runtime.features.label_top_k`).
        stats: ``(n, 5)`` OpenCV ``[x, y, w, h, area]`` per label.
        scores: ``(n,)`` the model's score per segment.
        threshold: the decision threshold: only segments scoring at least this grow, and a merge is
            kept only when the merged segment scores at least this.
        score_fn: the model's classifier: ``(k, F)`` float32 features -> ``(k,)`` scores.
        pole_prob: the model's per-pixel probability, for models with the pixel-score feature.
        params: overrides of :data:`MERGE_DEFAULTS`.

    Returns:
        ``labels, stats, scores`` of the segments after merging (labels ``1..n'``, the surviving
        segments in their old order, a merged one in its seed's place, with its re-scored score),
        and for each output segment the input indices it was made of.
    """
    p = {**MERGE_DEFAULTS, **(params or {})}
    n = len(scores)
    groups = [[i] for i in range(n)]
    if n < 2:
        return labels, stats, np.asarray(scores), groups
    labels = labels.copy()
    stats = np.asarray(stats).copy()
    scores = np.asarray(scores, np.float64).copy()
    shapes = [_shape(labels, stats[i], i + 1) for i in range(n)]
    alive = np.ones(n, bool)
    for s in sorted(range(n), key=lambda i: -scores[i]):
        if not alive[s] or scores[s] < threshold or shapes[s] is None:
            continue
        tried: set[int] = set()
        while True:
            cands = []
            for c in range(n):
                if c == s or not alive[c] or c in tried or shapes[c] is None:
                    continue
                gap = _proposes(shapes[s], shapes[c], p)
                if gap is not None:
                    cands.append((gap, c))
            if not cands:
                break
            _, c = min(cands)
            tried.add(c)
            x0, y0 = min(stats[s, 0], stats[c, 0]), min(stats[s, 1], stats[c, 1])
            x1 = max(stats[s, 0] + stats[s, 2], stats[c, 0] + stats[c, 2])
            y1 = max(stats[s, 1] + stats[s, 3], stats[c, 1] + stats[c, 3])
            merged_stat = np.array([x0, y0, x1 - x0, y1 - y0, stats[s, 4] + stats[c, 4]], stats.dtype)
            box = labels[y0:y1, x0:x1]
            union = (box == s + 1) | (box == c + 1)
            prob = None if pole_prob is None else pole_prob[y0:y1, x0:x1]
            feats = crop_features(union, float(labels.size), prob)[None].astype(np.float32)
            new_score = float(np.asarray(score_fn(feats)).reshape(-1)[0])
            if new_score < threshold:
                continue
            box[union] = s + 1  # a view: relabels the fragment in ``labels``
            stats[s] = merged_stat
            scores[s] = new_score
            alive[c] = False
            groups[s] = groups[s] + groups[c]
            shapes[s] = _shape(labels, stats[s], s + 1)
            if shapes[s] is None:
                break
    keep = np.nonzero(alive)[0]
    lut = np.zeros(n + 1, np.int32)
    lut[keep + 1] = np.arange(1, len(keep) + 1, dtype=np.int32)
    return lut[labels], stats[keep], scores[keep].astype(np.float32), [groups[i] for i in keep]
