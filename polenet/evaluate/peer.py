"""The plain-OpenCV peer: the seeds' pipeline as a user would write it with OpenCV calls and NumPy.

This is the yardstick for polenet's speed and accuracy claims, not a part of the runtime. It runs the
hand-tuned thresholds through ``cv2.cvtColor`` (HSV), ``cv2.inRange``, ``cv2.Canny``,
``cv2.HoughLinesP`` (keeping 80-100 degree and -10..10 degree lines), the AND of the colour mask with the
complement of edges and lines (which splits touching bodies, seed 2014), ``cv2.connectedComponentsWithStats``,
``cv2.moments`` + ``cv2.HuMoments`` per segment and a fixed rule in place of the MLP. With a right image
and a rig it rectifies both images, matches the centroid and the two silhouette edge points on the
centroid's row by normalised cross-correlation (``cv2.matchTemplate``) along the rectified row, and
triangulates them (``cv2.triangulatePoints``) for the position, the diameter and, from the upper and
lower thirds of the segment, the axis and inclination.

The rule's score is a product of three logistic factors: elongation (Hu's first invariant),
verticality (the segment's axis within about 15 degrees of vertical) and height (a fraction of the
image). It is soft so that a PR curve can be drawn for the peer, and fixed: nothing here is fitted.

:class:`OpenCVPeer` answers like :class:`polenet.Detector` (``detect(left, right, keep_all)`` returning a
:class:`polenet.runtime.result.DetectionResult`, ``threshold``, ``model_name``, ``metadata``), so that
``polenet evaluate --model opencv-peer`` scores it beside the shipped models.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from polenet.imageio import as_bgr, white_level
from polenet.runtime.result import Candidate, DetectionResult, PoleDetection, View2D

#: The hand-tuned HSV box the peer uses: H in radians (0..2π), S and V in [0, 1]. The 2014 paper's
#: statistical fit of concrete gives H mean 0.585 and sigma 0.045 on a 0..1 hue scale, so mean +- 3 sigma is
#: [0.45, 0.72] of a turn (2.83..4.52 rad); V 5-95 %; any saturation. These are the values of
#: ``polenet.perception.PolePerception.hand_tuned()`` (the shipped ``hand-tuned`` model), so that the peer
#: and that model see the same colour box; :func:`peer_bounds_from` reads them from a model's metadata.
HAND_TUNED_BOUNDS: dict[str, float] = {
    "hue_low": 2 * math.pi * (0.585 - 3 * 0.045),
    "hue_high": 2 * math.pi * (0.585 + 3 * 0.045),
    "sat_low": 0.0,
    "sat_high": 1.0,
    "val_low": 0.05,
    "val_high": 0.95,
}

BOUND_KEYS = ("hue_low", "hue_high", "sat_low", "sat_high", "val_low", "val_high")


def bounds_to_inrange(bounds: dict[str, float]) -> list[tuple[np.ndarray, np.ndarray]]:
    """HSV box (hue radians, S/V in [0, 1]) -> ``cv2.inRange`` ranges on OpenCV's 8-bit HSV (H 0..179).

    A hue window that wraps past red (``hue_high < hue_low``) becomes two ranges, to be OR-ed.
    """
    missing = [k for k in BOUND_KEYS if k not in bounds]
    if missing:
        raise ValueError(f"HSV bounds lack {', '.join(missing)}")
    two_pi = 2 * math.pi
    lo = (bounds["hue_low"] % two_pi) / two_pi * 180.0
    width = ((bounds["hue_high"] - bounds["hue_low"]) % two_pi) / two_pi * 180.0
    lo_h, hi_h = int(math.ceil(lo - 1e-9)), int(math.floor(lo + width + 1e-9))
    s0, s1 = int(math.ceil(bounds["sat_low"] * 255 - 1e-9)), int(math.floor(bounds["sat_high"] * 255 + 1e-9))
    v0, v1 = int(math.ceil(bounds["val_low"] * 255 - 1e-9)), int(math.floor(bounds["val_high"] * 255 + 1e-9))

    def rng(a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
        return (np.array([a, max(s0, 0), max(v0, 0)], np.uint8), np.array([b, min(s1, 255), min(v1, 255)], np.uint8))

    if hi_h <= 179:
        return [rng(lo_h, hi_h)]
    return [rng(lo_h, 179), rng(0, hi_h - 180)]


def _sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-max(-60.0, min(60.0, x))))


def rule_score(hu1: float, angle_deg: float, height_frac: float) -> float:
    """The peer's fixed pole rule, in [0, 1]: elongated, near vertical, tall enough."""
    elong = _sigmoid((hu1 - 0.20) / 0.03)
    vertical = _sigmoid((15.0 - abs(angle_deg - 90.0)) / 3.0)
    tall = _sigmoid((height_frac - 0.12) / 0.03)
    return elong * vertical * tall


