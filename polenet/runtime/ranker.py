"""A second-stage proposal ranker: more, tighter segments, re-scored by a learned MLP inside the ONNX file.

On real photos the model's segments are often a pole joined to what touches it (trees, wires, walls:
boxes 1.6x the pole's width) and its MLP, fitted on segments, does not rank tighter pieces above loose
ones (docs/evaluation.md, session 15). A model with metadata ``ranker`` adds, per image,

- the components of its segment mask cut at higher per-pixel pole probabilities (``cuts``), and
- the components of the per-pixel probability alone above ``prob_cuts`` (no colour or edge mask),

to its own (merged) segments, describes every proposal by the model's features, its own score and a
few box features (:data:`BOX_FEATURES`), and scores them with a second MLP that the file holds as a
graph branch (input ``ranker_features``, output ``ranker_scores``; :mod:`polenet.train.fit_ranker`
fits it). Overlapping proposals are suppressed by box IoU (``nms_iou``), higher score kept, and the
survivors are painted into one label image, lowest score first, so that a segment owns the pixels
it shares with a lower-scored one (a survivor left with too few pixels is dropped, or, where the ranker
says ``keep_covered``, reported with its own mask). NumPy and OpenCV only.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from polenet.runtime.features import (CONTEXT_OUTPUT, FEATURE_NAMES, PIXEL_SCORE, keep_segments, label_top_k,
                                      resample_labels, segment_features)
from polenet.runtime.rescore import Rescorer

__all__ = ["BOX_FEATURES", "CONTEXT_OUTPUT", "Ranker", "Proposals", "context_features", "feature_names",
           "make_proposals", "nms", "paint", "patches", "ranker_scores", "rank", "refine_boxes", "box_deltas",
           "scale_mask", "score_proposals", "soft_nms", "suppress", "suppression"]

#: a regressed box edge moves by at most this many of the proposal's width / height
MAX_DELTA = 3.0

#: the features the ranker adds to the model's own (in this order, after them)
BOX_FEATURES = ("log_height", "log_width", "log_aspect", "fill", "top", "bottom", "centre_x",
                "prob_outside", "prob_frac_09", "cut", "prob_only", "model_logit")

# CONTEXT_OUTPUT (from features): the graph output a context ranker reads (:func:`context_features`), the
# network's last feature map before its per-pixel head, ``(B, C, h, w)`` at a fraction of the working size

#: a context ranker's ring: the box grown by this much of its width / height on every side
CONTEXT_RING = 0.5


@dataclass(frozen=True)
class Ranker:
    """A model's proposal ranker (metadata ``ranker``)."""

    cuts: tuple[float, ...]
    prob_cuts: tuple[float, ...]
    nms_iou: float
    threshold: float
    features: tuple[str, ...]
    #: image patches for a convolutional ranker (input ``ranker_patches``, :func:`patches`): their side in
    #: pixels (0: the MLP on features alone) and the context around each box
    patch_size: int = 0
    patch_context: float = 0.15
    #: the branch also regresses each proposal's box (output ``ranker_boxes``, :func:`refine_boxes`): the
    #: reported box is the ranker's estimate of the pole's, which may reach beyond its visible segment
    regress: bool = False
    #: the model also run at these fractions of its working size, those proposals brought to the working
    #: size beside its own (:func:`make_proposals`' ``extra``): poles of other sizes resolved
    scales: tuple[float, ...] = ()
    #: suppression: 0 for greedy NMS at ``nms_iou``; > 0 for Gaussian soft-NMS (Bodla et al. 2017) of
    #: this sigma instead (:func:`soft_nms`: overlapping boxes' scores decayed, not removed)
    soft_sigma: float = 0.0
    #: a suppression survivor whose pixels higher-scored ones own (fewer than ``min_area`` left to it by
    #: :func:`paint`) is still reported, with its own mask, instead of dropped: the fit's held-out scoring
    #: keeps every survivor, and so does a detector that reports overlapping poles
    keep_covered: bool = False
    #: the ranker also reads the network's feature map (output :data:`CONTEXT_OUTPUT`, this many channels;
    #: 0: not), averaged over each proposal's box and the ring around it (:func:`context_features`), as
    #: features after the others (:func:`feature_names`)
    context: int = 0
    #: the network also run on the mirrored image (left-right), at the working size and at each of
    #: ``scales``: those proposals mirrored back join the others as :func:`make_proposals`' ``extra``
    flip: bool = False
    #: the reported boxes re-scored from the boxes around them after the suppression
    #: (:class:`polenet.runtime.rescore.Rescorer`; ``threshold`` is then on the new scores), else ``None``
    rescore: Rescorer | None = None

    def __post_init__(self):
        if not 0 <= self.context <= 1024:
            raise ValueError(f"ranker context must be 0-1024 channels, got {self.context}")
        if not 0.0 <= self.soft_sigma <= 10.0:
            raise ValueError(f"ranker soft_sigma must be in [0, 10] (0: greedy NMS), got {self.soft_sigma}")
        for f in self.scales:
            if not (0.1 <= f <= 4.0) or abs(f - 1.0) < 1e-6:
                raise ValueError(f"ranker scales must be in [0.1, 4] and not 1, got {f}")
        if not (self.patch_size == 0 or 16 <= self.patch_size <= 256) or not 0.0 <= self.patch_context <= 1.0:
            raise ValueError(f"ranker patch_size must be 0 or 16-256 and patch_context in [0, 1], got "
                             f"{self.patch_size}, {self.patch_context}")
        for t in self.cuts + self.prob_cuts:
            if not 0.0 <= t < 1.0:
                raise ValueError(f"ranker cuts must be in [0, 1), got {t}")
        if not 0.0 < self.nms_iou <= 1.0:
            raise ValueError(f"ranker nms_iou must be in (0, 1], got {self.nms_iou}")
        if self.regress and not self.patch_size:
            raise ValueError("a box-regressing ranker is a convolutional one (patch_size > 0)")
        if not 0.0 < self.threshold < 1.0:
            raise ValueError(f"ranker threshold must be in (0, 1), got {self.threshold}")
        if tuple(self.features) != feature_names(self.context):
            raise ValueError(f"ranker features {list(self.features)} are not this runtime's "
                             f"{list(feature_names(self.context))}")

    @classmethod
    def from_metadata(cls, value) -> "Ranker":
        d = json.loads(value) if isinstance(value, str) else dict(value)
        return cls(tuple(float(t) for t in d["cuts"]), tuple(float(t) for t in d["prob_cuts"]),
                   float(d["nms_iou"]), float(d["threshold"]), tuple(d["features"]), int(d.get("patch_size", 0)),
                   float(d.get("patch_context", 0.15)), bool(d.get("regress", False)),
                   tuple(float(f) for f in d.get("scales", ())), float(d.get("soft_sigma", 0.0)),
                   bool(d.get("keep_covered", False)), int(d.get("context", 0)), bool(d.get("flip", False)),
                   Rescorer.from_metadata(d["rescore"]) if d.get("rescore") is not None else None)

    def to_json(self) -> str:
        d = {"cuts": list(self.cuts), "prob_cuts": list(self.prob_cuts), "nms_iou": self.nms_iou,
             "threshold": self.threshold, "features": list(self.features),
             "patch_size": self.patch_size, "patch_context": self.patch_context}
        if self.regress:  # (older files and runtimes: no key)
            d["regress"] = True
        if self.scales:
            d["scales"] = list(self.scales)
        if self.soft_sigma:  # (older files and runtimes: no key, greedy NMS)
            d["soft_sigma"] = self.soft_sigma
        if self.keep_covered:  # (older files and runtimes: no key, covered survivors dropped)
            d["keep_covered"] = True
        if self.context:  # (older files and runtimes: no key, no feature map read)
            d["context"] = self.context
        if self.flip:  # (older files and runtimes: no key, no mirrored run)
            d["flip"] = True
        if self.rescore is not None:  # (older files: no key, the suppression's scores reported)
            d["rescore"] = self.rescore.to_dict()
        return json.dumps(d)


