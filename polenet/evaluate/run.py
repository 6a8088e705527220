"""Run models over a labelled dataset and score them (the work behind ``polenet evaluate``).

For each image (a single photo, or the left image of a stereo pair) the model is run with
``keep_all=True`` so that every classified segment of the left image comes back with its score: the
PR curve and AP use all of them, the precision, recall and confusion matrix use what the model
reports as poles (``result.poles``, i.e. above its decision threshold and through its gates).

Ground truth: the labelled ``pole`` instances of the left image. In synthetic stereo scenes the
scene's ``truth.json`` adds each pole's 3D axis, radii and inclination, the light condition and the
cross-arm; :func:`match_truth_poles` ties each labelled pole to its 3D truth by projecting the truth
into the left image. See :mod:`polenet.evaluate.matching` for the matching rules.
"""
from __future__ import annotations

import json
import logging
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import cv2
import numpy as np

from polenet.errors import InputError
from polenet.evaluate import metrics as M
from polenet.evaluate.matching import (
    ProjectedAxis,
    box_iou_matrix,
    mask_to_box,
    match_detections,
    match_points_3d,
)

log = logging.getLogger(__name__)

#: Names ``--model`` accepts beyond files and the shipped models.
PEER_NAME = "opencv-peer"
HOLE_GATE_M = 0.05
NUT_GATE_M = 0.05