def segment_axis_angle(m: dict) -> float:
    """Image axis angle of a segment from its moments, degrees from the horizontal in [0, 180)."""
    mu20, mu02, mu11 = m["mu20"], m["mu02"], m["mu11"]
    theta = 0.5 * math.atan2(2.0 * mu11, mu20 - mu02)  # image coords (v down), from +u
    return math.degrees(-theta) % 180.0


@dataclass
class _Rectified:
    map1: tuple[np.ndarray, np.ndarray]
    map2: tuple[np.ndarray, np.ndarray]
    R1: np.ndarray
    P1: np.ndarray
    P2: np.ndarray


class OpenCVPeer:
    """The seed pipeline in plain OpenCV (module doc).

    Args:
        bounds: the HSV box; default :data:`HAND_TUNED_BOUNDS`.
        rig: a :class:`polenet.StereoRig` for the 3D part, or ``None`` (2D only).
        threshold: the rule's decision threshold.
        min_area_frac: segments smaller than this fraction of the image are dropped before the rule.
    """

    model_name = "opencv-peer"

    def __init__(self, bounds: dict[str, float] | None = None, rig=None, threshold: float = 0.5,
                 min_area_frac: float = 0.001, canny: tuple[int, int] = (50, 150), max_disparity: int = 200,
                 patch: int = 7):
        self.bounds = dict(HAND_TUNED_BOUNDS if bounds is None else bounds)
        self.ranges = bounds_to_inrange(self.bounds)
        self.threshold = float(threshold)
        self.min_area_frac = float(min_area_frac)
        self.canny = canny
        self.max_disparity = int(max_disparity)
        self.patch = int(patch)
        self.rig = rig
        self.metadata = {**self.bounds, "decision_threshold": self.threshold, "kind": "plain OpenCV, fixed rule"}
        self._rect: _Rectified | None = None
        if rig is not None:
            R1, R2, P1, P2, _Q, _r1, _r2 = cv2.stereoRectify(rig.K1, rig.D1, rig.K2, rig.D2, rig.image_size, rig.R,
                                                             rig.T.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
            m1 = cv2.initUndistortRectifyMap(rig.K1, rig.D1, R1, P1, rig.image_size, cv2.CV_16SC2)
            m2 = cv2.initUndistortRectifyMap(rig.K2, rig.D2, R2, P2, rig.image_size, cv2.CV_16SC2)
            self._rect = _Rectified(m1, m2, R1, P1, P2)

    @property
    def sha256(self) -> str:
        return "opencv-peer"

    # ------------------------------------------------------------------ 2D
    @staticmethod
    def _to_u8(image: np.ndarray) -> np.ndarray:
        bgr = as_bgr(image)
        if bgr.dtype == np.uint8:
            return bgr
        return cv2.convertScaleAbs(bgr, alpha=255.0 / white_level(bgr))

    def segment(self, bgr_u8: np.ndarray, timing: dict | None = None) -> tuple[list[dict], np.ndarray]:
        """Colour, edges, lines, AND, components, Hu, rule. Returns (segments, grey image)."""
        t = timing if timing is not None else {}
        h, w = bgr_u8.shape[:2]
        t0 = time.perf_counter()
        hsv = cv2.cvtColor(bgr_u8, cv2.COLOR_BGR2HSV)
        t1 = time.perf_counter()
        colour = cv2.inRange(hsv, *self.ranges[0])
        for lo, hi in self.ranges[1:]:
            colour = cv2.bitwise_or(colour, cv2.inRange(hsv, lo, hi))
        t2 = time.perf_counter()
        grey = cv2.cvtColor(bgr_u8, cv2.COLOR_BGR2GRAY)
        edges = cv2.Canny(grey, *self.canny)
        t3 = time.perf_counter()
        lines = cv2.HoughLinesP(edges, 1, np.pi / 180, threshold=60, minLineLength=max(20, h // 10), maxLineGap=5)
        cut = edges.copy()
        for x0, y0, x1, y1 in (np.asarray(lines).reshape(-1, 4) if lines is not None else np.zeros((0, 4), int)):
            ang = math.degrees(math.atan2(-(int(y1) - int(y0)), int(x1) - int(x0))) % 180.0
            if 80.0 <= ang <= 100.0 or ang <= 10.0 or ang >= 170.0:
                cv2.line(cut, (int(x0), int(y0)), (int(x1), int(y1)), 255, 2)
        t4 = time.perf_counter()
        seg = cv2.bitwise_and(colour, cv2.bitwise_not(cut))
        t5 = time.perf_counter()
        n, labels, stats, cents = cv2.connectedComponentsWithStats(seg, connectivity=4)
        t6 = time.perf_counter()
        min_area = self.min_area_frac * h * w
        segments = []
        for k in range(1, n):
            x, y, bw, bh, area = (int(v) for v in stats[k])
            if area < min_area:
                continue
            roi = (labels[y:y + bh, x:x + bw] == k).astype(np.uint8)
            m = cv2.moments(roi, binaryImage=True)
            hu = cv2.HuMoments(m).reshape(-1)
            angle = segment_axis_angle(m)
            score = rule_score(float(hu[0]), angle, bh / h)
            segments.append({"label": k, "score": score, "bbox": [x, y, x + bw, y + bh], "area": area,
                             "centroid": [float(cents[k][0]), float(cents[k][1])], "angle": angle, "hu": hu,
                             "roi": roi})
        t7 = time.perf_counter()
        for key, dt in (("hsv", t1 - t0), ("in_range", t2 - t1), ("canny", t3 - t2), ("hough", t4 - t3),
                        ("and", t5 - t4), ("components", t6 - t5), ("hu_rule", t7 - t6)):
            t[key] = t.get(key, 0.0) + 1e3 * dt
        return segments, grey

    # ------------------------------------------------------------------ 3D
    def _match(self, left_r: np.ndarray, right_r: np.ndarray, pts: np.ndarray) -> np.ndarray:
        """Match rectified left points along the same row of the rectified right image (NCC)."""
        r = self.patch
        h, w = left_r.shape
        out = np.full((len(pts), 2), np.nan)
        for i, (x, y) in enumerate(pts):
            xi, yi = int(round(x)), int(round(y))
            if not (r <= xi < w - r and r <= yi < h - r):
                continue
            tpl = left_r[yi - r:yi + r + 1, xi - r:xi + r + 1]
            if float(tpl.std()) < 2.0:
                continue
            x_lo = max(0, xi - self.max_disparity - r)
            x_hi = min(w, xi + r + 1)
            strip = right_r[yi - r:yi + r + 1, x_lo:x_hi]
            if strip.shape[1] < tpl.shape[1]:
                continue
            res = cv2.matchTemplate(strip, tpl, cv2.TM_CCOEFF_NORMED).reshape(-1)
            j = int(np.argmax(res))
            if res[j] < 0.6:
                continue
            dj = 0.0
            if 0 < j < res.size - 1:
                a, b, c = float(res[j - 1]), float(res[j]), float(res[j + 1])
                den = a - 2 * b + c
                dj = 0.5 * (a - c) / den if den < 0 else 0.0
            out[i] = (x_lo + j + dj + r + (x - xi), y)
        return out

    def _triangulate(self, pl: np.ndarray, pr: np.ndarray) -> np.ndarray:
        rc = self._rect
        ok = np.all(np.isfinite(pr), axis=1)
        X = np.full((len(pl), 3), np.nan)
        if ok.any():
            h4 = cv2.triangulatePoints(rc.P1, rc.P2, pl[ok].T.astype(np.float64), pr[ok].T.astype(np.float64))
            Xr = (h4[:3] / h4[3]).T  # rectified left frame
            X[ok] = Xr @ rc.R1  # R1^T applied to each row: back to the left camera frame
        return X

    def _rectify(self, grey_l: np.ndarray, right_u8: np.ndarray, timing: dict) -> tuple[np.ndarray, np.ndarray]:
        rc = self._rect
        t0 = time.perf_counter()
        left_r = cv2.remap(grey_l, *rc.map1, cv2.INTER_LINEAR)
        right_r = cv2.remap(cv2.cvtColor(right_u8, cv2.COLOR_BGR2GRAY), *rc.map2, cv2.INTER_LINEAR)
        timing["rectify"] = timing.get("rectify", 0.0) + 1e3 * (time.perf_counter() - t0)
        return left_r, right_r

    def _pole_3d(self, seg: dict, left_r: np.ndarray, right_r: np.ndarray, timing: dict) -> dict:
        rc = self._rect
        t1 = time.perf_counter()
        x0, y0, x1, y1 = seg["bbox"]
        roi = seg["roi"]
        cu, cv_ = seg["centroid"]
        row = roi[int(round(cv_)) - y0] if 0 <= int(round(cv_)) - y0 < roi.shape[0] else np.zeros(0)
        cols = np.nonzero(row)[0]
        pts = [[cu, cv_]]
        if cols.size:
            pts += [[x0 + cols.min() - 0.5, cv_], [x0 + cols.max() + 0.5, cv_]]
        else:
            pts += [[np.nan, np.nan]] * 2
        for lo, hi in ((0.0, 1 / 3), (2 / 3, 1.0)):  # centroids of the top and bottom thirds
            a, b = int(lo * roi.shape[0]), max(int(hi * roi.shape[0]), int(lo * roi.shape[0]) + 1)
            ys, xs = np.nonzero(roi[a:b])
            pts.append([x0 + xs.mean(), y0 + a + ys.mean()] if ys.size else [np.nan, np.nan])
        pts_l = np.asarray(pts, dtype=np.float64)
        good = np.all(np.isfinite(pts_l), axis=1)
        rect_l = np.full_like(pts_l, np.nan)
        if good.any():
            rect_l[good] = cv2.undistortPoints(pts_l[good].reshape(-1, 1, 2), self.rig.K1, self.rig.D1, R=rc.R1,
                                               P=rc.P1).reshape(-1, 2)
        rect_r = np.full_like(rect_l, np.nan)
        rect_r[good] = self._match(left_r, right_r, rect_l[good])
        t2 = time.perf_counter()
        X = self._triangulate(rect_l, rect_r)
        out: dict = {"position": None, "diameter": None, "axis": None, "inclination_deg": None,
                     "right_centroid": None}
        c, e0, e1, top, bot = X
        if np.all(np.isfinite(e0)) and np.all(np.isfinite(e1)):
            out["diameter"] = float(np.linalg.norm(e1 - e0))
        if np.all(np.isfinite(c)):
            ray = c / np.linalg.norm(c)
            out["position"] = c + (0.5 * out["diameter"] if out["diameter"] else 0.0) * ray
        if np.all(np.isfinite(top)) and np.all(np.isfinite(bot)) and np.linalg.norm(top - bot) > 0:
            ax = (top - bot) / np.linalg.norm(top - bot)
            if ax[1] > 0:
                ax = -ax
            out["axis"] = ax
            out["inclination_deg"] = math.degrees(math.acos(min(1.0, -ax[1])))
        t3 = time.perf_counter()
        for key, dt in (("match", t2 - t1), ("triangulate", t3 - t2)):
            timing[key] = timing.get(key, 0.0) + 1e3 * dt
        return out

    # ------------------------------------------------------------------ API
    def detect(self, left_bgr: np.ndarray, right_bgr: np.ndarray | None = None, keep_all: bool = False
               ) -> DetectionResult:
        """Run the peer on one image or pair; the result has the runtime's types and ``timing_ms``."""
        timing: dict[str, float] = {}
        t_start = time.perf_counter()
        left = self._to_u8(left_bgr)
        right = self._to_u8(right_bgr) if right_bgr is not None else None
        if right is not None and right.shape != left.shape:
            raise ValueError(f"left image is {left.shape[1]}x{left.shape[0]}, right is {right.shape[1]}x{right.shape[0]}")
        if self.rig is not None:
            self.rig.check_image(left)
        h, w = left.shape[:2]
        segments, grey = self.segment(left, timing)
        segments.sort(key=lambda s: -s["score"])
        poles, cands = [], []
        rectified = None
        for s in segments:
            mask = None
            if keep_all or s["score"] >= self.threshold:
                mask = np.zeros((h, w), dtype=bool)
                x0, y0, x1, y1 = s["bbox"]
                mask[y0:y1, x0:x1] = s["roi"].astype(bool)
            if keep_all:
                cands.append(Candidate(score=s["score"], bbox=s["bbox"], mask=mask))
            if s["score"] < self.threshold:
                continue
            det = PoleDetection(score=s["score"], left=View2D(s["bbox"], s["centroid"], s["angle"]), mask=mask)
            if right is not None and self._rect is not None:
                if rectified is None:  # once per pair, for all its poles
                    rectified = self._rectify(grey, right, timing)
                geo = self._pole_3d(s, *rectified, timing)
                det.position, det.diameter = geo["position"], geo["diameter"]
                det.axis, det.inclination_deg = geo["axis"], geo["inclination_deg"]
            poles.append(det)
        timing["total"] = 1e3 * (time.perf_counter() - t_start)
        return DetectionResult(image_size=(w, h), model_name=self.model_name, model_sha256=self.sha256,
                               poles=poles, candidates=cands if keep_all else None, timing_ms=timing)


def peer_bounds_from(metadata: dict | None) -> dict[str, float] | None:
    """The HSV box in a model's metadata (hue radians, S/V in [0, 1]), or ``None``.

    Looked for as six top-level keys (``hue_low`` ...), or inside ``learned_bounds`` (what
    ``polenet export`` writes), given as a dict or as its JSON text.
    """
    if not metadata:
        return None
    for doc in (metadata, metadata.get("learned_bounds")):
        if isinstance(doc, str):
            try:
                import json

                doc = json.loads(doc)
            except ValueError:
                continue
        if not isinstance(doc, dict):
            continue
        try:
            return {k: float(doc[k]) for k in BOUND_KEYS}
        except (KeyError, TypeError, ValueError):
            continue
    return None


def synthetic_pair(width: int = 768, height: int = 494, seed: int = 0, disparity: float = 16.0
                   ) -> tuple[np.ndarray, np.ndarray]:
    """A simple deterministic test pair: a grey-blue tapered pole on a textured street-like background.

    For the speed benchmark when no dataset is given; not a substitute for the synthetic scenes. With
    :func:`polenet.evaluate.speed.default_rig` (f = 800 px, B = 0.12 m) the default 16 px disparity puts
    the pole at Z = 6 m, 28-40 px wide: 0.21-0.30 m, a diameter the default pole spec accepts, so that
    the timed pipeline is the whole one (at 40 px it was 0.08-0.12 m and the learned models' diameter
    gate, rightly, rejected it).
    """
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    base = np.empty((height, width, 3), np.float32)
    base[..., 0] = 170 + 40 * (yy / height)  # sky-ish at the top, road at the bottom
    base[..., 1] = 150 - 30 * (yy / height)
    base[..., 2] = 110 - 20 * (yy / height)
    noise = cv2.GaussianBlur(rng.normal(0, 18, (height, width, 3)).astype(np.float32), (0, 0), 2.0)
    out = []
    for shift in (0.0, -disparity):
        img = base + noise
        cx = 0.45 * width + shift
        half = 14 + 6 * (yy / height)
        pole = np.abs(xx - cx) < half
        shade = 1.0 - 0.3 * np.clip((xx - cx) / np.maximum(half, 1), -1, 1)
        img[pole] = (np.array([150, 140, 128], np.float32) * shade[pole, None])
        out.append(np.clip(img, 0, 255).astype(np.uint8))
    return out[0], out[1]


def stage_names(stereo: bool) -> Sequence[str]:
    """The peer's stages in pipeline order (the keys of ``timing_ms``)."""
    s = ("hsv", "in_range", "canny", "hough", "and", "components", "hu_rule")
    return s + (("rectify", "match", "triangulate") if stereo else ())