def feature_names(context: int = 0) -> tuple[str, ...]:
    """The ranker's input features: the model's 11 (with the pixel score), then :data:`BOX_FEATURES`, then
    for a context ranker of ``context`` channels each channel's mean over the box and over its ring
    (:func:`context_features`)."""
    ctx = tuple(f"context_box_{c}" for c in range(context)) + tuple(f"context_ring_{c}" for c in range(context))
    return FEATURE_NAMES + (PIXEL_SCORE,) + BOX_FEATURES + ctx


def context_features(fmap: np.ndarray, boxes: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Each box's mean of the feature map ``fmap`` ``(C, h, w)`` over the box and over its ring (the box
    grown by :data:`CONTEXT_RING` of its size on every side, the box left out; the box's own mean where
    the ring is off the map): ``(n, 2C)`` float32. ``boxes`` ``(n, 4)`` x0 y0 x1 y1 are in pixels of an
    image of ``size`` = ``(W, H)``, which the map covers whole (its cells are ``W / w`` by ``H / h``
    pixels); a box covers the cells its centre-sampled extent overlaps, at least one. Sums from one
    integral image per channel: the cost does not grow with the boxes' size."""
    f = np.asarray(fmap, np.float32)
    if f.ndim != 3:
        raise ValueError(f"a context map must be (C, h, w), got shape {f.shape}")
    c, h, w = f.shape
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    if not len(b):
        return np.zeros((0, 2 * c), np.float32)
    integral = np.zeros((c, h + 1, w + 1), np.float64)
    np.cumsum(np.cumsum(f, 1, dtype=np.float64), 2, out=integral[:, 1:, 1:])
    sx, sy = w / float(size[0]), h / float(size[1])

    def cells(x0, y0, x1, y1):
        a0 = np.clip(np.floor(x0 * sx), 0, w - 1).astype(np.int64)
        b0 = np.clip(np.floor(y0 * sy), 0, h - 1).astype(np.int64)
        a1 = np.maximum(np.clip(np.ceil(x1 * sx), 0, w).astype(np.int64), a0 + 1)
        b1 = np.maximum(np.clip(np.ceil(y1 * sy), 0, h).astype(np.int64), b0 + 1)
        total = integral[:, b1, a1] - integral[:, b0, a1] - integral[:, b1, a0] + integral[:, b0, a0]
        return total, ((a1 - a0) * (b1 - b0)).astype(np.float64)

    inner, n_in = cells(*b.T)
    gw, gh = (b[:, 2] - b[:, 0]) * CONTEXT_RING, (b[:, 3] - b[:, 1]) * CONTEXT_RING
    outer, n_out = cells(b[:, 0] - gw, b[:, 1] - gh, b[:, 2] + gw, b[:, 3] + gh)
    ring_n = n_out - n_in
    box_mean = inner / n_in
    ring = np.where(ring_n > 0, (outer - inner) / np.maximum(ring_n, 1.0), box_mean)
    return np.concatenate([box_mean.T, ring.T], 1).astype(np.float32)


