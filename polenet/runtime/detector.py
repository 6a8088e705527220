"""``polenet.Detector``: a stereo pair in, poles, cross-arms, holes and nuts in 3D out.

NumPy, OpenCV and onnxruntime only. The exported model (ONNX) runs the learned pixel stage on both
images in one batch; connected components and Hu features are computed here (OpenCV); the model's
learned MLP scores the segments; the classical geometry (:mod:`polenet.runtime.pole`,
:mod:`polenet.crossarm`) turns the pole segments into 3D.
"""
from __future__ import annotations

import logging
import math
import os
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import cv2
import numpy as np

from polenet.errors import InputError
from polenet.imageio import as_bgr, white_level
from polenet.runtime.depth_step import depth_step
from polenet.runtime.exposure import Exposure
from polenet.runtime.features import keep_segments, resample_labels, run_perception, score_segments
from polenet.runtime.fusion import StereoFusion, candidate_features, verified
from polenet.runtime.merge import merge_collinear
from polenet.runtime.model import OnnxModel
from polenet.runtime.ranker import CONTEXT_OUTPUT, Ranker, rank, scale_mask
from polenet.runtime.result import (Candidate, CrossarmDetection, DetectionResult, HoleDetection,
                                    PoleDetection, View2D)
from polenet.spec import PoleSpec, load_spec
from polenet.stereo.rig import StereoRig

__all__ = ["Detector", "DetectionResult"]

log = logging.getLogger(__name__)


@dataclass
class _Segments:
    """The classified segments of one image."""

    labels: np.ndarray   # (H, W) int32, 0 background, 1..n
    stats: np.ndarray    # (n, 5) OpenCV [x, y, w, h, area]
    scores: np.ndarray   # (n,) float32
    #: (n, 4) x0 y0 x1 y1: a box-regressing ranker's box of each pole (else the segment's own box)
    boxes: np.ndarray | None = None
    #: segment index -> (x0, y0, mask crop): a segment whose pixels higher-scored ones own, kept with its
    #: own mask (a ranker's ``keep_covered``); ``labels`` holds none of its pixels
    own: dict = field(default_factory=dict)

    def mask(self, i: int) -> np.ndarray:
        if i in self.own:
            x0, y0, crop = self.own[i]
            m = np.zeros(self.labels.shape, bool)
            m[y0:y0 + crop.shape[0], x0:x0 + crop.shape[1]] = crop
            return m
        return self.labels == (i + 1)

    def bbox(self, i: int) -> list[int]:
        if self.boxes is not None:
            return [int(v) for v in self.boxes[i]]
        x, y, w, h = (int(v) for v in self.stats[i, :4])
        return [x, y, x + w, y + h]

    def segment_bbox(self, i: int) -> list[int]:
        """The segment's own box (its mask's extent), whatever :meth:`bbox` reports."""
        x, y, w, h = (int(v) for v in self.stats[i, :4])
        return [x, y, x + w, y + h]


def _unflip(out: dict) -> dict:
    """A mirrored image's perception (:meth:`Detector.perceive`'s dict) mirrored back: labels, stats and the
    maps a ranker's proposals read."""
    labels = np.ascontiguousarray(out["labels"][:, ::-1])
    stats = np.array(out["stats"], np.int64, copy=True).reshape(-1, 5)
    stats[:, 0] = labels.shape[1] - stats[:, 0] - stats[:, 2]
    back = dict(out, labels=labels, stats=stats)
    for k in ("segment_mask", "pole_prob"):
        if k in out:
            back[k] = np.ascontiguousarray(out[k][:, ::-1])
    return back


class Reach(NamedTuple):
    """How far the graph's maps see, and the column grids a window of the image must keep
    (:func:`receptive_radius`)."""

    reach: int           #: working-size pixels a pixel of the segment mask and pole probability sees
    align: int           #: a window starts on a multiple of this (the poolings' cells)
    width_multiple: int  #: windows only of images whose width is a multiple of this (a stride-s PixelNet
    #: upsamples its ceil(W / s) cells bilinearly to W: the same sampling for every width divisible by s only)