# ---------------------------------------------------------------------------------------------- truth
def read_truth(path: Path) -> dict | None:
    """A scene's ``truth.json``, or ``None`` when there is none. Bad JSON is an :class:`InputError`."""
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(path, f"not valid JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise InputError(path, "truth file must hold a JSON object")
    return doc


def _vec(v: Any, n: int = 3) -> np.ndarray | None:
    if v is None:
        return None
    try:
        a = np.asarray(v, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        return None
    return a if a.size == n and np.all(np.isfinite(a)) else None


def project_points(points: np.ndarray, rig) -> np.ndarray:
    """(N, 3) left-camera points -> (N, 2) left pixels with the rig's distortion (``cv2.projectPoints``)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 1, 3)
    uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), rig.K1, rig.D1)
    return uv.reshape(-1, 2)


def truth_axis_2d(pole: dict, rig) -> ProjectedAxis | None:
    """A truth pole's axis (``base`` -> ``top``) in the left image, with its half-width in pixels.

    The part behind the camera is not projected (``None`` when base or top is behind it).
    """
    base, top = _vec(pole.get("base")), _vec(pole.get("top"))
    if base is None or top is None or base[2] <= 0.05 or top[2] <= 0.05:
        return None
    uv = project_points(np.stack([base, top]), rig)
    mid = 0.5 * (base + top)
    r = 0.5 * (float(pole.get("radius_bottom_m", 0.12)) + float(pole.get("radius_top_m", 0.1)))
    half = rig.focal_px * r / mid[2]
    return ProjectedAxis(uv[0], uv[1], float(half))


def truth_pole_distance(pole: dict, axis_2d: ProjectedAxis | None = None,
                        box: Sequence[float] | None = None, rig=None) -> float | None:
    """The depth (Z, metres) a labelled pole is binned by.

    The Z of the true axis at the middle row of the labelled box (the visible part of the pole): with the
    rig, the axis point in front of the camera whose (undistorted) image row is that row, solved in 3D, so
    a pole whose base lies behind the camera (a camera looking down from a bucket) is binned by what is
    seen; without the rig, by interpolation along the projected axis. Else its ``target`` point when that
    is a 3D point; else the middle of its axis's part in front of the camera.
    """
    base, top = _vec(pole.get("base")), _vec(pole.get("top"))
    if base is not None and top is not None and box is not None and rig is not None:
        z = _axis_depth_at_row(base, top, box, rig)
        if z is not None:
            return z
    if base is not None and top is not None and axis_2d is not None and box is not None:
        dv = axis_2d.p1[1] - axis_2d.p0[1]
        if abs(dv) > 1e-6:
            t = float(np.clip((0.5 * (box[1] + box[3]) - axis_2d.p0[1]) / dv, 0.0, 1.0))
            return float(base[2] + t * (top[2] - base[2]))
    t = _vec(pole.get("target"))
    if t is not None:
        return float(t[2])
    if base is None or top is None:
        return None
    zs = [float(z) for z in (base[2], top[2]) if z > 0.05]
    return float(np.mean(zs)) if zs else None


def _axis_depth_at_row(base: np.ndarray, top: np.ndarray, box: Sequence[float], rig) -> float | None:
    """Z of the axis point ``base + t (top - base)`` (t in [0, 1], Z > 0) seen at the box's middle row."""
    mid = np.array([[[0.5 * (box[0] + box[2]), 0.5 * (box[1] + box[3])]]], dtype=np.float64)
    yn = float(cv2.undistortPoints(mid, rig.K1, rig.D1).reshape(2)[1])
    d = top - base
    a = d[1] - yn * d[2]  # Y(t) - yn Z(t) = 0, linear in t
    if abs(a) < 1e-12:
        return None
    t = (yn * base[2] - base[1]) / a
    if not -1e-9 <= t <= 1.0 + 1e-9:
        return None
    z = float(base[2] + t * d[2])
    return z if z > 0.05 else None


def match_truth_poles(gt_boxes: np.ndarray, truth_poles: Sequence[dict], rig) -> list[int]:
    """For each labelled pole box, the index of its 3D truth pole (or -1).

    Each truth pole's axis is projected; the box of the projected pole (axis +- half-width, clipped to
    the image) is compared with the labelled boxes. A pair's affinity is their IoU when it is at least
    0.3, else 0.1 when the labelled box holds the middle of the projected axis's visible part, else
    none; pairs are taken greedily, highest affinity first, one-to-one.
    """
    w, h = rig.image_size
    boxes, mids, idx = [], [], []
    for i, p in enumerate(truth_poles):
        if p.get("target") is False or p.get("in_view_left") is False:
            continue
        ax = truth_axis_2d(p, rig)
        if ax is None:
            continue
        x0 = min(ax.p0[0], ax.p1[0]) - ax.half_width_px
        x1 = max(ax.p0[0], ax.p1[0]) + ax.half_width_px
        y0, y1 = min(ax.p0[1], ax.p1[1]), max(ax.p0[1], ax.p1[1])
        box = [max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)]
        boxes.append(box)
        # middle of the visible part of the axis: the axis point at the middle of the clipped rows
        vm = 0.5 * (box[1] + box[3])
        dv = ax.p1[1] - ax.p0[1]
        t = (vm - ax.p0[1]) / dv if abs(dv) > 1e-9 else 0.5
        mids.append(ax.p0 + t * (ax.p1 - ax.p0))
        idx.append(i)
    out = [-1] * len(gt_boxes)
    if not boxes or len(gt_boxes) == 0:
        return out
    gb = np.asarray(gt_boxes, dtype=np.float64).reshape(-1, 4)
    iou = box_iou_matrix(gb, np.asarray(boxes))
    aff = np.where(iou >= 0.3, iou, 0.0)
    for t, (mu, mv) in enumerate(mids):
        inside = (gb[:, 0] <= mu) & (mu < gb[:, 2]) & (gb[:, 1] <= mv) & (mv < gb[:, 3])
        aff[:, t] = np.where((aff[:, t] == 0) & inside, 0.1, aff[:, t])
    used: set[int] = set()
    for flat in np.argsort(-aff, axis=None, kind="stable"):
        g, t = divmod(int(flat), aff.shape[1])
        if aff[g, t] <= 0:
            break
        if out[g] >= 0 or t in used:
            continue
        out[g] = idx[t]
        used.add(t)
    return out


# ---------------------------------------------------------------------------------------------- 3D errors
def _closest_point_on_axis(base: np.ndarray, top: np.ndarray, ray: np.ndarray) -> np.ndarray:
    """The point of the line base-top closest to the camera ray (through the origin along ``ray``)."""
    d = top - base
    d = d / np.linalg.norm(d)
    r = ray / np.linalg.norm(ray)
    # minimise |base + s d - t r|: solve the 2x2 normal equations
    a, b, c = d @ d, d @ r, r @ r
    e, f = d @ base, r @ base
    den = a * c - b * b
    s = (b * f - c * e) / den if abs(den) > 1e-12 else -e
    return base + s * d


def pole_errors(pred: dict, truth: dict, rig, centroid_ray: np.ndarray | None) -> dict:
    """3D errors of one matched pole (INTERFACE.md fields against truth.json), metres and degrees.

    The reference point on the true axis is the one nearest the camera ray through the predicted
    left centroid (the axis point "at the height of the centroid"); without a centroid, the axis point
    nearest the predicted position.
    """
    base, top = _vec(truth.get("base")), _vec(truth.get("top"))
    out: dict[str, float | None] = {k: None for k in (
        "position", "depth", "depth_signed", "depth_bound", "depth_ratio", "diameter", "inclination", "axis")}
    if base is None or top is None:
        return out
    pos = _vec(pred.get("position"))
    if centroid_ray is not None:
        ref = _closest_point_on_axis(base, top, centroid_ray)
    elif pos is not None:
        d = (top - base) / np.linalg.norm(top - base)
        ref = base + float((pos - base) @ d) * d
    else:
        ref = None
    if pos is not None and ref is not None:
        out["position"] = float(np.linalg.norm(pos - ref))
        out["depth_signed"] = float(pos[2] - ref[2])
        out["depth"] = abs(out["depth_signed"])
        bound = float(M.stereo_depth_bound(ref[2], rig.focal_px, rig.baseline))
        out["depth_bound"] = bound
        out["depth_ratio"] = out["depth"] / bound if bound > 0 else None
    diam = pred.get("diameter")
    if diam is not None and ref is not None and math.isfinite(diam):
        L = float(np.linalg.norm(top - base))
        t = float(np.clip((ref - base) @ (top - base) / (L * L), 0.0, 1.0))
        rb, rt = truth.get("radius_bottom_m"), truth.get("radius_top_m")
        if rb is not None and rt is not None:
            out["diameter"] = abs(float(diam) - 2.0 * (rb + t * (rt - rb)))
    inc_p, inc_t = pred.get("inclination_deg"), truth.get("inclination_deg")
    if inc_p is not None and inc_t is not None:
        out["inclination"] = abs(float(inc_p) - float(inc_t))
    ax_p = _vec(pred.get("axis"))
    ax_t = _vec(truth.get("axis"))
    if ax_t is None:
        ax_t = top - base
    if ax_p is not None:
        out["axis"] = M.angle_between_deg(ax_p, ax_t, undirected=True)
    return out


def holes_in_view(holes: np.ndarray, rig, image_size: tuple[int, int] | None) -> np.ndarray:
    """(N,) bool: the hole centre projects inside both images (``image_size`` (w, h)), in front of both
    cameras. A hole outside either image (an arm cut by the image's border) cannot be measured by stereo."""
    holes = np.asarray(holes, float).reshape(-1, 3)
    if rig is None or image_size is None or not len(holes):
        return np.ones(len(holes), bool)
    from polenet.stereo.triangulate import project

    w, h = image_size
    ok = np.ones(len(holes), bool)
    for uv in project(holes, rig):
        ok &= np.isfinite(uv).all(1) & (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
    return ok


def crossarm_errors(pred_arms: Sequence[dict], truth_arm: dict | None, rig=None,
                    image_size: tuple[int, int] | None = None) -> dict | None:
    """Hole, nut and screw-direction errors of a scene's cross-arm; ``None`` when the scene has none visible.

    With the ``rig`` and the images' ``image_size``, ``holes_in_view`` / ``holes_found_in_view`` count only
    the true holes whose centres project inside both images (:func:`holes_in_view`); without them every
    hole counts as in view."""
    if not truth_arm or not (truth_arm.get("in_view_left", True) and truth_arm.get("in_view_right", True)):
        return None
    centre = _vec(truth_arm.get("center"))
    out: dict[str, Any] = {"distance": None if centre is None else float(centre[2]), "found": bool(pred_arms),
                           "holes_true": 0, "holes_found": 0, "holes_in_view": 0, "holes_found_in_view": 0,
                           "hole_errors": [], "nuts_true": 0, "nuts_found": 0, "nut_errors": [],
                           "screw_direction": None}
    holes_t = np.asarray([h for h in truth_arm.get("holes", []) if _vec(h) is not None], float).reshape(-1, 3)
    nuts_t = np.asarray([n for n in truth_arm.get("nuts", []) if _vec(n) is not None], float).reshape(-1, 3)
    out["holes_true"], out["nuts_true"] = int(holes_t.shape[0]), int(nuts_t.shape[0])
    in_view = holes_in_view(holes_t, rig, image_size)
    out["holes_in_view"] = int(in_view.sum())
    if not pred_arms:
        return out
    holes_p = [h.get("position") for a in pred_arms for h in a.get("holes", [])]
    holes_p = np.asarray([h if _vec(h) is not None else [np.nan] * 3 for h in holes_p], float).reshape(-1, 3)
    nuts_p = [n.get("position") for a in pred_arms for n in a.get("nuts", [])]
    nuts_p = np.asarray([n if _vec(n) is not None else [np.nan] * 3 for n in nuts_p], float).reshape(-1, 3)
    _, dh = match_points_3d(holes_p, holes_t, HOLE_GATE_M)
    _, dn = match_points_3d(nuts_p, nuts_t, NUT_GATE_M)
    out["holes_found"] = int(np.isfinite(dh).sum())
    out["holes_found_in_view"] = int((np.isfinite(dh) & in_view).sum())
    out["hole_errors"] = [float(x) for x in dh[np.isfinite(dh)]]
    out["nuts_found"] = int(np.isfinite(dn).sum())
    out["nut_errors"] = [float(x) for x in dn[np.isfinite(dn)]]
    normal_t = _vec(truth_arm.get("normal"))
    sd = next((_vec(a.get("screw_direction")) for a in pred_arms if _vec(a.get("screw_direction")) is not None), None)
    if normal_t is not None and sd is not None:
        if centre is not None and normal_t @ centre > 0:  # INTERFACE: the normal points towards the cameras
            normal_t = -normal_t
        out["screw_direction"] = M.angle_between_deg(sd, normal_t)
    return out


# ---------------------------------------------------------------------------------------------- per image
@dataclass
class ImageEval:
    """One image's scoring (kept for the report's tables, plots and worst-case grid)."""

    name: str
    path: str
    right_path: str | None
    light: str | None
    gt_boxes: list[list[float]]
    gt_distance: list[float | None]
    gt_detected: list[bool]
    pred_scores: list[float]
    pred_boxes: list[list[float]]
    pred_is_tp: list[bool]
    pred_detected: list[bool]
    pred_iou: list[float]
    pred_distance: list[float | None]
    pred_by_axis: list[bool] = field(default_factory=list)
    pole_errors: list[dict] = field(default_factory=list)  # one per detected, matched pole with truth
    crossarm: dict | None = None
    error: str | None = None
    seconds: float = 0.0

    @property
    def tp(self) -> int:
        return sum(1 for t, d in zip(self.pred_is_tp, self.pred_detected) if t and d)

    @property
    def fp(self) -> int:
        return sum(1 for t, d in zip(self.pred_is_tp, self.pred_detected) if d and not t)

    @property
    def fn(self) -> int:
        return sum(1 for d in self.gt_detected if not d)

    @property
    def tn(self) -> int:
        return sum(1 for t, d in zip(self.pred_is_tp, self.pred_detected) if not d and not t)

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d.update(tp=self.tp, fp=self.fp, fn=self.fn)
        return d


def _accepts(detector, name: str) -> bool:
    """Whether ``detector.detect`` takes the keyword ``name``."""
    import inspect

    try:
        return name in inspect.signature(detector.detect).parameters
    except (TypeError, ValueError):
        return False


def _segment_geometry(mask: np.ndarray | None) -> tuple[list[float] | None, float | None]:
    """Centroid ``[u, v]`` and image axis angle (degrees in [0, 180)) of a mask."""
    if mask is None:
        return None, None
    m = cv2.moments(mask.astype(np.uint8), binaryImage=True)
    if m["m00"] <= 0:
        return None, None
    theta = 0.5 * math.atan2(2.0 * m["mu11"], m["mu20"] - m["mu02"])
    return [m["m10"] / m["m00"], m["m01"] / m["m00"]], math.degrees(-theta) % 180.0


def _pole_record(p: dict, k: int, mask: np.ndarray | None) -> dict:
    return {"score": float(p["score"]), "bbox": [float(v) for v in p["left"]["bbox"]], "mask": mask,
            "centroid": p["left"].get("centroid"), "angle": p["left"].get("axis_angle_deg"), "pole": k}


def prediction_records(poles_json: Sequence[dict], poles: Sequence, candidates: Sequence | None) -> list[dict]:
    """One record per classified segment, each reported pole tied to the candidate it came from.

    A reported pole is tied to the free candidate of the same score (within 1e-6) with the highest box
    IoU, else to the free candidate of highest IoU >= 0.5; the tied record takes the pole's own box,
    centroid and angle (what the model reports). A pole tied to no candidate is still scored, as its
    own record. Without candidates (a detector without ``keep_all``), the records are the poles.
    """
    from polenet.evaluate.matching import box_iou

    def mask_of(k: int):
        return getattr(poles[k], "mask", None) if k < len(poles) else None

    if not candidates:
        return [_pole_record(p, k, mask_of(k)) for k, p in enumerate(poles_json)]
    records = []
    for c in candidates:
        cen, ang = _segment_geometry(getattr(c, "mask", None))
        records.append({"score": float(c.score), "bbox": [float(v) for v in c.bbox], "mask": getattr(c, "mask", None),
                        "centroid": cen, "angle": ang, "pole": None})
    for k, p in enumerate(poles_json):
        box = [float(v) for v in p["left"]["bbox"]]
        free = [i for i, r in enumerate(records) if r["pole"] is None and i < len(candidates)]
        ious = {i: box_iou(box, records[i]["bbox"]) for i in free}
        same = [i for i in free if abs(records[i]["score"] - float(p["score"])) <= 1e-6]
        pick = max(same, key=lambda i: (ious[i], -i)) if same else None
        if pick is None:
            best = max(free, key=lambda i: (ious[i], -i), default=None)
            pick = best if best is not None and ious[best] >= 0.5 else None
        if pick is None:
            records.append(_pole_record(p, k, mask_of(k)))
        else:
            mask = records[pick]["mask"]
            records[pick] = _pole_record(p, k, mask if mask is not None else mask_of(k))
            if records[pick]["centroid"] is None:
                records[pick]["centroid"], records[pick]["angle"] = _segment_geometry(records[pick]["mask"])
    return records


def evaluate_image(detector, item, rig, truth: dict | None, iou: str = "box", axis_rule: bool = True,
                   read: Callable | None = None) -> ImageEval:
    """Run ``detector`` on one dataset item and score it (see the module doc)."""
    from polenet.imageio import read_image

    read = read or read_image
    gt = [inst for inst in item.instances if inst.category == "pole"]
    gt_boxes = np.asarray([list(i.bbox) for i in gt], dtype=np.float64).reshape(-1, 4)
    truth_poles = list((truth or {}).get("poles") or [])
    gt_truth = match_truth_poles(gt_boxes, truth_poles, rig) if (truth_poles and rig is not None) else [-1] * len(gt)
    by_instance = {p.get("instance"): k for k, p in enumerate(truth_poles) if p.get("instance") is not None}
    for j, inst in enumerate(gt):  # the generator's instance ids tie a label to its truth exactly
        if inst.instance is not None and inst.instance in by_instance:
            gt_truth[j] = by_instance[inst.instance]
    axes = [truth_axis_2d(truth_poles[t], rig) if (t >= 0 and rig is not None) else None for t in gt_truth]
    gt_axes = axes if (axis_rule and rig is not None and truth_poles) else None
    gt_distance = [truth_pole_distance(truth_poles[t], axes[j], gt_boxes[j], rig) if t >= 0 else None
                   for j, t in enumerate(gt_truth)]
    light = ((truth or {}).get("light") or {}).get("condition")
    rec = ImageEval(name=item.pair or Path(item.path).name, path=str(item.path),
                    right_path=None if item.right_path is None else str(item.right_path), light=light,
                    gt_boxes=gt_boxes.tolist(), gt_distance=gt_distance, gt_detected=[False] * len(gt),
                    pred_scores=[], pred_boxes=[], pred_is_tp=[], pred_detected=[], pred_iou=[], pred_distance=[])
    t0 = time.perf_counter()
    try:
        left = read(item.path)
        right = read(item.right_path) if item.right_path is not None and rig is not None else None
        kw = {}
        if _accepts(detector, "keep_all"):
            kw["keep_all"] = True
        if rig is not None and _accepts(detector, "rig"):
            kw["rig"] = rig  # the scene's own rig (datasets with a rig per scene)
        result = detector.detect(left, right, **kw)
    except InputError as exc:
        rec.error = str(exc)
        log.warning("%s", exc)
        return rec
    except Exception as exc:  # one image's failure must not lose a long run; it is counted and named
        rec.error = f"{item.path}: {type(exc).__name__}: {exc}"
        log.warning("%s", rec.error, exc_info=log.isEnabledFor(logging.DEBUG))
        return rec
    rec.seconds = time.perf_counter() - t0
    doc = result.to_json()
    poles_json = doc.get("poles", [])
    cands = getattr(result, "candidates", None)
    # prediction records: every classified segment, linked to the reported pole with the same box
    records = prediction_records(poles_json, getattr(result, "poles", []), cands)
    gt_masks = [i.mask() for i in gt] if iou == "mask" else None
    m = match_detections([r["score"] for r in records], [r["bbox"] for r in records] or np.zeros((0, 4)),
                         gt_boxes, pred_masks=[r["mask"] for r in records], gt_masks=gt_masks, iou=iou,
                         pred_centroids=[r["centroid"] for r in records], pred_angles=[r["angle"] for r in records],
                         gt_axes=gt_axes)
    for i, r in enumerate(records):
        detected = r["pole"] is not None
        rec.pred_scores.append(r["score"])
        rec.pred_boxes.append(r["bbox"])
        rec.pred_is_tp.append(bool(m.pred_to_gt[i] >= 0))
        rec.pred_detected.append(detected)
        rec.pred_iou.append(float(m.pred_iou[i]))
        rec.pred_by_axis.append(bool(m.by_axis[i]))
        pos = _vec(poles_json[r["pole"]].get("position")) if detected else None
        rec.pred_distance.append(None if pos is None else float(pos[2]))
        j = int(m.pred_to_gt[i])
        if j >= 0 and detected:
            rec.gt_detected[j] = True
            if gt_truth[j] >= 0 and rig is not None:
                ray = None
                if r["centroid"] is not None:
                    und = cv2.undistortPoints(np.asarray(r["centroid"], float).reshape(1, 1, 2), rig.K1, rig.D1)
                    ray = np.array([und[0, 0, 0], und[0, 0, 1], 1.0])
                errs = pole_errors(poles_json[r["pole"]], truth_poles[gt_truth[j]], rig, ray)
                errs["distance"] = gt_distance[j]
                rec.pole_errors.append(errs)
    if truth is not None and right is not None:
        rec.crossarm = crossarm_errors(doc.get("crossarms", []), truth.get("crossarm"), rig,
                                       (left.shape[1], left.shape[0]))
    return rec


# ---------------------------------------------------------------------------------------------- per model
def load_model(name: str, rig=None, merge: bool = True, threshold: float | None = None,
               verify_threshold: float | None = None, stereo_score: bool = True, spec=None):
    """A :class:`polenet.Detector` for ``name`` (shipped name or ONNX file), or the OpenCV peer.

    ``merge``: the detector joins collinear fragments of accepted segments (``Detector(merge=)``);
    ``threshold``: decision threshold instead of the model's own (``None``: the model's; not the peer's);
    ``verify_threshold``: the stereo verification threshold instead of the model's own (``Detector``);
    ``stereo_score``: ``False`` turns a model's stored stereo score off (``Detector(fusion=None)``);
    ``spec``: the pole spec (a :class:`~polenet.spec.PoleSpec`, a file or a shipped name; ``None``: the
    default); the OpenCV peer has its own fixed gate."""
    if name == PEER_NAME:
        from polenet.evaluate.peer import OpenCVPeer, peer_bounds_from

        bounds = None
        try:
            from polenet import Detector

            bounds = peer_bounds_from(Detector.load("hand-tuned").metadata)
        except Exception as exc:  # the shipped hand-tuned model may be absent: use the peer's own copy
            log.info("opencv-peer: hand-tuned model not loadable (%s); using the peer's built-in bounds", exc)
        return OpenCVPeer(bounds=bounds, rig=rig)
    from polenet import Detector

    return Detector.load(name, rig=rig, merge=merge, threshold=threshold, verify_threshold=verify_threshold,
                         fusion="model" if stereo_score else None, spec=spec)


def dataset_spec(root: str | os.PathLike):
    """The pole spec a labelled dataset was made for: its ``pole-spec.yaml`` (``polenet data synth`` writes
    one), else ``None`` (the shipped default). A spec file that does not read is an ``InputError``."""
    from polenet.spec import PoleSpec

    path = Path(root) / "pole-spec.yaml"
    return PoleSpec.load(path) if path.is_file() else None


def resolve_spec(spec, root: str | os.PathLike):
    """``spec`` as evaluation takes it: ``"dataset"`` -> :func:`dataset_spec` of ``root``; a
    :class:`~polenet.spec.PoleSpec`, a file or a shipped name -> that spec; ``None`` -> ``None`` (default)."""
    from polenet.spec import PoleSpec, load_spec

    if isinstance(spec, str) and spec == "dataset":
        return dataset_spec(root)
    if spec is None or isinstance(spec, PoleSpec):
        return spec
    return load_spec(spec)


class _RigCache:
    """One rig per calib.yaml, and one loaded model per (model, rig)."""

    def __init__(self, model: str, root: Path, merge: bool = True, threshold: float | None = None,
                 verify_threshold: float | None = None, stereo_score: bool = True, spec=None):
        self.model = model
        self.spec = spec
        self.stereo_score = stereo_score
        self.root = root
        self.merge = merge
        self.threshold = threshold
        self.verify_threshold = verify_threshold
        self._rigs: dict[str, Any] = {}
        self._det_key: str | None = None
        self._det = None

    def rig_for(self, item) -> tuple[Any, Path | None]:
        from polenet.stereo.rig import StereoRig

        if not item.is_pair:
            return None, None
        for cand in (Path(item.path).parent / "calib.yaml", self.root / "calib.yaml"):
            if cand.is_file():
                key = str(cand)
                if key not in self._rigs:
                    self._rigs[key] = StereoRig.load(cand)
                return self._rigs[key], cand
        return None, None

    def detector_for(self, rig_path: Path | None):
        if self._det is not None and _accepts(self._det, "rig"):
            return self._det  # one load serves every rig: the rig goes with each detect call
        key = str(rig_path)
        if self._det is None or key != self._det_key:
            rig = self._rigs.get(str(rig_path)) if rig_path is not None else None
            self._det = load_model(self.model, rig=rig, merge=self.merge, threshold=self.threshold,
                                   verify_threshold=self.verify_threshold, stereo_score=self.stereo_score,
                                   spec=self.spec)
            self._det_key = key
        return self._det


def labelled_pairs(dataset, model: str = "stereo"):
    """The labelled stereo pairs of a dataset (a folder or a loaded one) that have a rig: per pair
    ``(item, rig, left, right, pole_boxes)``, the images read (``polenet.imageio.read_image``) and the
    labelled pole boxes ``[x0, y0, x1, y1]``; items without a right image or a calibration are left out."""
    from polenet.data.dataset import load_dataset
    from polenet.imageio import read_image

    ds = load_dataset(dataset) if isinstance(dataset, (str, os.PathLike)) else dataset
    cache = _RigCache(model, Path(ds.root))
    for item in ds:
        rig, _ = cache.rig_for(item)
        if rig is None or item.right_path is None:
            continue
        boxes = [list(i.bbox) for i in item.instances if i.category == "pole"]
        yield item, rig, read_image(item.path), read_image(item.right_path), boxes


@dataclass
class ModelEval:
    """All of one model's figures on one dataset."""

    model: str
    model_info: dict
    images: list[ImageEval]
    bins: tuple[tuple[float, float], ...]
    focal_baseline: tuple[float, float] | None = None

    # -------------------------------------------------------------- aggregate figures
    def summary(self) -> dict:
        imgs = [i for i in self.images if i.error is None]
        n_gt = sum(len(i.gt_boxes) for i in imgs)
        tp, fp, fn, tn = (sum(getattr(i, k) for i in imgs) for k in ("tp", "fp", "fn", "tn"))
        scores = [s for i in imgs for s in i.pred_scores]
        is_tp = [t for i in imgs for t in i.pred_is_tp]
        curve = M.pr_curve(scores, is_tp, n_gt)
        det = M.precision_recall_f1(tp, fp, fn)
        out: dict[str, Any] = {
            "model": self.model, "model_info": self.model_info,
            "images": len(self.images), "images_failed": len(self.images) - len(imgs),
            "failures": [i.error for i in self.images if i.error is not None][:10],
            "labelled_poles": n_gt, "segments": len(scores),
            "detection": det,
            "ap50_coco": M.average_precision_coco(scores, is_tp, n_gt),
            "ap50_voc": M.average_precision_voc(scores, is_tp, n_gt),
            "confusion": M.confusion_matrix(tp, fn, fp, tn),
            "pr_curve": curve.to_dict(),
            "matched_by_axis_rule": sum(1 for i in imgs for a, d in zip(i.pred_by_axis, i.pred_detected) if a and d),
            "seconds_per_image": float(np.median([i.seconds for i in imgs])) if imgs else float("nan"),
        }
        # by illumination
        by_light = {}
        for cond in sorted({i.light for i in imgs if i.light is not None},
                           key=lambda c: (M.LIGHT_CONDITIONS.index(c) if c in M.LIGHT_CONDITIONS else 99, c)):
            sel = [i for i in imgs if i.light == cond]
            by_light[cond] = {"images": len(sel), **M.precision_recall_f1(sum(i.tp for i in sel),
                                                                          sum(i.fp for i in sel),
                                                                          sum(i.fn for i in sel))}
        out["by_light"] = by_light
        # by distance: recall over labelled poles by true distance, false positives by measured distance
        by_dist = {}
        for low, high in self.bins:
            lab = M.bin_label(low, high)
            g = [(d, det_) for i in imgs for d, det_ in zip(i.gt_distance, i.gt_detected) if M.distance_bin(d, self.bins) == lab]
            fps = sum(1 for i in imgs for d, t, dd in zip(i.pred_distance, i.pred_is_tp, i.pred_detected)
                      if dd and not t and M.distance_bin(d, self.bins) == lab)
            found = sum(1 for _, x in g if x)
            by_dist[lab] = {"labelled": len(g), "detected": found,
                            "recall": found / len(g) if g else float("nan"), "false_positives": fps}
        unknown = [x for i in imgs for d, x in zip(i.gt_distance, i.gt_detected) if M.distance_bin(d, self.bins) is None]
        by_dist["unknown"] = {"labelled": len(unknown), "detected": int(sum(unknown)),
                              "recall": (sum(unknown) / len(unknown)) if unknown else float("nan")}
        out["by_distance"] = by_dist
        # 3D errors
        errs = [e for i in imgs for e in i.pole_errors]
        if errs:
            dists = [e.get("distance") for e in errs]
            out["errors_3d"] = {k: M.errors_by_bin(dists, [e.get(k) for e in errs], self.bins) for k in
                                ("position", "depth", "depth_ratio", "diameter", "inclination", "axis")}
            out["errors_3d"]["units"] = {"position": "m", "depth": "m", "depth_ratio": "x stereo bound",
                                         "diameter": "m", "inclination": "deg", "axis": "deg"}
        else:
            out["errors_3d"] = None
        arms = [i.crossarm for i in imgs if i.crossarm is not None]
        if arms:
            hd = [(a["distance"], e) for a in arms for e in a["hole_errors"]]
            nd = [(a["distance"], e) for a in arms for e in a["nut_errors"]]
            sd = [(a["distance"], a["screw_direction"]) for a in arms if a["screw_direction"] is not None]
            ht, hf = sum(a["holes_true"] for a in arms), sum(a["holes_found"] for a in arms)
            nt, nf = sum(a["nuts_true"] for a in arms), sum(a["nuts_found"] for a in arms)
            hv = sum(a.get("holes_in_view", a["holes_true"]) for a in arms)
            hfv = sum(a.get("holes_found_in_view", a["holes_found"]) for a in arms)
            out["crossarm"] = {
                "visible": len(arms), "found": sum(a["found"] for a in arms),
                "found_rate": sum(a["found"] for a in arms) / len(arms),
                "hole_recall": hf / ht if ht else float("nan"), "nut_recall": nf / nt if nt else float("nan"),
                # the holes whose centres are inside both images: what stereo can measure at all
                "holes_in_view": hv, "hole_recall_in_view": hfv / hv if hv else float("nan"),
                "hole_gate_m": HOLE_GATE_M, "nut_gate_m": NUT_GATE_M,
                "hole_error": M.errors_by_bin([d for d, _ in hd], [e for _, e in hd], self.bins),
                "nut_error": M.errors_by_bin([d for d, _ in nd], [e for _, e in nd], self.bins),
                "screw_direction_deg": M.errors_by_bin([d for d, _ in sd], [e for _, e in sd], self.bins),
            }
        else:
            out["crossarm"] = None
        return out


def evaluate_model(model: str, dataset, bins: Sequence[tuple[float, float]] = M.DEFAULT_DISTANCE_BINS,
                   limit: int | None = None, iou: str = "box", axis_rule: bool = True,
                   progress: bool = True, merge: bool = True, threshold: float | None = None,
                   verify_threshold: float | None = None, stereo_score: bool = True,
                   spec="dataset") -> ModelEval:
    """Run one model over a dataset (the first ``limit`` items) and score every image.

    ``spec``: the pole spec the detector gates and measures with (:func:`resolve_spec`); by default the
    dataset's own ``pole-spec.yaml`` where it has one (its cross-arms and nuts follow it), else the default."""
    from tqdm import tqdm

    items = list(dataset)[:limit] if limit else list(dataset)
    spec = resolve_spec(spec, dataset.root)
    cache = _RigCache(model, Path(dataset.root), merge=merge, threshold=threshold, verify_threshold=verify_threshold,
                      stereo_score=stereo_score, spec=spec)
    images: list[ImageEval] = []
    info: dict = {}
    fb = None
    for item in tqdm(items, desc=f"evaluate {model}", unit="img", disable=not progress, leave=False):
        try:
            rig, rig_path = cache.rig_for(item)
        except InputError as exc:  # a bad calibration spoils this scene only
            log.warning("%s", exc)
            n = sum(1 for i in item.instances if i.category == "pole")
            images.append(ImageEval(name=item.pair or Path(item.path).name, path=str(item.path), right_path=None,
                                    light=None, gt_boxes=[list(i.bbox) for i in item.instances if i.category == "pole"],
                                    gt_distance=[None] * n, gt_detected=[False] * n, pred_scores=[], pred_boxes=[],
                                    pred_is_tp=[], pred_detected=[], pred_iou=[], pred_distance=[], error=str(exc)))
            continue
        det = cache.detector_for(rig_path)  # a bad model is fatal: InputError goes up
        if rig is not None and fb is None:
            fb = (rig.focal_px, rig.baseline)
        if not info:
            info = {"name": getattr(det, "model_name", model), "threshold": getattr(det, "threshold", None),
                    "verify_threshold": getattr(det, "verify_threshold", None),
                    "stereo_score": getattr(det, "fusion", None) is not None,
                    "pole_spec": getattr(getattr(det, "spec", None), "name", None),
                    "exposure": (asdict(det.exposure) if getattr(det, "exposure", None) is not None
                                 else None),
                    "sha256": getattr(det, "sha256", None) or getattr(getattr(det, "model", None), "sha256", None),
                    "bounds": hsv_bounds_of(det)}
        truth = read_truth(Path(item.path).parent / "truth.json") if item.is_pair else None
        images.append(evaluate_image(det, item, rig, truth, iou=iou, axis_rule=axis_rule))
    return ModelEval(model=model, model_info=info, images=images, bins=tuple(bins), focal_baseline=fb)


def pooled_counts(model: str, sets: Sequence[tuple[str, Any]], **kwargs) -> tuple[dict, list[tuple[str, dict]]]:
    """One model over several labelled sets (``(name, dataset)`` pairs), its detection counts pooled.

    Each set is scored by :func:`evaluate_model` (``kwargs`` go to it); the pooled precision, recall and
    F1 are those of the summed TP / FP / FN (NaN where undefined: no detection, no labelled pole), not a
    mean of the sets'. Returns ``(pooled, [(name, summary), ...])``, ``pooled`` with keys ``tp``, ``fp``,
    ``fn``, ``precision``, ``recall``, ``f1``."""
    tp = fp = fn = 0
    per_set = []
    for name, ds in sets:
        s = evaluate_model(model, ds, progress=False, **kwargs).summary()
        d = s["detection"]
        tp, fp, fn = tp + d["tp"], fp + d["fp"], fn + d["fn"]
        per_set.append((name, s))
    nan = float("nan")
    pooled = {"tp": tp, "fp": fp, "fn": fn, "precision": tp / (tp + fp) if tp + fp else nan,
              "recall": tp / (tp + fn) if tp + fn else nan,
              "f1": 2 * tp / (2 * tp + fp + fn) if tp + fp and tp + fn else nan}
    return pooled, per_set


def describe_pooled(pooled: dict, per_set: Sequence[tuple[str, dict]]) -> str:
    """One line of :func:`pooled_counts`' result: the pooled F1 and counts, then each set's F1 / AP50."""
    cells = "; ".join(f"{Path(name).name} {s['detection']['f1']:.3f}/{s['ap50_coco']:.3f}" for name, s in per_set)
    return (f"pooled F1 {pooled['f1']:.3f} (tp {pooled['tp']}, fp {pooled['fp']}, fn {pooled['fn']}); "
            f"F1/AP50 {cells}")


def hsv_bounds_of(detector) -> dict | None:
    """The six HSV bounds in a detector's metadata (hue radians), or ``None``."""
    from polenet.evaluate.peer import peer_bounds_from

    return peer_bounds_from(getattr(detector, "metadata", None))


# ---------------------------------------------------------------------------------------------- pixels
def sample_hsv_pixels(dataset, limit: int | None = None, per_image: int = 3000, seed: int = 0,
                      progress: bool = True) -> dict:
    """HSV of labelled pole pixels and of other pixels, sampled evenly from the dataset's left images.

    Returns ``{"pole": (N, 3), "other": (M, 3), "box_only": int}``: H in radians [0, 2π), S and V in
    [0, 1] (OpenCV's float HSV, the same as kornia's), deterministic for a given seed. Pole pixels come
    from the labelled masks; ``box_only`` counts pole labels that were boxes alone (their whole box
    counts as pole, so the pole histogram holds some background there).
    """
    from tqdm import tqdm

    from polenet.imageio import read_image, white_level

    items = list(dataset)[:limit] if limit else list(dataset)
    rng = np.random.default_rng(seed)
    pole, other, box_only = [], [], 0
    for item in tqdm(items, desc="sample pixels", unit="img", disable=not progress, leave=False):
        poles = [i for i in item.instances if i.category == "pole"]
        try:
            img = read_image(item.path)
        except InputError as exc:
            log.warning("%s", exc)
            continue
        box_only += sum(1 for i in poles if i.box_only)
        f = img.astype(np.float32) / np.float32(white_level(img))
        hsv = cv2.cvtColor(f, cv2.COLOR_BGR2HSV).reshape(-1, 3)
        hsv[:, 0] = np.deg2rad(hsv[:, 0]) % (2 * np.pi)
        mask = np.zeros(img.shape[:2], bool)
        for inst in poles:
            mask |= inst.mask()
        flat = mask.reshape(-1)
        for sel, out in ((np.flatnonzero(flat), pole), (np.flatnonzero(~flat), other)):
            if sel.size:
                pick = sel if sel.size <= per_image else rng.choice(sel, per_image, replace=False)
                out.append(hsv[np.sort(pick)])
    cat = (lambda xs: np.concatenate(xs) if xs else np.zeros((0, 3), np.float32))
    return {"pole": cat(pole), "other": cat(other), "box_only": box_only}


# ---------------------------------------------------------------------------------------------- the command
def _file_stem(model: str, index: int, used: set[str]) -> str:
    import re

    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", Path(model).stem if model.endswith(".onnx") else model) or "model"
    if stem in used:
        stem = f"{stem}_{index}"
    used.add(stem)
    return stem


def evaluate_dataset(dataset_path: str | os.PathLike, models: Sequence[str], out_dir: str | os.PathLike,
                     limit: int | None = None, bins: Sequence[tuple[float, float]] = M.DEFAULT_DISTANCE_BINS,
                     iou: str = "box", axis_rule: bool = True, worst: int = 12, progress: bool = True,
                     command: str = "", merge: bool = True, threshold: float | None = None,
                     verify_threshold: float | None = None, stereo_score: bool = True,
                     spec="dataset") -> dict:
    """Evaluate every model on one dataset and write ``report.md``, ``report.json`` and the plots.

    ``spec``: as :func:`evaluate_model` takes it (default: the dataset's ``pole-spec.yaml``, else the default).

    Returns:
        the ``report.json`` document.
    """
    from polenet.atomic import write_text_atomic
    from polenet.data.dataset import load_dataset
    from polenet.evaluate import plots
    from polenet.evaluate.report import build_report, dumps, render_markdown

    if not models:
        raise ValueError("no model to evaluate")
    if limit is not None and limit <= 0:
        raise ValueError(f"--limit must be positive, got {limit}")
    bins = M.check_bins(bins)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(out, "output path exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    for m in models:  # fail fast on a missing or corrupt model, before the long run
        load_model(m)
    ds = load_dataset(dataset_path)
    spec = resolve_spec(spec, ds.root)  # a bad spec file fails here, before the long run
    items = list(ds)[:limit] if limit else list(ds)
    n_truth = sum(1 for it in items if it.is_pair and (Path(it.path).parent / "truth.json").is_file())
    evals = [evaluate_model(m, ds, bins=bins, limit=limit, iou=iou, axis_rule=axis_rule, progress=progress,
                            merge=merge, threshold=threshold, verify_threshold=verify_threshold,
                            stereo_score=stereo_score, spec=spec) for m in models]
    summaries = [e.summary() for e in evals]
    figures: dict[str, Any] = {}
    figures["pr_curves"] = plots.plot_pr_curves(summaries, out / "pr_curves.png",
                                                title=f"{Path(dataset_path).name}: precision-recall").name
    pixels = sample_hsv_pixels(ds, limit=limit, progress=progress)
    boxes = {e.model: e.model_info.get("bounds") for e in evals}
    if not ({"hand-tuned", PEER_NAME} & set(boxes)):  # the learned boxes are always shown against the seeds'
        from polenet.evaluate.peer import HAND_TUNED_BOUNDS

        boxes["seeds' hand-tuned box"] = dict(HAND_TUNED_BOUNDS)
    figures["hsv_bounds"] = plots.plot_hsv_bounds(
        pixels, boxes, out / "hsv_bounds.png",
        title=f"{Path(dataset_path).name}: colour boxes over the labelled pixels").name
    errs = {e.model: [x for im in e.images for x in im.pole_errors] for e in evals}
    if any(errs.values()):
        fb = next((e.focal_baseline for e in evals if e.focal_baseline), None)
        figures["error_vs_distance"] = plots.plot_error_vs_distance(
            errs, out / "error_vs_distance.png", *(fb or (None, None))).name
    used: set[str] = set()
    figures["worst_cases"] = {}
    for k, e in enumerate(evals):
        p = plots.plot_worst_cases(e.model, e.images, out / f"worst_{_file_stem(e.model, k, used)}.jpg", k=worst)
        figures["worst_cases"][e.model] = None if p is None else p.name
    dataset_info = {"name": Path(dataset_path).name, "path": str(dataset_path), "layout": ds.layout,
                    "images": len(items), "pairs": any(it.is_pair for it in items), "with_truth": n_truth}
    report = build_report(dataset_info, summaries, {e.model: [im.to_dict() for im in e.images] for e in evals},
                          figures, pixels, command, bins)
    write_text_atomic(out / "report.json", dumps(report))
    write_text_atomic(out / "report.md", render_markdown(report))
    return report