@dataclass
class Proposals:
    """One image's proposals: each a label value of one of the label images."""

    label_images: list[np.ndarray]  # (H, W) int32 each
    source: np.ndarray               # (n,) index into label_images
    label: np.ndarray                # (n,) label value in that image
    boxes: np.ndarray                # (n, 4) x0 y0 x1 y1 (exclusive)
    features: np.ndarray             # (n, len(feature_names())) float32
    own_scores: np.ndarray           # (n,) the model's score


def _logit(p: np.ndarray) -> np.ndarray:
    p = np.clip(np.asarray(p, np.float64), 1e-6, 1 - 1e-6)
    return np.log(p) - np.log1p(-p)


def make_proposals(labels: np.ndarray, stats: np.ndarray, scores: np.ndarray, segment_mask: np.ndarray,
                   pole_prob: np.ndarray, ranker: Ranker, score_fn: Callable[[np.ndarray], np.ndarray],
                   top_k: int, min_area: int, extra: list[dict] = (), context: np.ndarray | None = None
                   ) -> Proposals:
    """The model's segments (``labels``, ``stats``, ``scores``) and the cut masks' components, described.

    ``score_fn`` is the model's classifier on its features (:func:`~polenet.runtime.features.score_segments`).
    ``extra``: the model's outputs at other working sizes (dicts with ``labels``, ``stats``,
    ``segment_mask``, ``pole_prob``; ``ranker.scales`` and ``ranker.flip``): their segments and cut components, each labelled
    at its own size (``min_area`` scaled by the area ratio) and brought to this size, join the proposals
    as new ones (described and scored here, as the cut ones are).
    ``context``: the network's feature map ``(C, h, w)`` (output :data:`CONTEXT_OUTPUT`), which a context
    ranker (``ranker.context`` = C) needs: :func:`context_features` of every proposal's box join its features.
    """
    if ranker.context:
        if context is None:
            raise ValueError(f"this ranker reads the network's {CONTEXT_OUTPUT} map: pass it")
        if np.ndim(context) != 3 or np.shape(context)[0] != ranker.context:
            raise ValueError(f"the ranker reads {ranker.context} context channels, the map is "
                             f"{np.shape(context)}")
    prob = np.asarray(pole_prob, np.float32)
    h, w = labels.shape
    seg = np.asarray(segment_mask) > 0
    sets = [(labels, np.asarray(stats), np.asarray(scores, np.float64), 0.0, 0.0)]
    levels = [(t, 0.0) for t in ranker.cuts] + [(t, 1.0) for t in ranker.prob_cuts]
    for t, from_prob in levels:
        m = (prob > t) if from_prob else (seg & (prob > t))
        lab, st = label_top_k(m.astype(np.uint8), top_k, min_area)
        if len(st):
            sets.append((lab, st, None, t, from_prob))
    for e in extra:
        eprob, eseg = np.asarray(e["pole_prob"], np.float32), np.asarray(e["segment_mask"]) > 0
        small = max(1, int(round(min_area * eprob.size / prob.size)))
        found = [(e["labels"], np.asarray(e["stats"]), 0.0, 0.0)]
        for t, from_prob in levels:
            m = (eprob > t) if from_prob else (eseg & (eprob > t))
            found.append((*label_top_k(m.astype(np.uint8), top_k, small), t, from_prob))
        for lab, st, t, from_prob in found:
            if not len(st):
                continue
            lab, st = resample_labels(lab, st, (w, h))
            lab, st = keep_segments(lab, st, st[:, 4] >= max(1, min_area))
            if len(st):
                sets.append((lab, st, None, t, from_prob))
    feats_of = [segment_features(lab, len(st), st, prob)[0] for lab, st, *_ in sets]
    new = [k for k, (_, st, sc, *_) in enumerate(sets) if sc is None and len(st)]
    if new:  # the model's scores of every cut's proposals in one call
        scored = np.split(np.asarray(score_fn(np.concatenate([feats_of[k] for k in new])), np.float64),
                          np.cumsum([len(feats_of[k]) for k in new])[:-1])
        sets = [(lab, st, scored[new.index(k)] if k in new else sc, t, fp)
                for k, (lab, st, sc, t, fp) in enumerate(sets)]
    images, src, ids, boxes, feats, own = [], [], [], [], [], []
    for k, (lab, st, sc, t, from_prob) in enumerate(sets):
        images.append(lab)
        if not len(st):
            continue
        f = feats_of[k]
        for i, (x, y, bw, bh, area) in enumerate(np.asarray(st, np.int64)):
            inside = lab[y:y + bh, x:x + bw] == i + 1
            pbox = prob[y:y + bh, x:x + bw]
            out = pbox[~inside]
            extra = [np.log(bh / h), np.log(bw / w), np.log(bh / bw), area / float(bw * bh), y / h, (y + bh) / h,
                     (x + bw / 2) / w, float(out.mean()) if out.size else 0.0, float((pbox[inside] > 0.9).mean()),
                     t, from_prob, float(_logit(sc[i]))]
            src.append(k)
            ids.append(i + 1)
            boxes.append([x, y, x + bw, y + bh])
            feats.append(np.concatenate([f[i], extra]))
            own.append(sc[i])
    n_f = len(feature_names())
    boxes = np.array(boxes, float).reshape(-1, 4)
    feats = np.array(feats, np.float32).reshape(-1, n_f)
    if ranker.context:
        feats = np.concatenate([feats, context_features(context, boxes, (w, h))], 1)
    return Proposals(images, np.array(src, np.int64), np.array(ids, np.int64), boxes, feats, np.array(own, np.float64))