def receptive_radius(perception_config) -> Reach | None:
    """How far (working-size pixels) a pixel of the graph's segment mask and pole probability sees, and
    the grids its poolings put on the columns. The colour stage is per pixel, the edges reach 1 +
    ``steps`` pixels, the line votes half their length (and a pooling cell), the dilated PixelNet the
    sum of its dilations and its stem, times its stride. ``None`` where it is not known (no or
    unreadable config, a PixelNet of another ``arch``). Checked against the whole image:
    ``tests/runtime/test_right_window.py``."""
    import json

    try:
        cfg = json.loads(perception_config) if isinstance(perception_config, str) else perception_config
        if not isinstance(cfg, dict):
            return None
        edges = 1 + int((cfg.get("edges") or {}).get("steps", 8))
        lines = cfg.get("lines") or {}
        line_stride = int(lines.get("stride", 2))
        reach = edges + int(lines.get("length", 31)) // 2 + line_stride
        align, multiple = line_stride, 1
        net = cfg.get("pixelnet")
        if net:
            if net.get("arch", "dilated") != "dilated":
                return None
            stride = int(net.get("stride", 2))
            reach = max(reach, (sum(int(d) for d in net.get("dilations", (1, 2, 4, 8, 16))) + 2) * stride + edges)
            align *= stride
            multiple = stride
        return Reach(int(reach) + 2, max(1, int(align)), max(1, int(multiple)))
    except (ValueError, TypeError, AttributeError):
        return None


def _stored(model: OnnxModel, key: str, parse):
    """A runtime part the model's metadata ``key`` stores, read by ``parse``; ``None`` where there is none.
    Unreadable metadata is an ``InputError`` naming the file."""
    value = model.metadata.get(key)
    if value is None:
        return None
    try:
        return parse(value)
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(model.path, f"unreadable {key} metadata: {exc}") from None


PARTNER_FRACTION = 0.6   # right partners down to this fraction of the threshold (see Detector)


