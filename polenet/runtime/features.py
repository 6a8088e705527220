"""Segment features on the robot: components, top-K by area, Hu invariants, area and orientation.

NumPy and OpenCV only (no torch): this is the runtime twin of
:func:`polenet.perception.moments.segment_features` on a hard mask, equal to it within 1e-4 (a test).
The ONNX model takes these features (input ``features``) and applies the learned normalisation and
MLP inside the graph.

Features per segment, ``F = 10``, in this order:
    0-6  ``asinh(hu_i / HU_SCALES[i])``, the seven Hu invariants of ``cv2.HuMoments``, each divided
         by a fixed scale (a signed log that stays linear near 0: stable in float32);
    7    ``log(area / (H * W))``, area in pixels;
    8-9  ``cos 2θ, sin 2θ`` of the segment's major axis, from the central moments
         (``(mu20 - mu02) / r``, ``2 mu11 / r``, no atan2: a vertical pole has cos 2θ = -1, sin 2θ = 0).
    10   (models with ``classifier.pixel_score``, ``F = 11``) ``pixel_score``: the mean PixelNet pole
         probability over the segment's pixels (the graph's ``pole_prob`` output). Shape alone cannot
         tell a pole from a same-coloured strip of wall; how sure the per-pixel network was can.
"""
from __future__ import annotations

import cv2
import numpy as np

from polenet.errors import InputError

__all__ = ["HU_SCALES", "N_FEATURES", "FEATURE_NAMES", "PIXEL_SCORE", "MAP_OUTPUTS", "FORMAT_MAPS", "label_top_k",
           "hu_features", "crop_features", "segment_features", "run_perception", "score_segments"]

HU_SCALES = np.array([1e-3, 1e-5, 1e-6, 1e-6, 1e-11, 1e-8, 1e-11])
N_FEATURES = 10
FEATURE_NAMES = ("hu1", "hu2", "hu3", "hu4", "hu5", "hu6", "hu7", "log_area", "cos2theta", "sin2theta")
PIXEL_SCORE = "pixel_score"  # the optional 11th feature
ORIENTATION_EPS = 1e-9  # floor of r (dimensionless, normalised central moments)


def label_top_k(mask: np.ndarray, top_k: int, min_area: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """Label the ``top_k`` largest 8-connected components of a binary mask.

    Args:
        mask: ``(H, W)`` uint8, non-zero inside.
        top_k: components kept, largest first (ties: lower OpenCV label first).
        min_area: smaller components are dropped.

    Returns:
        ``labels`` ``(H, W)`` int32, 0 background, ``1..n`` by decreasing area (n <= top_k), and
        ``stats`` ``(n, 5)`` int32, OpenCV's ``[x, y, w, h, area]`` of each kept segment in that order.
    """
    if mask.ndim != 2:
        raise ValueError(f"mask must be (H, W), got shape {mask.shape}")
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8, copy=False), connectivity=8,
                                                        ltype=cv2.CV_32S)
    areas = stats[1:, cv2.CC_STAT_AREA]
    order = np.argsort(-areas, kind="stable")
    order = order[areas[order] >= min_area][:top_k]
    lut = np.zeros(n, np.int32)
    lut[order + 1] = np.arange(1, len(order) + 1, dtype=np.int32)
    return lut[lab], stats[order + 1]