def nms(boxes: np.ndarray, scores: np.ndarray, iou: float) -> np.ndarray:
    """Indices kept by greedy non-maximum suppression (box IoU above ``iou`` suppressed), best first."""
    from polenet.evaluate.matching import box_iou_matrix

    order = np.argsort(-np.asarray(scores), kind="stable")
    if not len(order):
        return order
    ious = box_iou_matrix(boxes, boxes)
    gone = np.zeros(len(boxes), bool)
    keep = []
    for i in order:
        if not gone[i]:
            keep.append(i)
            gone |= ious[i] > iou
    return np.array(keep, np.int64)


#: soft-NMS stops once the best remaining (decayed) score is below this
SOFT_FLOOR = 0.01


def soft_nms(boxes: np.ndarray, scores: np.ndarray, sigma: float, floor: float = SOFT_FLOOR, linear: float = 0.0
             ) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian soft-NMS (Bodla et al. 2017): take the best remaining box, decay every other remaining
    box's score by ``exp(-IoU^2 / sigma)`` with it, repeat until the best remaining score is below
    ``floor``. Returns the indices taken (best first) and all the boxes' scores after the decay. With
    ``linear`` > 0 the paper's linear form instead: ``1 - IoU`` where the IoU is above ``linear``."""
    from polenet.evaluate.matching import box_iou_matrix

    s = np.asarray(scores, np.float64).copy()
    if not len(s):
        return np.zeros(0, np.int64), s
    ious = box_iou_matrix(boxes, boxes)
    alive = np.ones(len(s), bool)
    keep = []
    while alive.any():
        i = int(np.argmax(np.where(alive, s, -1.0)))
        if s[i] < floor:
            break
        keep.append(i)
        alive[i] = False
        decay = np.where(ious[i] > linear, 1.0 - ious[i], 1.0) if linear else np.exp(-ious[i] ** 2 / sigma)
        s = np.where(alive, s * decay, s)
    return np.array(keep, np.int64), s