class Detector:
    """The runtime detector.

    Args:
        model: a loaded :class:`~polenet.runtime.model.OnnxModel`.
        rig: the default stereo rig (``detect`` may pass another); ``None``: 2D only unless given.
        spec: the pole spec (diameter gate, cross-arm sizes, nut offsets).
        threshold: the decision threshold; ``None`` takes the model's own (metadata).
        sigma_px: pixel noise used for the covariances.
        verify_threshold: in a stereo pair, a segment scoring at least this (but under ``threshold``)
            is a pole when its stereo measurement verifies it: paired with a right segment, measured
            in 3D, the diameter inside the pole spec's range and the two cameras' radii within
            ``VERIFY_RADIUS_AGREEMENT`` of each other (a pole is round). ``None`` takes the model's
            metadata ``verify_threshold`` where it has one and ``threshold`` is not given, else
            ``threshold`` (off).
        merge: join the collinear fragments of an accepted near-vertical segment (cut by its
            cross-arm, its shading, wires) into one segment when the model accepts the union
            (:func:`polenet.runtime.merge.merge_collinear`).
        partner_threshold: in a stereo pair, right segments scoring at least this are the candidate
            partners of the left poles (a right segment is never a pole by itself: it gives the left
            pole its 3D). A partner under the left threshold whose 3D fails the pole spec's diameter
            gate is not used: the left pole is kept, in 2D. ``None``: ``PARTNER_FRACTION`` x ``threshold``.
        fusion: the stereo score (:mod:`polenet.runtime.fusion`): ``"model"`` (default) takes the model's
            metadata ``stereo_fusion`` where it has one; ``None`` turns it off; or a
            :class:`~polenet.runtime.fusion.StereoFusion`. With it, in a stereo pair every left segment
            scoring at least its ``floor`` is measured, its ``score`` is the fused probability, the
            decision threshold applies to that, and the stored verification is off. A
            ``verify_threshold`` given here turns the model's stored fusion off.
        exposure: the input's exposure normalisation (:mod:`polenet.runtime.exposure`): ``"model"``
            (default) takes the model's metadata ``exposure`` where it has one; ``None`` turns it off; or
            an :class:`~polenet.runtime.exposure.Exposure`. One gain per pair (the left image's), on the
            network's input only.
        ranker: the second-stage proposal ranker (:mod:`polenet.runtime.ranker`): ``"model"`` (default)
            takes the model's metadata ``ranker`` where it has one; ``None`` turns it off. With it, the
            segments are the ranked proposals and their scores the ranker's, and the decision threshold
            (unless given) is the ranker's; the collinear merge still decides by the model's own.
        right_window: in a stereo pair, run the network on the right image only over the columns where a
            partner of a left candidate can lie (:func:`polenet.runtime.pole.partner_window`, widened by
            the network's reach, :func:`receptive_radius`), and not at all when the left image has no
            candidate; the left image goes first. Inside the window, beyond the graph's reach from its
            edges, the network's output is the whole image's; a segment that may be a partner and
            reaches into the edges sends the right image whole (docs/perception.md, session 30). Off
            where the model's reach is not known (a PixelNet other than the dilated one) or with a ranker.
    """

    def __init__(self, model: OnnxModel, rig: StereoRig | None = None, spec: PoleSpec | None = None,
                 threshold: float | None = None, sigma_px: float = 0.25, verify_threshold: float | None = None,
                 merge: bool = True, partner_threshold: float | None = None, fusion="model", exposure="model",
                 ranker="model", right_window: bool = True):
        self.model = model
        self.merge = bool(merge)
        self.rig = rig
        self.spec = spec if spec is not None else load_spec(None)
        meta = model.metadata
        if isinstance(ranker, str) and ranker == "model":
            ranker = _stored(model, "ranker", Ranker.from_metadata)
            if ranker is not None:
                if not {"ranker_scores", "pole_prob"} <= set(model.output_names()):
                    raise InputError(model.path, "metadata names a ranker but the graph has no ranker_scores "
                                                 "or pole_prob output")
                optional = {i.name for i in model.session.get_overridable_initializers()}
                if ranker.patch_size and "ranker_patches" not in optional:
                    raise InputError(model.path, "metadata names a patch ranker but the graph has no "
                                                 "ranker_patches input")
                if ranker.context and CONTEXT_OUTPUT not in model.output_names():
                    raise InputError(model.path, f"metadata names a context ranker but the graph has no "
                                                 f"{CONTEXT_OUTPUT} output")
        if ranker is not None and not isinstance(ranker, Ranker):
            raise ValueError(f"ranker must be 'model', None or a Ranker, got {ranker!r}")
        self.ranker = ranker
        #: the model's own threshold: the collinear merge decides by it
        self.segment_threshold = float(meta.get("decision_threshold", 0.5))
        own = ranker.threshold if ranker is not None else self.segment_threshold
        self.threshold = float(threshold if threshold is not None else own)
        # a threshold given without a verification threshold is the whole operating point: the model's
        # stored verification is for its own threshold, and is off then
        vt = verify_threshold if verify_threshold is not None else (
            meta.get("verify_threshold") if threshold is None else None)
        self.verify_threshold = min(self.threshold, float(vt)) if isinstance(vt, (int, float)) else self.threshold
        self.partner_threshold = min(self.verify_threshold, float(
            partner_threshold if partner_threshold is not None else PARTNER_FRACTION * self.threshold))
        if isinstance(fusion, str) and fusion == "model":
            # a verification threshold of one's own is the other stereo decision: the stored score is off
            fusion = _stored(model, "stereo_fusion", StereoFusion.from_metadata) if verify_threshold is None else None
        if fusion is not None and not isinstance(fusion, StereoFusion):
            raise ValueError(f"fusion must be 'model', None or a StereoFusion, got {fusion!r}")
        self.fusion = fusion
        if isinstance(exposure, str) and exposure == "model":
            exposure = _stored(model, "exposure", Exposure.from_metadata)
        if exposure is not None and not isinstance(exposure, Exposure):
            raise ValueError(f"exposure must be 'model', None or an Exposure, got {exposure!r}")
        self.exposure = exposure
        if fusion is not None:  # the fused score is the whole stereo decision
            self.verify_threshold = self.threshold
            self.partner_threshold = min(self.partner_threshold, fusion.floor)
        self.top_k = int(meta.get("top_k", 16))
        self.min_area = int(meta.get("min_area", 50))
        # the model was trained on images no larger than this (longest side); the perception runs at
        # that size and its segments are brought back to full size for the geometry
        ms = meta.get("max_side")
        self.max_side = int(ms) if isinstance(ms, (int, float)) and ms and ms > 0 else None
        # ... or the perception runs with the image resized, up or down, to this longest side (a model
        # whose proposals and ranker were fitted at that size: small poles resolved, docs/perception.md 5c)
        ws = meta.get("work_side")
        if ws is not None and not (isinstance(ws, (int, float)) and 16 <= ws <= 8192):
            raise InputError(model.path, f"work_side metadata must be a side in pixels (16-8192), got {ws!r}")
        self.work_side = int(ws) if ws is not None else None
        self.sigma_px = float(sigma_px)
        #: the network's reach and column grid (working-size pixels, :func:`receptive_radius`) where the
        #: right image is windowed, else ``None``
        self.window_reach = (receptive_radius(meta.get("perception_config"))
                             if right_window and self.ranker is None else None)

    @classmethod
    def load(cls, model: str | os.PathLike | None = None, rig: StereoRig | None = None,
             spec: PoleSpec | str | os.PathLike | None = None, threshold: float | None = None,
             threads: int = 2, verify_threshold: float | None = None, merge: bool = True,
             partner_threshold: float | None = None, fusion="model", exposure="model",
             ranker="model", right_window: bool = True) -> "Detector":
        """Load an exported ONNX model (a file, or a shipped name: ``stereo``, ``photos``, ``hand-tuned``;
        ``None``: ``stereo``)."""
        if spec is not None and not isinstance(spec, PoleSpec):
            spec = load_spec(spec)
        return cls(OnnxModel.load(model, threads=threads), rig=rig, spec=spec, threshold=threshold,
                   verify_threshold=verify_threshold, merge=merge, partner_threshold=partner_threshold,
                   fusion=fusion, exposure=exposure, ranker=ranker, right_window=right_window)

    # ------------------------------------------------------------------ properties
    @property
    def model_name(self) -> str:
        return self.model.name

    @property
    def metadata(self) -> dict:
        return self.model.metadata

    # ------------------------------------------------------------------ detection
    def gain(self, image: np.ndarray, wl: float) -> float:
        """The exposure gain of the network's input for a pair whose left image is ``image`` (1 without
        the normalisation)."""
        return self.exposure.gain(image, wl) if self.exposure is not None else 1.0

    def perceive(self, images: list[np.ndarray], wl: float, side: int | None = None,
                 window: tuple[int, int] | None = None, gain: float | None = None) -> tuple[list[dict], float]:
        """The perception of images of one size (one batch through the model) at the model's working size,
        each image's segments merged (:func:`~polenet.runtime.merge.merge_collinear`): per image the dict
        of :func:`~polenet.runtime.features.run_perception` (with the working-size ``image``), and the
        scale of the working size. ``side``: this longest side instead of the model's working size.
        ``window``: the network runs on these columns ``[x0, x1)`` of the image only (full-size pixels,
        widened by :attr:`window_reach` at the working size; the whole image where a window cannot keep
        the graph's grids), its maps and segments placed back in the whole image's frame. ``gain``: the
        exposure gain (default: the first image's)."""
        h, w = images[0].shape[:2]
        if gain is None:
            gain = self.gain(images[0], wl)  # the left image's
        scale = 1.0
        if side is not None:
            scale = side / max(h, w)
        elif self.work_side and max(h, w) != self.work_side:
            scale = self.work_side / max(h, w)
        elif self.max_side and max(h, w) > self.max_side:
            scale = self.max_side / max(h, w)
        if scale != 1.0:
            size = (max(8, round(w * scale)), max(8, round(h * scale)))
            interp = cv2.INTER_AREA if scale < 1.0 else cv2.INTER_LINEAR
            images = [cv2.resize(im, size, interpolation=interp) for im in images]
        ww = images[0].shape[1]
        cx0, cx1 = 0, ww
        if window is not None and self.window_reach is not None and ww % self.window_reach.width_multiple == 0:
            reach, align, _ = self.window_reach
            cx0 = max(0, int(math.floor(window[0] * scale)) - reach) // align * align
            cx1 = max(int(math.ceil(window[1] * scale)) + reach, cx0 + 16)
            # a whole number of pooling cells (a stride-2 PixelNet's upsampling then maps cells to the
            # same pixels as on the whole image), or on to the image's end
            cx1 = cx0 + -(-(cx1 - cx0) // align) * align
            if cx1 > ww - align:
                cx1 = ww
        columns = None if (cx0, cx1) == (0, ww) else (cx0, cx1)
        outs = run_perception(self.model, images, wl, self.top_k, self.min_area, maps=("segment_mask",), gain=gain,
                              columns=columns)
        if columns is not None and any(self._crosses_window_edge(o["labels"], o["stats"], columns, window, scale)
                                       for o in outs):
            # a segment that may be a partner reaches into the window's inexact edge: the whole image
            outs = run_perception(self.model, images, wl, self.top_k, self.min_area, maps=("segment_mask",),
                                  gain=gain)
        for o, im in zip(outs, images):
            o["image"] = im  # at the working size
        if self.merge:
            for o in outs:
                o["labels"], o["stats"], o["scores"], _ = merge_collinear(
                    o["labels"], o["stats"], o["scores"], self.segment_threshold, self.score_features,
                    o.get("pole_prob"))
        return outs, scale

    def _crosses_window_edge(self, labels: np.ndarray, stats: np.ndarray, columns: tuple[int, int],
                             window: tuple[int, int], scale: float) -> bool:
        """Whether a segment of a windowed run (working size) both reaches into the columns within the
        graph's reach of the window's inner edges, where the maps are not the whole image's, and overlaps
        the partner ``window`` (full-size columns): it may be a partner, cut or changed by the window."""
        x0, x1 = columns
        reach = self.window_reach.reach
        band = []
        if x0 > 0:
            band.append(labels[:, x0:x0 + reach])
        if x1 < labels.shape[1]:
            band.append(labels[:, x1 - reach:x1])
        ids = np.unique(np.concatenate([b.ravel() for b in band])) if band else np.zeros(0, labels.dtype)
        ids = ids[ids > 0]
        if not ids.size:
            return False
        st = np.asarray(stats)[ids - 1]
        lo, hi = window[0] * scale, window[1] * scale
        return bool(np.any((st[:, 0] < hi) & (st[:, 0] + st[:, 2] > lo)))

    def extra_scales(self, images: list[np.ndarray], wl: float, outs: list[dict], ranker: Ranker | None = None
                     ) -> list[list[dict]]:
        """The perception at each of the ranker's (``ranker``, default the detector's) extra ``scales`` of
        the working size ``outs`` came at: per scale, per image, :meth:`perceive`'s dict, for the
        ranker's proposals (empty without)."""
        ranker = ranker if ranker is not None else self.ranker
        if ranker is None or not (ranker.scales or ranker.flip):
            return []
        side = max(outs[0]["labels"].shape)
        sides = [max(16, int(round(f * side))) for f in ranker.scales]
        views = [self.perceive(images, wl, side=s)[0] for s in sides]
        if ranker.flip:  # the mirrored image at the working size, then at each scale
            mirrored = [cv2.flip(im, 1) for im in images]
            views += [[_unflip(o) for o in self.perceive(mirrored, wl, side=s)[0]] for s in [max(16, side)] + sides]
        return views

    def score_features(self, features: np.ndarray) -> np.ndarray:
        """The model's own classifier on segment features."""
        return score_segments(self.model, features)

    def segments(self, images: list[np.ndarray], wl: float, window: tuple[int, int] | None = None,
                 gain: float | None = None) -> list[_Segments]:
        """Classified segments of images of one size (one batch through the model); ``window`` and
        ``gain`` as in :meth:`perceive`."""
        h, w = images[0].shape[:2]
        outs, scale = self.perceive(images, wl, window=window, gain=gain)
        extra = self.extra_scales(images, wl, outs)
        result = []
        covered = self.ranker is not None and self.ranker.keep_covered
        for b, o in enumerate(outs):
            labels, stats, boxes, own = o["labels"], o["stats"], None, {}
            if self.ranker is not None:
                labels, stats, o["scores"], boxes, own = rank(
                    self.model, self.ranker, labels, stats, o["scores"], o["segment_mask"], o["pole_prob"],
                    self.score_features, self.top_k, self.min_area, o["image"], wl, extra=[e[b] for e in extra],
                    context=o.get(CONTEXT_OUTPUT))
            if scale != 1.0:
                sh, sw = labels.shape
                small, small_stats = labels, stats
                labels, stats = resample_labels(labels, stats, (w, h))
                if covered:  # a thin segment lost on the way back keeps its own mask (any pixel it covered)
                    small_stats = np.asarray(small_stats, np.int64)
                    for i in np.flatnonzero(stats[:, 4] == 0):
                        if int(i) not in own:
                            x, y, bw, bh, _ = small_stats[i]
                            own[int(i)] = (int(x), int(y), small[y:y + bh, x:x + bw] == i + 1)
                own = {i: scale_mask(*v, (sw, sh), (w, h)) for i, v in own.items()}
                for i, (x, y, crop) in own.items():
                    stats[i] = (x, y, crop.shape[1], crop.shape[0], int(crop.sum()))
                if boxes is not None:
                    boxes = np.round(boxes * np.array([w / sw, h / sh] * 2)).astype(np.int64)
                    boxes[:, [0, 2]] = np.clip(boxes[:, [0, 2]], 0, w)
                    boxes[:, [1, 3]] = np.clip(boxes[:, [1, 3]], 0, h)
            scores = np.asarray(o["scores"], np.float64)
            gone = stats[:, 4] == 0  # (a working size above the image's: a thin segment may not survive the way back)
            if gone.any():
                labels, stats = keep_segments(labels, stats, ~gone)
                scores = scores[~gone]
                boxes = None if boxes is None else boxes[~gone]
                at = np.cumsum(~gone) - 1
                own = {int(at[i]): v for i, v in own.items() if not gone[i]}
            result.append(_Segments(labels, stats, scores, boxes, own))
        return result

    def detect(self, left: np.ndarray, right: np.ndarray | None = None, rig: StereoRig | None = None,
               keep_all: bool = False, left_path: str | os.PathLike | None = None,
               right_path: str | os.PathLike | None = None) -> DetectionResult:
        """Detect poles (and their cross-arms) in a stereo pair or a single photo.

        Args:
            left, right: ``(H, W, 3)`` BGR (or grey / BGRA) ``uint8`` or ``uint16``, as ``cv2.imread``
                gives; ``right=None`` for a single photo (2D fields only).
            rig: the stereo rig for this pair (default: the detector's); ``None`` gives 2D fields only.
            keep_all: also return every classified segment of the left image (``result.candidates``),
                for PR curves and overlays.
            left_path, right_path: the files the images came from, named in errors.

        Raises:
            InputError: unusable images, left and right of different sizes, or a rig whose image size
                is not the images'.
        """
        from polenet.crossarm import measure_crossarm
        from polenet.runtime.pole import (describe_segment, inclination_deg, measure_pole, pair_segments,
                                          partner_window)

        t0 = time.perf_counter()
        left = as_bgr(left, left_path)
        if right is not None:
            right = as_bgr(right, right_path)
            if right.shape != left.shape:
                raise InputError(right_path, f"right image is {right.shape[1]}x{right.shape[0]}, "
                                             f"left is {left.shape[1]}x{left.shape[0]}")
            if right.dtype != left.dtype:
                raise InputError(right_path, f"right image is {right.dtype}, left is {left.dtype}")
        rig = rig if rig is not None else self.rig
        if rig is not None:
            rig.check_image(left, left_path)
        h, w = left.shape[:2]
        wl = max(white_level(left), white_level(right)) if right is not None else white_level(left)
        stereo = rig is not None and right is not None
        fusion = self.fusion if stereo else None
        # in a stereo pair, segments down to verify_threshold (or the fusion's floor) are candidates
        # that the 3D must confirm
        low = fusion.floor if fusion is not None else (self.verify_threshold if stereo else self.threshold)

        def poles_of(seg: _Segments, t: float) -> list[int]:
            idx = [i for i in range(len(seg.scores)) if seg.scores[i] >= t]
            return sorted(idx, key=lambda i: -seg.scores[i])

        if stereo and self.window_reach is not None:
            # the left image first; the right one only where the left candidates' partners can be
            gain = self.gain(left, wl)
            seg_l = self.segments([left], wl, gain=gain)[0]
            left_idx = poles_of(seg_l, low)
            if left_idx:
                window = partner_window([seg_l.segment_bbox(i) for i in left_idx], rig)
                seg_r = self.segments([right], wl, window=window, gain=gain)[0]
            else:
                seg_r = _Segments(np.zeros((h, w), np.int32), np.zeros((0, 5), np.int64), np.zeros(0, np.float32))
        else:
            images = [left] if right is None else [left, right]
            segs = self.segments(images, wl)
            seg_l = segs[0]
            seg_r = segs[1] if right is not None else None
            left_idx = poles_of(seg_l, low)
        t1 = time.perf_counter()
        right_idx = poles_of(seg_r, self.partner_threshold) if seg_r is not None else []
        left_masks = {i: seg_l.mask(i) for i in left_idx}  # (each a whole-image comparison: made once)
        right_masks = {j: seg_r.mask(j) for j in right_idx} if seg_r is not None else {}
        left_desc = [describe_segment(left_masks[i]) for i in left_idx]
        right_desc = [describe_segment(right_masks[j]) for j in right_idx]
        pairing = (pair_segments(left_desc, right_desc, rig) if rig is not None and right_desc
                   else [None] * len(left_desc))

        poles: list[PoleDetection] = []
        measurements = []
        fused: dict[int, tuple[float, np.ndarray]] = {}  # left segment -> (stereo score, its features)
        for n, i in enumerate(left_idx):
            ld = left_desc[n]
            j = pairing[n]
            rd = right_desc[j] if j is not None else None
            if fusion is None and seg_l.scores[i] < self.threshold and rd is None:
                continue  # a low-scoring candidate needs its stereo verification: no right segment
            m = measure_pole(ld, rd, left, right, rig, self.spec, self.sigma_px) if stereo else None
            if (m is not None and m.diameter_ok is False and rd is not None and seg_l.scores[i] >= self.threshold
                    and seg_r.scores[right_idx[j]] < (self.threshold if fusion is not None else low)):
                # a weak partner that gives no pole's diameter is more likely the wrong segment than the
                # confident left pole a wrong one: kept, without the partner's 3D
                log.info("segment %s: partner %s (score %.2f) fails the diameter gate: kept in 2D",
                         seg_l.bbox(i), seg_r.bbox(right_idx[j]), seg_r.scores[right_idx[j]])
                rd, m = None, measure_pole(ld, None, left, right, rig, self.spec, self.sigma_px)
            score = float(seg_l.scores[i])
            if fusion is not None:
                if not (m is not None and m.diameter_ok is False):
                    # (a diameter outside the spec drops it below, whatever its score: no features kept)
                    depth = None
                    if fusion.uses_depth:  # the scene behind the pole, beside its two edges
                        z = float(m.position[2]) if m is not None and m.position is not None else None
                        depth = depth_step(ld, left, right, rig, z)
                    f = candidate_features(score, None if rd is None else seg_r.scores[right_idx[j]], m, depth)
                    score = fusion.probability(f)
                    fused[i] = (score, f)
                    if score < self.threshold:
                        continue
            elif seg_l.scores[i] < self.threshold and not verified(m):
                log.info("segment %s: score %.2f under %.2f and not verified in 3D: not a pole",
                         seg_l.bbox(i), seg_l.scores[i], self.threshold)
                continue
            if m is not None and m.diameter_ok is False:
                log.info("segment %s: stereo diameter %.3f m outside the spec's [%.2f, %.2f]: not a pole",
                         seg_l.bbox(i), m.diameter, self.spec.diameter_min_m, self.spec.diameter_max_m)
                continue
            det = PoleDetection(
                score=score,
                left=View2D(bbox=seg_l.bbox(i), centroid=ld.centroid.tolist(), axis_angle_deg=ld.axis_angle_deg),
                right=None if rd is None else View2D(bbox=seg_r.bbox(right_idx[j]), centroid=rd.centroid.tolist(),
                                                     axis_angle_deg=rd.axis_angle_deg),
                mask=left_masks[i],
                right_mask=None if rd is None else right_masks[right_idx[j]],
            )
            if seg_l.boxes is not None:  # the bbox is the ranker's box of the pole: the mask's own beside it
                det.extra["segment_bbox"] = seg_l.segment_bbox(i)
            if m is not None and m.measured:
                det.position, det.position_cov, det.axis = m.position, m.position_cov, m.axis
                if m.axis_cov is not None:
                    det.extra["axis_cov"] = m.axis_cov
                if m.extra.get("diameter_sigma_m") is not None:
                    det.extra["diameter_sigma"] = m.extra["diameter_sigma_m"]
                det.inclination_deg, det.diameter = m.inclination_deg, m.diameter
            elif m is not None and m.reason:
                log.info("pole %s: 3D not measured: %s", det.left.bbox, m.reason)
            poles.append(det)
            measurements.append((ld, rd, m))
        if fusion is not None:  # INTERFACE.md: poles sorted by score, highest first
            order = sorted(range(len(poles)), key=lambda k: -poles[k].score)
            poles, measurements = [poles[k] for k in order], [measurements[k] for k in order]
        t2 = time.perf_counter()

        crossarms: list[CrossarmDetection] = []
        for k, (ld, rd, m) in enumerate(measurements):
            try:
                arm = measure_crossarm(left, right, rig if stereo else None, ld, rd, m, self.spec)
            except (ValueError, np.linalg.LinAlgError) as exc:  # a degenerate arm is not a crash
                log.info("pole %d: cross-arm not measured: %s", k, exc)
                arm = None
            if arm is None:
                continue
            if "pole_axis_from_arm" in arm.extra and poles[k].axis is not None:
                # the holes showed the pole's stereo axis off (its depth tilt: the two views' planes
                # nearly parallel), or the axis from the left image axis and the arm's 3D axis is the
                # more certain (docs/geometry.md, the cross-arm's step 6): it replaces the stereo one
                log.info("pole %d: axis from its cross-arm (%s)", k, arm.extra.get("pole_axis_from_arm_reason"))
                poles[k].axis = np.asarray(arm.extra["pole_axis_from_arm"], np.float64)
                poles[k].inclination_deg = inclination_deg(poles[k].axis)
                poles[k].extra["axis_cov"] = arm.extra["pole_axis_from_arm_cov"]
                poles[k].extra["axis_source"] = "crossarm"
            crossarms.append(CrossarmDetection(
                pole=k,
                left_bbox=list(arm.left.bbox),
                right_bbox=None if arm.right is None else list(arm.right.bbox),
                holes=[HoleDetection(left=list(hh["left"]), right=None if hh.get("right") is None else list(hh["right"]),
                                     position=hh.get("position")) for hh in arm.holes],
                axis=arm.axis,
                nuts=list(arm.nuts),
                screw_direction=arm.screw_direction,
                # documented extras (docs/geometry.md): the screw direction's uncertainty, why none
                extra={k: arm.extra[k] for k in ("screw_sigma_mounting_deg", "screw_direction_reason")
                       if k in arm.extra},
            ))
        t3 = time.perf_counter()

        result = DetectionResult(image_size=(w, h), model_name=self.model.name, model_sha256=self.model.sha256,
                                 poles=poles, crossarms=crossarms)
        if keep_all:
            # with the stereo score, a measured candidate carries it (and its features, for fitting); the
            # others (under the floor, never listed) the same model's score of a candidate without a
            # partner or 3D, so that one scale ranks them all (the evaluation's PR curves)
            def cand_score(i: int) -> float:
                if i in fused:
                    return fused[i][0]
                if fusion is None:
                    return float(seg_l.scores[i])
                return fusion.probability(candidate_features(float(seg_l.scores[i]), None, None))

            result.candidates = [Candidate(score=cand_score(i), bbox=seg_l.bbox(i), mask=seg_l.mask(i),
                                           features=fused[i][1] if i in fused else None)
                                 for i in range(len(seg_l.scores))]
        result.timing_ms = {"perception": 1e3 * (t1 - t0), "pole_geometry": 1e3 * (t2 - t1),
                            "crossarm": 1e3 * (t3 - t2), "total": 1e3 * (t3 - t0)}
        return result