def resample_labels(labels: np.ndarray, stats: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Labels of the perception's size brought to the image's ``size`` = ``(w, h)`` by nearest
    neighbour, with each segment's OpenCV stats ``[x, y, w, h, area]`` recomputed at that size. Each
    segment is searched for only in its box scaled (with a pixel of margin): nearest-neighbour
    resampling puts no pixel of a label outside it. Brought down (a working size above the image's),
    a segment may lose every pixel: its stats are then all zero."""
    w, h = size
    sh, sw = labels.shape
    big = cv2.resize(labels.astype(np.int32), (w, h), interpolation=cv2.INTER_NEAREST)
    fx, fy = w / sw, h / sh
    out = np.zeros((len(stats), 5), np.int64)
    for i, (x, y, bw, bh, _) in enumerate(np.asarray(stats, np.int64)):
        x0, y0 = max(0, int(x * fx) - 1), max(0, int(y * fy) - 1)
        x1, y1 = min(w, int(np.ceil((x + bw) * fx)) + 1), min(h, int(np.ceil((y + bh) * fy)) + 1)
        crop = (big[y0:y1, x0:x1] == i + 1).astype(np.uint8)
        bx, by, bw2, bh2 = cv2.boundingRect(crop)
        out[i] = (bx + x0, by + y0, bw2, bh2, int(cv2.countNonZero(crop)))
    return big, out


def keep_segments(labels: np.ndarray, stats: np.ndarray, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The segments where ``keep`` ``(n,)`` is true, renumbered ``1..m`` in their order."""
    keep = np.asarray(keep, bool)
    lut = np.zeros(len(stats) + 1, np.int32)
    lut[1:][keep] = np.arange(1, int(keep.sum()) + 1, dtype=np.int32)
    return lut[labels], np.asarray(stats)[keep]


def hu_features(m: dict, image_area: float) -> np.ndarray:
    """The 10 features of one segment from its ``cv2.moments`` dictionary (binary mask)."""
    hu = cv2.HuMoments(m).ravel()  # (7,)
    out = np.empty(N_FEATURES, np.float64)
    out[:7] = np.arcsinh(hu / HU_SCALES)
    out[7] = np.log(max(m["m00"], 1.0) / image_area)
    a, b = m["nu20"] - m["nu02"], 2.0 * m["nu11"]
    r = max(np.sqrt(a * a + b * b), ORIENTATION_EPS)
    out[8], out[9] = a / r, b / r
    return out


def crop_features(crop: np.ndarray, image_area: float, prob_crop: np.ndarray | None = None) -> np.ndarray:
    """The features of one segment from its bounding-box crop: ``(10,)``, or ``(11,)`` with ``prob_crop``.

    Hu invariants and orientation are translation-invariant, so the crop's moments are the segment's;
    the area feature is taken relative to ``image_area``, the whole image's pixel count.
    """
    inside = crop.astype(bool)
    out = np.empty(N_FEATURES + (prob_crop is not None), np.float64)
    out[:N_FEATURES] = hu_features(cv2.moments(inside.astype(np.uint8), binaryImage=True), image_area)
    if prob_crop is not None:
        out[N_FEATURES] = float(prob_crop[inside].astype(np.float64).mean())
    return out


def segment_features(labels: np.ndarray, k: int, stats: np.ndarray | None = None,
                     pole_prob: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Features of segments ``1..k`` of a label image.

    Args:
        labels: ``(H, W)`` integer labels from :func:`label_top_k`.
        k: number of slots.
        stats: the ``stats`` of :func:`label_top_k` (bounding boxes: each segment's moments are taken
            on its box only, which is faster); ``None`` finds the boxes.
        pole_prob: ``(H, W)`` float per-pixel pole probability (the model's ``pole_prob`` output): adds
            the 11th feature, its mean over each segment.

    Returns:
        ``features`` ``(k, 10)`` (``(k, 11)`` with ``pole_prob``) float32, zeros in empty slots, and
        ``valid`` ``(k,)`` bool.
    """
    if labels.ndim != 2:
        raise ValueError(f"labels must be (H, W), got shape {labels.shape}")
    if pole_prob is not None and pole_prob.shape != labels.shape:
        raise ValueError(f"pole_prob is {pole_prob.shape}, labels are {labels.shape}")
    h, w = labels.shape
    feats = np.zeros((k, N_FEATURES + (pole_prob is not None)), np.float64)
    valid = np.zeros(k, bool)
    for i in range(k):
        if stats is not None:
            if i >= len(stats):
                break
            x, y, bw, bh = (int(v) for v in stats[i, :4])
        else:
            seg = labels == (i + 1)
            if not seg.any():
                continue
            ys, xs = np.nonzero(seg.any(1))[0], np.nonzero(seg.any(0))[0]
            x, y, bw, bh = int(xs[0]), int(ys[0]), int(xs[-1] - xs[0] + 1), int(ys[-1] - ys[0] + 1)
        crop = labels[y:y + bh, x:x + bw] == (i + 1)
        feats[i] = crop_features(crop, float(h * w), None if pole_prob is None else pole_prob[y:y + bh, x:x + bw])
        valid[i] = True
    return feats.astype(np.float32), valid


#: the uint8 maps of the format-1 graph layout (``polenet export --maps all``), in output order
#: a context ranker's feature map output (:mod:`polenet.runtime.ranker`), fetched with the maps where a file has it
CONTEXT_OUTPUT = "pixel_context"

MAP_OUTPUTS = ("segment_mask", "colour_mask", "edges", "vlines", "hlines")
#: the uint8 maps each graph layout (metadata ``polenet_format``) outputs; format 2, what ``polenet export``
#: writes by default, computes only what the detector reads (``pole_prob`` besides, for pixel_score models)
FORMAT_MAPS = {"1": MAP_OUTPUTS, "2": ("segment_mask",)}


def run_perception(model, images_bgr: list[np.ndarray], white_level: float, top_k: int = 16,
                   min_area: int = 50, maps: tuple[str, ...] | None = None, gain: float = 1.0,
                   columns: tuple[int, int] | None = None) -> list[dict]:
    """Run an exported polenet model on images of one size (e.g. a stereo pair, as one batch).

    Args:
        model: a :class:`~polenet.runtime.model.OnnxModel` (errors then name its file) or an
            ``onnxruntime.InferenceSession`` of a file written by ``polenet export``.
        images_bgr: ``(H, W, 3)`` BGR uint8/uint16 arrays, all of the same size.
        white_level: full scale of the raw values (:func:`polenet.imageio.white_level`).
        top_k, min_area: as in the model's metadata (``top_k``, ``min_area``).
        gain: the images' values are multiplied by this and clipped to ``white_level`` before the graph
            (:mod:`polenet.runtime.exposure`; 1 leaves them as they are).
        maps: the pixel maps to return (``segment_mask`` is always returned); ``None``: every map the
            file outputs (all five of :data:`MAP_OUTPUTS` in a format-1 file, ``segment_mask`` alone in
            a format-2 one). The detector asks for ``("segment_mask",)``. Asking a format-1 file for
            fewer maps saves no time: onnxruntime runs every node of the graph whatever is asked for.
        columns: ``(x0, x1)``: the graph runs on these columns of the images only; its maps are zero
            outside them, and the segments and their features are those of the whole images' frame
            (a feature depends on the image's size). The caller widens the columns by the graph's reach
            (``polenet.runtime.detector.receptive_radius``) for the maps inside to be the whole image's.

    Returns:
        per image a dict: the requested ``(H, W)`` uint8 maps, ``labels`` ``(H, W)`` int32, ``stats``
        ``(n, 5)``, ``features`` ``(n, F)`` float32 (F = 10, or 11 with the model's ``pole_prob``
        output, also returned) and ``scores`` ``(n,)`` float32 of the ``n`` kept segments; with a
        ``pixel_context`` output (a context ranker's file) also that ``(C, h, w)`` feature map.

    Raises:
        ValueError: a map name that no polenet layout has, or images of different sizes.
        InputError: a requested map that this file does not output (a format-2 file: export it with
            ``polenet export ... --maps all`` for the debugging maps), naming the file.
    """
    session = getattr(model, "session", model)
    outputs = [o.name for o in session.get_outputs()]
    available = set(outputs)
    if maps is None:
        maps = tuple(m for m in MAP_OUTPUTS if m in available)
    unknown = set(maps) - set(MAP_OUTPUTS)
    if unknown:
        raise ValueError(f"unknown map outputs {sorted(unknown)} (known: {', '.join(MAP_OUTPUTS)})")
    names = ("segment_mask",) + tuple(m for m in maps if m != "segment_mask")
    missing = [m for m in names if m not in available]
    if missing:
        fmt = session.get_modelmeta().custom_metadata_map.get("polenet_format", "1")
        raise InputError(getattr(model, "path", None),
                         f"model has no {', '.join(missing)} output (graph format {fmt} computes only "
                         f"{', '.join(outputs)}); export it with `polenet export SOURCE --maps all` "
                         "for the debugging maps")
    width = next((i.shape[1] for i in session.get_inputs() if i.name == "features"), N_FEATURES)
    n_features = int(width) if isinstance(width, int) else N_FEATURES
    with_prob = n_features == N_FEATURES + 1
    if with_prob:
        names = names + ("pole_prob",)
    if CONTEXT_OUTPUT in available:
        names = names + (CONTEXT_OUTPUT,)
    if not images_bgr:
        raise ValueError("no images given")
    shapes = {im.shape for im in images_bgr}
    if len(shapes) != 1 or len(next(iter(shapes))) != 3 or next(iter(shapes))[2] != 3:
        raise ValueError(f"images must all be (H, W, 3) of one size, got shapes {sorted(shapes)}")
    batch = np.stack([im.astype(np.float32) for im in images_bgr])  # (B, H, W, 3)
    if gain != 1.0:
        if not (np.isfinite(gain) and gain > 0):
            raise ValueError(f"gain must be a positive number, got {gain}")
        np.multiply(batch, np.float32(gain), out=batch)
        np.minimum(batch, np.float32(white_level), out=batch)
    wl = np.array([white_level], np.float32)
    full_w = batch.shape[2]
    if columns is not None:
        x0, x1 = max(0, int(columns[0])), min(full_w, int(columns[1]))
        if x1 <= x0:
            raise ValueError(f"columns {columns} hold no column of a {full_w} px wide image")
        if CONTEXT_OUTPUT in names:
            raise ValueError(f"a graph with a {CONTEXT_OUTPUT} output runs on whole images only")
        batch = np.ascontiguousarray(batch[:, :, x0:x1])
    outs = session.run(list(names), {"image": batch, "white_level": wl,
                                     "features": np.zeros((0, n_features), np.float32)})
    if columns is not None and (x0, x1) != (0, full_w):
        padded = []
        for m in outs:  # every output is a (B, ..., H, w) map of the crop
            full = np.zeros(m.shape[:-1] + (full_w,), m.dtype)
            full[..., x0:x1] = m
            padded.append(full)
        outs = padded
    results, all_feats = [], []
    for b in range(len(images_bgr)):
        item = {n: m[b] for n, m in zip(names, outs)}
        labels, stats = label_top_k(item["segment_mask"], top_k, min_area)
        feats, _ = segment_features(labels, len(stats), stats, item.get("pole_prob"))
        item.update(labels=labels, stats=stats, features=feats)
        results.append(item)
        all_feats.append(feats)
    feats = np.concatenate(all_feats) if all_feats else np.zeros((0, n_features), np.float32)
    scores = score_segments(session, feats)
    start = 0
    for item in results:
        n = len(item["features"])
        item["scores"] = scores[start:start + n]
        start += n
    return results


def score_segments(model, features: np.ndarray) -> np.ndarray:
    """The model's classifier on segment features: ``(k, F)`` float32 -> ``(k,)`` scores.

    Only the graph's MLP branch does work (the image input is a dummy 8x8 image).
    """
    session = getattr(model, "session", model)
    feats = np.ascontiguousarray(features, np.float32)
    if not len(feats):
        return np.zeros(0, np.float32)
    return session.run(["scores"], {"image": np.zeros((1, 8, 8, 3), np.float32),
                                    "white_level": np.array([255.0], np.float32), "features": feats})[0]