def paint(props: Proposals, keep: np.ndarray, scores: np.ndarray, min_area: int, which: bool = False,
          covered: bool = False) -> tuple:
    """The kept proposals as one label image: ``labels`` (1..n by decreasing score), OpenCV ``stats``
    ``(n, 5)`` and ``scores`` ``(n,)``. Painted lowest score first, so a proposal owns the pixels it
    shares with a lower-scored one; a proposal left with fewer than ``min_area`` pixels is dropped, or
    with ``covered`` kept with its own mask, which ``labels`` does not hold. With ``which`` also each
    label's proposal index and those own masks: ``{label index: (x0, y0, mask crop)}``."""
    h, w = props.label_images[0].shape
    out = np.zeros((h, w), np.int32)
    keep = np.asarray(keep, np.int64)
    order = keep[np.argsort(-scores[keep], kind="stable")]  # best first: label 1 is the best
    for rank in range(len(order) - 1, -1, -1):
        j = order[rank]
        x0, y0, x1, y1 = (int(v) for v in props.boxes[j])
        lab = props.label_images[props.source[j]][y0:y1, x0:x1]
        out[y0:y1, x0:x1][lab == props.label[j]] = rank + 1
    stats, kept, index, own, lut = [], [], [], {}, np.zeros(len(order) + 1, np.int32)
    for rank, j in enumerate(order):
        x0, y0, x1, y1 = (int(v) for v in props.boxes[j])
        crop = (out[y0:y1, x0:x1] == rank + 1).astype(np.uint8)
        area = int(cv2.countNonZero(crop))
        mine = area >= max(1, min_area)
        if not mine:
            if not covered:
                continue
            crop = (props.label_images[props.source[j]][y0:y1, x0:x1] == props.label[j]).astype(np.uint8)
            area = int(cv2.countNonZero(crop))
            if area < max(1, min_area):
                continue
        bx, by, bw, bh = cv2.boundingRect(crop)
        if mine:
            lut[rank + 1] = len(kept) + 1
        else:
            own[len(kept)] = (bx + x0, by + y0, crop[by:by + bh, bx:bx + bw] > 0)
        stats.append((bx + x0, by + y0, bw, bh, area))
        kept.append(scores[j])
        index.append(j)
    res = lut[out], np.array(stats, np.int64).reshape(-1, 5), np.array(kept, np.float64)
    return res + (np.array(index, np.int64), own) if which else res


def scale_mask(x0: int, y0: int, crop: np.ndarray, size: tuple[int, int], to: tuple[int, int]
               ) -> tuple[int, int, np.ndarray]:
    """An own mask of :func:`paint` (``crop`` at ``x0, y0`` in an image of ``size`` = ``(w, h)``) brought
    to an image of size ``to``: nearest neighbour up, any covered pixel down (a thin mask keeps a line of
    pixels); the crop trimmed to its pixels (empty where none is left)."""
    (w, h), (tw, th) = size, to
    fx, fy = tw / w, th / h
    ch, cw = crop.shape
    a0, b0 = min(tw - 1, int(np.floor(x0 * fx))), min(th - 1, int(np.floor(y0 * fy)))
    a1, b1 = min(tw, max(a0 + 1, int(np.ceil((x0 + cw) * fx)))), min(th, max(b0 + 1, int(np.ceil((y0 + ch) * fy))))
    down = fx < 1.0 or fy < 1.0
    r = cv2.resize(crop.astype(np.float32), (a1 - a0, b1 - b0),
                   interpolation=cv2.INTER_AREA if down else cv2.INTER_NEAREST) > 0
    if not r.any():
        return a0, b0, np.zeros((0, 0), bool)
    bx, by, bw, bh = cv2.boundingRect(r.astype(np.uint8))
    return a0 + bx, b0 + by, r[by:by + bh, bx:bx + bw]


def ranker_scores(model, features: np.ndarray, patches: np.ndarray | None = None, boxes: bool = False):
    """The file's ranker branch on proposal features ``(n, R)`` float32 (and, for a convolutional
    ranker, their :func:`patches` ``(n, 5, S, S)`` uint8) -> ``(n,)`` scores; with ``boxes`` (a
    box-regressing ranker) also its ``(n, 4)`` box deltas (:func:`refine_boxes`)."""
    session = getattr(model, "session", model)
    feats = np.ascontiguousarray(features, np.float32)
    if not len(feats):
        return (np.zeros(0, np.float64), np.zeros((0, 4), np.float64)) if boxes else np.zeros(0, np.float64)
    width = next(i.shape[1] for i in session.get_inputs() if i.name == "features")
    feeds = {"image": np.zeros((1, 8, 8, 3), np.float32), "white_level": np.array([255.0], np.float32),
             "features": np.zeros((0, int(width)), np.float32), "ranker_features": feats}
    if patches is not None:
        feeds["ranker_patches"] = np.ascontiguousarray(patches, np.uint8)
    out = session.run(["ranker_scores", "ranker_boxes"] if boxes else ["ranker_scores"], feeds)
    if boxes:
        return out[0].astype(np.float64), out[1].astype(np.float64).reshape(-1, 4)
    return out[0].astype(np.float64)


def _edge_scale(b: np.ndarray) -> np.ndarray:
    """``(n, 4)``: each box's width, height, width, height (at least 1), the unit of its edges' moves."""
    return np.maximum(np.stack([b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]] * 2, 1), 1.0)


def box_deltas(boxes: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """The deltas that take ``boxes`` ``(n, 4)`` x0 y0 x1 y1 to ``targets``: each edge's move, over the
    box's width (x) or height (y), clipped to +-:data:`MAX_DELTA` (the inverse of :func:`refine_boxes`)."""
    b, t = np.asarray(boxes, np.float64).reshape(-1, 4), np.asarray(targets, np.float64).reshape(-1, 4)
    return np.clip((t - b) / _edge_scale(b), -MAX_DELTA, MAX_DELTA)


def refine_boxes(boxes: np.ndarray, deltas: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Boxes ``(n, 4)`` moved by the ranker's ``deltas`` (:func:`box_deltas`), rounded to whole pixels
    and kept inside the image of ``size`` = ``(w, h)``, at least one pixel wide and tall."""
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    d = np.clip(np.asarray(deltas, np.float64).reshape(-1, 4), -MAX_DELTA, MAX_DELTA)
    r = np.round(b + d * _edge_scale(b))
    w, h = size
    r[:, [0, 2]] = np.clip(r[:, [0, 2]], 0, w)
    r[:, [1, 3]] = np.clip(r[:, [1, 3]], 0, h)
    r[:, 0] = np.minimum(r[:, 0], w - 1)
    r[:, 1] = np.minimum(r[:, 1], h - 1)
    r[:, 2] = np.maximum(r[:, 2], r[:, 0] + 1)
    r[:, 3] = np.maximum(r[:, 3], r[:, 1] + 1)
    return r


def rank(model, ranker: Ranker, labels: np.ndarray, stats: np.ndarray, scores: np.ndarray,
         segment_mask: np.ndarray, pole_prob: np.ndarray, score_fn: Callable[[np.ndarray], np.ndarray],
         top_k: int, min_area: int, image: np.ndarray | None = None, white_level: float = 255.0,
         extra: list[dict] = (), context: np.ndarray | None = None
         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, dict]:
    """One image's segments replaced by its ranked, suppressed and painted proposals (module doc):
    ``labels``, ``stats``, ``scores``, for a box-regressing ranker each segment's refined box ``(n, 4)``
    (else ``None``; suppression then runs on the refined boxes), and :func:`paint`'s own masks of the
    covered survivors (``ranker.keep_covered``; else empty). ``image`` (at the labels' size) and its
    ``white_level`` are needed by a convolutional ranker; ``extra``: the model's outputs at
    ``ranker.scales`` and ``context``: the network's feature map of a context ranker (:func:`make_proposals`)."""
    props = make_proposals(labels, stats, scores, segment_mask, pole_prob, ranker, score_fn, top_k, min_area,
                           extra, context)
    s, boxes = score_proposals(model, ranker, props, pole_prob, image, white_level)
    _, labels, stats, scores, index, own = suppress(props, s, boxes, ranker, min_area)
    if ranker.rescore is not None and len(index):
        labels, stats, scores, index, own = _rescored(ranker.rescore, labels, stats, scores, index, own, boxes)
    return (labels, stats, scores, (boxes[index].astype(np.int64).reshape(-1, 4) if ranker.regress else None),
            own)


def _rescored(rescore: Rescorer, labels: np.ndarray, stats: np.ndarray, scores: np.ndarray, index: np.ndarray,
              own: dict, boxes: np.ndarray) -> tuple:
    """:func:`paint`'s outputs with the scores of ``rescore`` (on the reported ``boxes[index]``), the labels
    renumbered so that label 1 is again the best."""
    h, w = labels.shape
    new = rescore(scores, boxes[index], (w, h))
    perm = np.argsort(-new, kind="stable")  # new position -> old label index
    at = np.empty_like(perm)
    at[perm] = np.arange(len(perm))          # old label index -> new position
    lut = np.concatenate([[0], at + 1]).astype(labels.dtype)
    return (lut[labels], stats[perm], new[perm], index[perm], {int(at[k]): v for k, v in own.items()})


def score_proposals(model, ranker: Ranker, props: Proposals, pole_prob: np.ndarray, image: np.ndarray | None = None,
                    white_level: float = 255.0) -> tuple[np.ndarray, np.ndarray]:
    """The ranker branch on one image's proposals: their scores ``(n,)`` and the boxes the detector reports
    ``(n, 4)`` (a box-regressing ranker's moved ones, :func:`refine_boxes`, else the proposals' own).
    ``image`` (at the proposals' size) and its ``white_level`` are needed by a convolutional ranker."""
    pt = None
    if ranker.patch_size:
        if image is None:
            raise ValueError("this ranker scores image patches: pass the image")
        pt = patches(image, white_level, pole_prob, props, ranker.patch_size, ranker.patch_context)
    if not ranker.regress:
        return ranker_scores(model, props.features, pt), props.boxes
    s, d = ranker_scores(model, props.features, pt, boxes=True)
    h, w = props.label_images[0].shape
    return s, refine_boxes(props.boxes, d, (w, h))


def suppress(props: Proposals, scores: np.ndarray, boxes: np.ndarray, ranker: Ranker, min_area: int
             ) -> tuple[np.ndarray, ...]:
    """The ranker's last step on scored proposals: :func:`nms` at ``ranker.nms_iou`` (or, where the
    ranker says so, :func:`soft_nms` of ``ranker.soft_sigma``, whose decayed scores are the reported ones)
    on ``boxes`` (the proposals' own, or a regressing ranker's moved ones), then :func:`paint` (covered
    survivors kept where ``ranker.keep_covered``). Returns the survivors' indices and :func:`paint`'s
    ``labels``, ``stats``, ``scores``, proposal index of each label and own masks."""
    keep, scores = suppression(boxes, scores, ranker.nms_iou, ranker.soft_sigma)
    return (keep,) + paint(props, keep, scores, min_area, which=True, covered=ranker.keep_covered)


def suppression(boxes: np.ndarray, scores: np.ndarray, nms_iou: float, soft_sigma: float = 0.0
                ) -> tuple[np.ndarray, np.ndarray]:
    """The indices a ranker's suppression keeps (best first) and the scores it reports: :func:`nms` at
    ``nms_iou`` and the scores as they are, or with ``soft_sigma`` > 0 :func:`soft_nms` and its decayed
    scores (:func:`suppress` and the fit's held-out scoring both go through here)."""
    if soft_sigma:
        return soft_nms(boxes, scores, soft_sigma)
    return nms(boxes, scores, nms_iou), np.asarray(scores)


def patches(image: np.ndarray, white_level: float, pole_prob: np.ndarray, props: Proposals, size: int = 48,
            context: float = 0.15) -> np.ndarray:
    """Each proposal's image patch: ``(n, 5, size, size)`` uint8, the BGR image (scaled by ``white_level``
    to 0-255), the proposal's mask and the per-pixel probability, over its box grown by ``context`` of
    its size on every side, resized (area interpolation) to ``size`` x ``size``."""
    h, w = image.shape[:2]
    img8 = np.clip(image.astype(np.float32) * (255.0 / float(white_level)), 0, 255).astype(np.uint8)
    prob8 = np.clip(np.asarray(pole_prob, np.float32) * 255.0, 0, 255).astype(np.uint8)
    out = np.zeros((len(props.boxes), 5, size, size), np.uint8)
    for j, (x0, y0, x1, y1) in enumerate(props.boxes.astype(np.int64)):
        mx, my = max(2, int(round(context * (x1 - x0)))), max(2, int(round(context * (y1 - y0))))
        a0, b0, a1, b1 = max(0, x0 - mx), max(0, y0 - my), min(w, x1 + mx), min(h, y1 + my)
        lab = props.label_images[props.source[j]][b0:b1, a0:a1]
        two = np.dstack([((lab == props.label[j]) * 255).astype(np.uint8), prob8[b0:b1, a0:a1]])
        out[j, :3] = cv2.resize(img8[b0:b1, a0:a1], (size, size), interpolation=cv2.INTER_AREA).transpose(2, 0, 1)
        out[j, 3:] = cv2.resize(two, (size, size), interpolation=cv2.INTER_AREA).transpose(2, 0, 1)
    return out
