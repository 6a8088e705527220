"""The cross-arm in 3D: hole matching, the holes' 3D line, the nuts, the front face and the screw direction.

Frames and units (INTERFACE.md): metres, **left camera** frame (x right, y down, z forward); pixels
``[u, v]`` of the original (distorted) images; ``X_right = R @ X_left + T``. NumPy and OpenCV only.

Epipolar tolerance. ``F`` (``StereoRig.F``, scaled to ``|F| = 1``) relates *undistorted* pixels, so hole
centres are undistorted (``cv2.undistortPoints`` with ``P = K``) before the test. For a left point ``x``
the epipolar line in the right image is ``l = F x``; a right point ``x'`` at a distance ``delta`` pixels
from it has ``|x'^T F x| = delta * sqrt(l_1^2 + l_2^2)``. The seeds' fixed epsilon (0.05-0.15 for their
rig and their scaling of F) therefore stands for a pixel tolerance that depends on the rig and on the
point. Here the pixel tolerance ``tol_px`` (default 2 px: the hole centre's localisation plus the
calibration's residual) is converted per point, ``epsilon_i = tol_px * |(F x_i)_{1,2}|``, which makes
the algebraic test ``|x'^T F x| < epsilon_i`` exactly the geometric one; :func:`epipolar_epsilon` gives
the single number for the image centre, to compare with the seeds' values.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from polenet.crossarm.detect import Arm2D, find_arm_2d
from polenet.runtime.pole import PoleMeasurement, PoleSegment2D, image_line_plane
from polenet.spec import PoleSpec
from polenet.stereo import match_points, triangulate
from polenet.stereo.rig import StereoRig

__all__ = [
    "CrossarmMeasurement",
    "epipolar_epsilon",
    "epipolar_residuals",
    "match_holes",
    "fit_line_3d",
    "fit_plane_through_line",
    "measure_crossarm",
    "arm_angle_range",
    "arm_angle_range_at",
    "face_model_holes",
]

log = logging.getLogger(__name__)

_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 40, 1e-12)
_MIN_HOLES_FOR_LINE = 2
_HOLE_LINE_TOL_M = 0.02      # holes farther than this (or 0.75 x the stereo bound) from the arm's line are dropped
_MAX_ARM_POLE_COS = 0.17     # |cos| between the arm's and the pole's axes above this: not an arm line
_DEFAULT_ANGLE_DEG = 10.0    # the seeds' near-horizontal window, always accepted
_MIN_FACE_POINTS = 12
_MIN_FACE_VIEW_COS = 0.17   # |cos| of the angle between view ray and face normal below this: edge-on
_MOUNTING_SIGMA_DEG = 2.0   # how far an arm's face may be from parallel to the pole's axis (1 sigma)
_MAX_STEREO_SIGMA_DEG = 3.0  # a stereo face plane alone is used when at least this certain
_MAX_MOUNTING_SIGMA_DEG = 10.0  # the pole axis's uncertainty turned into the mounting normal's: above this, no normal
_MAX_STEREO_SIGMA_FUSE_DEG = 1.0  # a stereo face plane less certain than this is not fused
_MAX_MODEL_YAW_SIGMA_DEG = 1.0  # the mounting model's arm yaw must be at least this certain (1 sigma)
_MAX_MODEL_DRIFT_M = 0.01   # the mounting model may move the outermost stereo hole this far along its face normal
_MODEL_SIGMA_M = 0.005     # the mounting model's own error (arm depth, a bolt's seat), 1 sigma
_HOLE_CENTROID_PX = 0.3       # a hole's centroid noise, px, times its diameter in px (0.06 px at 5 px, 0.2 at 1.5)
_MATCH_WINDOW_PX = 9.0       # NCC window side assumed for the face points' error correlation (match_points' default is now 11)


def _undistort_px(uv: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    uv = np.ascontiguousarray(np.asarray(uv, np.float64).reshape(-1, 1, 2))
    return cv2.undistortPoints(uv, K, D, P=K, criteria=_UNDISTORT_CRITERIA).reshape(-1, 2)


def _undistort_norm(uv: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    uv = np.ascontiguousarray(np.asarray(uv, np.float64).reshape(-1, 1, 2))
    return cv2.undistortPoints(uv, K, D, criteria=_UNDISTORT_CRITERIA).reshape(-1, 2)[0]


def epipolar_epsilon(rig: StereoRig, tol_px: float = 2.0) -> float:
    """The algebraic tolerance ``epsilon`` of ``|x'^T F x| < epsilon`` equivalent to ``tol_px`` pixels
    from the epipolar line, for a left point at the image centre (``F`` scaled to ``|F| = 1``)."""
    w, h = rig.image_size
    x = np.array([(w - 1) / 2.0, (h - 1) / 2.0, 1.0])
    l = rig.F @ x
    return float(tol_px * math.hypot(l[0], l[1]))


def epipolar_residuals(left_uv: np.ndarray, right_uv: np.ndarray, rig: StereoRig
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Algebraic residuals ``|x'_j^T F x_i|`` of all pairs and the per-left-point scale.

    Args:
        left_uv: (N, 2) left pixels; right_uv: (M, 2) right pixels (original, distorted images).

    Returns:
        ``(residual (N, M), scale (N,))`` with ``scale_i = |(F x_i)_{1,2}|``: ``residual / scale`` is
        the distance in pixels of ``x'_j`` from the epipolar line of ``x_i`` (undistorted pixels).
    """
    xl = _undistort_px(left_uv, rig.K1, rig.D1)
    xr = _undistort_px(right_uv, rig.K2, rig.D2)
    hl = np.c_[xl, np.ones(len(xl))]
    hr = np.c_[xr, np.ones(len(xr))]
    lines = hl @ rig.F.T                                  # (N, 3): F x_i
    residual = np.abs(lines @ hr.T)                        # (N, M)
    return residual, np.hypot(lines[:, 0], lines[:, 1])


def match_holes(left_holes: np.ndarray, right_holes: np.ndarray, rig: StereoRig,
                depth_range_m: tuple[float, float] = (0.5, 60.0), depth_hint_m: float | None = None,
                tol_px: float = 2.0) -> list[tuple[int, int]]:
    """Pair left and right hole centres: epipolar constraint, depth window, one-to-one, order kept.

    The holes of an arm lie along a nearly horizontal line, i.e. along nearly the same epipolar line,
    so the epipolar test alone is ambiguous; the depth window (from the pole's measured depth) and
    the left-to-right order resolve it.

    Args:
        left_holes: (N, 2), right_holes: (M, 2) pixels.
        rig: the stereo rig.
        depth_range_m: accepted triangulated depth range (z), metres.
        depth_hint_m: expected depth; pairs are preferred by closeness to it.
        tol_px: the epipolar tolerance in pixels (see the module docstring).

    Returns:
        list of ``(i, j)`` index pairs, sorted by ``i``.
    """
    if len(left_holes) == 0 or len(right_holes) == 0:
        return []
    residual, scale = epipolar_residuals(left_holes, right_holes, rig)
    eps = tol_px * scale[:, None]
    cand = []
    for i, j in zip(*np.nonzero(residual < eps)):
        z = triangulate(left_holes[i:i + 1], right_holes[j:j + 1], rig)[0, 2]
        if not (math.isfinite(z) and depth_range_m[0] <= z <= depth_range_m[1]):
            continue
        cost = residual[i, j] / eps[i, 0]
        if depth_hint_m is not None:
            cost += abs(z - depth_hint_m) / depth_hint_m * 10.0
        cand.append((cost, int(i), int(j)))
    pairs: dict[int, int] = {}
    used: set[int] = set()
    for cost, i, j in sorted(cand):
        if i in pairs or j in used:
            continue
        # keep the left-to-right order of the holes consistent between the images
        if any((i2 - i) * (right_holes[j2, 0] - right_holes[j, 0]) < 0 for i2, j2 in pairs.items()):
            continue
        pairs[i] = j
        used.add(j)
    return sorted(pairs.items())


def fit_line_3d(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares (orthogonal) 3D line through (N, 3) points, N >= 2.

    Returns:
        ``(point (3,), direction (3,), rms)``: the centroid, the unit direction oriented to positive x,
        and the RMS orthogonal distance of the points, metres.
    """
    pts = np.asarray(points, np.float64)
    c = pts.mean(0)
    _, _, vt = np.linalg.svd(pts - c, full_matrices=False)
    d = vt[0]
    if d[0] < 0:
        d = -d
    r = (pts - c) - np.outer((pts - c) @ d, d)
    return c, d, float(np.sqrt(np.mean(np.sum(r**2, 1))))


def fit_plane_through_line(points: np.ndarray, line_point: np.ndarray, line_dir: np.ndarray,
                           inlier_tol_m: float, rng_seed: int = 0, iterations: int = 200
                           ) -> tuple[np.ndarray, np.ndarray, float, float] | None:
    """RANSAC + least squares for the plane that contains a given 3D line and fits the points.

    A plane through the line has one free parameter (its rotation about the line): each sample point
    fixes a candidate; the one with most points within ``inlier_tol_m`` wins and is refined by least
    squares over its inliers (the smallest eigenvector of the 2x2 scatter across the line).

    Returns:
        ``(normal (3,), inliers (N,) bool, rms, sigma_rad)`` with the normal oriented towards the left
        camera (``normal . line_point < 0``), the RMS distance of the inliers (metres) and the
        first-order standard deviation of the plane's rotation about the line (radians); ``None`` when
        fewer than 3 points fit.
    """
    pts = np.asarray(points, np.float64)
    a = line_dir / np.linalg.norm(line_dir)
    e1 = np.cross(a, [0.0, 0.0, 1.0])
    if np.linalg.norm(e1) < 1e-6:
        e1 = np.cross(a, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    q = np.stack([(pts - line_point) @ e1, (pts - line_point) @ e2], 1)  # (N, 2) across the line
    good = np.hypot(q[:, 0], q[:, 1]) > 1e-6
    if good.sum() < 3:
        return None
    rng = np.random.default_rng(rng_seed)
    idx = np.flatnonzero(good)
    best, best_n = None, -1
    for k in rng.choice(idx, size=min(iterations, idx.size), replace=False):
        t = q[k] / np.linalg.norm(q[k])               # in-plane direction across the line
        nrm = np.array([-t[1], t[0]])                  # plane normal in (e1, e2) coordinates
        inl = np.abs(q @ nrm) <= inlier_tol_m
        if inl.sum() > best_n:
            best, best_n = inl, int(inl.sum())
    if best is None or best_n < 3:
        return None
    S = q[best].T @ q[best]
    evals, evecs = np.linalg.eigh(S)
    nrm = evecs[:, 0]
    inl = np.abs(q @ nrm) <= inlier_tol_m
    S = q[inl].T @ q[inl]
    evals, evecs = np.linalg.eigh(S)
    nrm = evecs[:, 0]
    normal = nrm[0] * e1 + nrm[1] * e2
    if normal @ line_point > 0:
        normal = -normal
    res = q[inl] @ nrm
    rms = float(np.sqrt(np.mean(res**2)))
    # first-order uncertainty of the plane's rotation about the line (independent point errors)
    lever = q[inl] @ np.array([-nrm[1], nrm[0]])
    sigma = float(np.sqrt(np.sum(res**2) / max(1, inl.sum() - 1)) / max(1e-12, np.sqrt(np.sum(lever**2))))
    return normal / np.linalg.norm(normal), inl, rms, sigma


@dataclass
class CrossarmMeasurement:
    """A cross-arm of INTERFACE.md (fields ``None`` where not measured).

    Attributes:
        left, right: the arm in the left / right image (``right`` ``None`` when not found there).
        holes: one dict per matched hole: ``left`` [u, v], ``right`` [u, v], ``position`` (3,) metres.
        axis: (3,) unit vector along the arm, positive x, or ``None`` (fewer than 2 holes).
        center: (3,) the point of the holes' line in front of the pole's axis (offset 0), or ``None``.
        nuts: (3,) per spec offset (``center + offset * axis``), or ``None`` entries.
        screw_direction: (3,) unit normal of the front face towards the cameras (negative z), or ``None``.
        extra: diagnostics (line and plane RMS, the normal from the mounting assumption, counts).
    """

    left: Arm2D
    right: Arm2D | None
    holes: list[dict] = field(default_factory=list)
    axis: np.ndarray | None = None
    center: np.ndarray | None = None
    nuts: list[np.ndarray | None] = field(default_factory=list)
    screw_direction: np.ndarray | None = None
    extra: dict = field(default_factory=dict)

    def to_json(self, pole_index: int = 0) -> dict:
        """The ``crossarms[]`` entry of INTERFACE.md, plain JSON values."""
        def vec(x):
            return None if x is None else [float(v) for v in np.asarray(x).reshape(-1)]

        return {
            "pole": int(pole_index),
            "left": {"bbox": [int(v) for v in self.left.bbox]},
            "right": None if self.right is None else {"bbox": [int(v) for v in self.right.bbox]},
            "holes": [{"left": vec(h["left"]), "right": vec(h["right"]), "position": vec(h["position"])}
                      for h in self.holes],
            "axis": vec(self.axis),
            "nuts": [{"position": vec(n)} for n in self.nuts],
            "screw_direction": vec(self.screw_direction),
        }


def _robust_hole_line(pts: np.ndarray, pole_axis: np.ndarray | None, tol_m: float) -> np.ndarray:
    """Which triangulated holes to keep for the arm's line: (N,) bool.

    RANSAC over all pairs of holes (there are few): a candidate line must be within
    ``_MAX_ARM_POLE_COS`` of perpendicular to the pole's axis (an arm is bolted across its pole); the
    one with most holes within ``tol_m`` wins (ties: the smaller RMS), refitted once on its inliers.
    """
    n = len(pts)
    if n <= _MIN_HOLES_FOR_LINE:
        return np.ones(n, bool)
    best, best_key = None, None
    for i in range(n):
        for j in range(i + 1, n):
            d = pts[j] - pts[i]
            if np.linalg.norm(d) < 1e-6:
                continue
            d = d / np.linalg.norm(d)
            if pole_axis is not None and abs(float(d @ pole_axis)) > _MAX_ARM_POLE_COS:
                continue
            r = np.linalg.norm((pts - pts[i]) - np.outer((pts - pts[i]) @ d, d), axis=1)
            inl = r <= tol_m
            key = (int(inl.sum()), -float(np.sqrt(np.mean(r[inl] ** 2))))
            if best_key is None or key > best_key:
                best, best_key = inl, key
    if best is None:
        return np.ones(n, bool)
    c, d, _ = fit_line_3d(pts[best])
    r = np.linalg.norm((pts - c) - np.outer((pts - c) @ d, d), axis=1)
    refit = r <= tol_m
    return refit if refit.sum() >= best.sum() else best


def _offset_slope(sg: np.ndarray, ci: np.ndarray, si: np.ndarray) -> tuple[float, float] | None:
    """Slope of the holes' face offsets ``ci`` against their position ``sg`` along the arm, and its standard error.

    Weighted (``1 / si^2``) least squares, refitted twice without the holes whose residual exceeds
    3 x max(their stereo error, 1.4826 x the residuals' MAD) (a mismatched hole). The standard error comes
    from the inliers' residuals (at least 0.2 x the smallest ``si``). ``None`` below 3 holes, or with
    their spread along the arm under 1 mm.
    """
    si = np.maximum(np.asarray(si, np.float64), 1e-4)
    if len(ci) < 3 or float(np.ptp(sg)) < 1e-3:
        return None
    inl = np.ones(len(ci), bool)
    beta = c0 = 0.0
    for _ in range(3):
        if inl.sum() < 3 or float(np.ptp(sg[inl])) < 1e-3:
            return None
        w = 1.0 / si[inl] ** 2
        A = np.stack([np.ones(int(inl.sum())), sg[inl]], 1)
        c0, beta = np.linalg.lstsq(A * np.sqrt(w)[:, None], ci[inl] * np.sqrt(w), rcond=None)[0]
        r = ci - c0 - beta * sg
        mad = 1.4826 * float(np.median(np.abs(r[inl] - np.median(r[inl]))))
        new = np.abs(r) <= 3.0 * np.maximum(si, mad)
        if np.array_equal(new, inl):
            break
        inl = new
    if inl.sum() < 3:
        return None
    x = sg[inl]
    sxx = float(np.sum((x - x.mean()) ** 2))
    if sxx <= 1e-6:
        return None
    res = (ci - c0 - beta * sg)[inl]
    dof = int(inl.sum()) - 2
    s_res = math.sqrt(float(np.sum(res ** 2)) / dof) if dof > 0 else float(np.max(si[inl]))
    s_res = max(s_res, 0.2 * float(np.min(si[inl])))
    return float(beta), s_res / math.sqrt(sxx)


def _closest_point_on_line(p: np.ndarray, d: np.ndarray, q: np.ndarray, e: np.ndarray) -> np.ndarray | None:
    """Point of line (p, d) closest to line (q, e)."""
    b = d @ e
    den = 1.0 - b * b
    if den < 1e-9:
        return None
    w = p - q
    s = (b * (e @ w) - d @ w) / den
    return p + s * d


def _face_points(arm: Arm2D, holes_left: np.ndarray, step_px: float) -> np.ndarray:
    """Left pixels on the front face: along the holes' image line, within 60 % of the face's projected
    half height, away from the holes."""
    p0 = holes_left[0]
    d = holes_left[-1] - holes_left[0]
    d /= np.linalg.norm(d)
    n = np.array([-d[1], d[0]])
    x0, y0, x1, y1 = arm.bbox
    t = (np.array([[x0, y0], [x1, y1], [x0, y1], [x1, y0]], np.float64) - p0) @ d
    along = np.arange(t.min() + 2 * step_px, t.max() - 2 * step_px, step_px)
    # the face's projected half height: from the hole line to the nearest edge line of the arm on
    # either side (the face is seen obliquely), at most half the face's full height
    mid = 0.5 * (holes_left[0] + holes_left[-1])
    half_face = 0.5 * arm.face_height_px
    for seg in arm.lines:
        a, b = seg[:2], seg[2:]
        e = b - a
        if np.linalg.norm(e) < 1e-9:
            continue
        nn = np.array([-e[1], e[0]]) / np.linalg.norm(e)
        dist = abs(float((mid - a) @ nn))
        if dist >= 1.0:
            half_face = min(half_face, dist)
    half = 0.6 * half_face
    across = np.linspace(-half, half, max(2, int(2 * half / step_px) + 1)) if half >= 1 else np.array([0.0])
    pts = (p0[None, None] + along[:, None, None] * d + across[None, :, None] * n).reshape(-1, 2)
    far = np.ones(len(pts), bool)
    for hpt in holes_left:
        far &= np.hypot(*(pts - hpt).T) > 1.5 * arm.expected_hole_px + 2
    inside = (pts[:, 0] >= x0) & (pts[:, 0] < x1) & (pts[:, 1] >= y0) & (pts[:, 1] < y1)
    return pts[far & inside]


def _left_rays(uv: np.ndarray, rig: StereoRig) -> np.ndarray:
    """(N, 3) rays ``[x, y, 1]`` of left pixels (undistorted, normalised), left camera frame."""
    n = cv2.undistortPoints(np.ascontiguousarray(np.asarray(uv, np.float64).reshape(-1, 1, 2)), rig.K1, rig.D1,
                            criteria=_UNDISTORT_CRITERIA).reshape(-1, 2)
    return np.c_[n, np.ones(len(n))]


def _radius_at(seg: PoleSegment2D, point: np.ndarray, rig: StereoRig) -> float | None:
    """The pole's radius at the 3D axis point ``point`` (left frame): the mean distance from it to the
    planes back-projected from the left segment's two silhouette edges (each tangent to the pole; for a
    cone the distance is ``r cos(half-angle)``, 1e-4 relative for these poles). ``None`` without both edges."""
    if seg.left_edge is None or seg.right_edge is None:
        return None
    uv = cv2.projectPoints(point.reshape(1, 3), np.zeros(3), np.zeros(3), rig.K1, rig.D1)[0].reshape(2)
    dists = []
    for edge in (seg.left_edge, seg.right_edge):
        vs = np.array([uv[1] - 20.0, uv[1] + 20.0])
        us = np.array([edge.u_at(v) for v in vs])
        if not np.all(np.isfinite(us)):
            return None
        m = image_line_plane(np.array([us[0], vs[0]]), np.array([us[1], vs[1]]), rig.K1, rig.D1)
        if m is None:
            return None
        dists.append(abs(float(m @ point)))
    return float(np.mean(dists))


def face_model_holes(holes_left: np.ndarray, band_direction: np.ndarray, seg: PoleSegment2D,
                     pole: PoleMeasurement, rig: StereoRig, depth_m: float, direction_sigma_rad: float = 0.0
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float] | None:
    """3D holes from the left image alone, the pole's 3D axis and the mounting (no disparity).

    The arm is bolted across its pole: its axis ``a`` is perpendicular to the pole's axis ``u`` and its
    front face is the plane of normal ``n`` (perpendicular to ``u`` and ``a``) at ``r + depth_m`` from the
    pole's axis, ``r`` the pole's radius at the arm's height. The holes' image line back-projects to a
    plane through the left camera centre with normal ``m`` that contains the arm's axis, so
    ``a = u x m`` and ``n`` is ``m`` projected perpendicular to ``u`` (towards the cameras). Each hole is
    its left ray's intersection with the front face. The depth error of a hole is then that of the pole
    along ``n`` (a few millimetres where a hole's disparity error is decimetres, at 10-15 m), plus the
    radius error.

    Args:
        holes_left: (N, 2) left hole pixels, N >= 1.
        band_direction: (2,) image direction of the arm's band (from its edge lines), pixels.
        seg, pole: the pole's left segment and 3D measurement (``position`` and ``axis`` set).
        rig: the stereo rig (left intrinsics).
        depth_m: the spec's arm depth (the front face's distance from the pole's surface).
        direction_sigma_rad: the angular error of the holes' image line (radians).

    Returns:
        ``(points (N, 3), axis (3,), normal (3,), center (3,), radius)``, or ``None`` when the geometry is
        degenerate or the yaw it gives is uncertain by more than ``_MAX_MODEL_YAW_SIGMA_DEG`` (the
        camera near the arm's height: the plane of the holes' image line then nearly contains the pole's
        axis).
    """
    up = pole.axis / np.linalg.norm(pole.axis)
    mid = holes_left.mean(0)
    d = np.asarray(band_direction, np.float64) / np.linalg.norm(band_direction)
    if len(holes_left) >= 2 and np.ptp(holes_left[:, 0]) > 0:
        # the holes' own direction where they are spread widely; the band's otherwise
        c0 = holes_left - mid
        dh = np.linalg.svd(c0, full_matrices=False)[2][0]
        if float(np.ptp(c0 @ dh)) > 20.0:
            d = dh if dh @ d >= 0 else -dh
    m = image_line_plane(mid - 10.0 * d, mid + 10.0 * d, rig.K1, rig.D1)
    if m is None:
        return None
    n = m - (m @ up) * up
    if abs(m @ up) < 1e-3:
        return None
    # the arm's yaw comes from the tilt of the plane m away from the pole's axis: seen from the arm's
    # own height (m along u) the image line does not tell the yaw at all. A rotation of the image line
    # by its angular error turns m by about as much, and n by that over |m - (m.u) u|
    yaw_sigma = direction_sigma_rad / max(float(np.linalg.norm(n)), 1e-9)
    if yaw_sigma > math.radians(_MAX_MODEL_YAW_SIGMA_DEG):
        return None
    n /= np.linalg.norm(n)
    p0 = pole.position
    if n @ p0 > 0:
        n = -n
    a = np.cross(up, n)
    if a[0] < 0:
        a = -a
    r = 0.5 * float(pole.diameter) if pole.diameter is not None else None
    center = None
    for _ in range(3):
        if r is None:
            return None
        # the arm's centre: on the pole's axis offset by (r + depth) n, and in the plane m . X = 0
        t = -(m @ p0 + (r + depth_m) * (m @ n)) / (m @ up)
        foot = p0 + t * up
        center = foot + (r + depth_m) * n
        r_new = _radius_at(seg, foot, rig)
        if r_new is None or not math.isfinite(r_new):
            break
        r = r_new
    rays = _left_rays(holes_left, rig)
    den = rays @ n
    if np.any(np.abs(den) < 1e-6):
        return None
    lam = (n @ center) / den
    if np.any(lam <= 0):
        return None
    return rays * lam[:, None], a, n, center, r


def measure_crossarm(left_bgr: np.ndarray, right_bgr: np.ndarray | None, rig: StereoRig | None,
                     left_seg: PoleSegment2D, right_seg: PoleSegment2D | None, pole: PoleMeasurement | None,
                     spec: PoleSpec, tol_px: float = 2.0, stereo_face: bool = False
                     ) -> CrossarmMeasurement | None:
    """Find the cross-arm of a pole and measure its holes, axis, nuts and screw direction.

    Args:
        left_bgr, right_bgr: (H, W, 3) images (uint8 or uint16); ``right_bgr`` may be ``None``.
        rig: the stereo rig, or ``None`` (2D only).
        left_seg, right_seg: the pole's segments (``right_seg`` may be ``None``).
        pole: the pole's 3D measurement (its depth sizes the search; its axis places the centre).
        spec: the pole spec (cross-arm sizes and nut offsets).
        tol_px: epipolar tolerance for hole matching, pixels.
        stereo_face: also fit the front face's plane to stereo-matched face points and fuse it with
            the mounting normal (see :func:`_fuse_normals`). Off by default: on the synthetic scenes
            it cost ~100 ms per pair and its normal was 35 degrees off (median) where the mounting
            normal was within 0.4 (docs/geometry.md); the stereo normal is then in
            ``extra["screw_direction_stereo"]``.

    Returns:
        ``None`` when no arm is seen in the left image; else a :class:`CrossarmMeasurement` whose 3D
        fields are ``None`` where they cannot be measured (no right image, fewer than 2 matched holes,
        an edge-on front face, no pole axis for the centre).
    """
    arm_spec = spec.crossarm
    z = None
    if pole is not None and pole.position is not None:
        z = float(pole.position[2])
    f_left = float(rig.K1[0, 0]) if rig is not None else _guess_focal(left_bgr)
    rng_left = rng_right = (-_DEFAULT_ANGLE_DEG, _DEFAULT_ANGLE_DEG)
    if rig is not None and pole is not None:
        rng_left = arm_angle_range(pole, rig.K1, rig.D1, np.eye(3), np.zeros(3), rig.image_size) or rng_left
        rng_right = arm_angle_range(pole, rig.K2, rig.D2, rig.R, rig.T, rig.image_size) or rng_right
    at_left = at_right = None
    if rig is not None and pole is not None and pole.position is not None and pole.axis is not None:
        def at_left(u, v):
            return arm_angle_range_at(pole, rig.K1, rig.D1, np.eye(3), np.zeros(3), rig.image_size, np.array([u, v]))

        def at_right(u, v):
            return arm_angle_range_at(pole, rig.K2, rig.D2, rig.R, rig.T, rig.image_size, np.array([u, v]))
    left = find_arm_2d(left_bgr, left_seg, z, f_left, arm_spec.length_m, arm_spec.height_m,
                       arm_spec.hole_diameter_m, rng_left, angle_range_at=at_left)
    if left is None:
        return None
    if not len(left.holes):
        # a band of horizontal lines without a single bolt hole is a cable, a wire bundle or a
        # building edge far more often than a cross-arm, and an arm without holes gives the robot
        # nothing to work on: not reported (the demo scene's cable was reported as an arm)
        log.info("horizontal band at %s has no bolt hole: not a cross-arm", list(left.bbox))
        return None
    right = None
    if right_bgr is not None and right_seg is not None and rig is not None:
        hint = None
        if z is not None:
            # the left band's point on the pole's axis, at the pole's depth, seen by the right camera;
            # the tolerance covers the arm's extent along the pole's image axis and a 25 % depth error
            ray = np.r_[_undistort_norm(left.axis_point, rig.K1, rig.D1), 1.0]
            pts = np.stack([ray * z * 0.75, ray * z, ray * z * 1.25])
            uv, _ = cv2.projectPoints(pts, cv2.Rodrigues(rig.R)[0], rig.T, rig.K2, rig.D2)
            uv = uv.reshape(-1, 2)
            # the row of the right band where its line crosses the right pole's axis column
            hint = (float(uv[1, 1]), float(np.ptp(uv[:, 1]) + 1.5 * left.face_height_px + 4.0))
        right = find_arm_2d(right_bgr, right_seg, z, float(rig.K2[0, 0]), arm_spec.length_m,
                            arm_spec.height_m, arm_spec.hole_diameter_m, rng_right, hint, angle_range_at=at_right)
    out = CrossarmMeasurement(left=left, right=right, nuts=[None] * len(arm_spec.nut_offsets_m))
    out.extra = {"holes_left": int(len(left.holes)), "holes_right": 0 if right is None else int(len(right.holes))}
    if rig is None:
        return out
    pairs = []
    if right is not None:
        depth_range = (0.5, 60.0) if z is None else (0.6 * z, 1.3 * z + 0.5)
        hint = None if z is None else z - (0.5 * (pole.diameter or 0.0) + arm_spec.depth_m)
        pairs = match_holes(left.holes, right.holes, rig, depth_range, hint, tol_px)
    stereo_xyz: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    if pairs:
        li = [i for i, _ in pairs]
        ri = [j for _, j in pairs]
        xyz_s = triangulate(left.holes[li], right.holes[ri], rig)
        for k, (i, j) in enumerate(pairs):
            if np.all(np.isfinite(xyz_s[k])):
                stereo_xyz[i] = (xyz_s[k], right.holes[j])
    model = None
    if pole is not None and pole.position is not None and pole.axis is not None:
        band_dir = np.array([left.band_line[1], -left.band_line[0]])
        # the image line's angular error: half a pixel at either end of the longest of the holes'
        # spread and the edge lines' extent
        along = np.concatenate([left.lines[:, :2] @ band_dir, left.lines[:, 2:] @ band_dir, left.holes @ band_dir])
        dir_sigma = math.sqrt(0.5) / max(float(np.ptp(along)), 1.0)
        model = face_model_holes(left.holes, band_dir, left_seg, pole, rig, arm_spec.depth_m, dir_sigma)
        if model is None:
            out.extra["mounting_model"] = "not used: degenerate or yaw uncertain (camera near the arm's height)"
    out.extra["holes_matched"] = len(stereo_xyz)
    if not stereo_xyz and model is None:
        return out
    # The holes' 3D points. With the mounting model (the pole's 3D axis known) each hole is its left
    # ray's intersection with the front face's plane n . X = c: the normal from the model, the offset
    # c from the model (sigma: the pole's position along n, doubled for the radius, and the model's
    # own 5 mm) and from the stereo-matched holes (each c_i = n . X_i, sigma its stereo depth error
    # Z^2 0.25 px / (f B) projected on n), fused by inverse variance. One plane offset from all holes
    # averages their disparity noise (at 10-15 m one hole's is decimetres); stereo offsets more than
    # 3 sigma from the model's say the pole's 3D is off: the stereo holes alone are then kept.
    rays = _left_rays(left.holes, rig)
    plane = None
    axis_inconsistent = False
    if model is not None:
        pts_m, _, n_m, center_m, _ = model
        cov = pole.position_cov if pole.position_cov is not None else np.zeros((3, 3))
        c_model = float(n_m @ center_m)
        s_model = math.sqrt(2.0 * max(float(n_m @ cov @ n_m), 0.0) + _MODEL_SIGMA_M ** 2)
        plane = (c_model, s_model)
        if stereo_xyz:
            idx = np.array(sorted(stereo_xyz))
            xs = np.array([stereo_xyz[i][0] for i in idx])
            ru = rays[idx] / np.linalg.norm(rays[idx], axis=1, keepdims=True)
            ci = xs @ n_m
            si = (xs[:, 2] ** 2 * 0.25 / (rig.focal_px * rig.baseline)) / ru[:, 2] * np.abs(ru @ n_m)
            # the model's normal is that of the pole's 3D axis: a wrong axis tilts the plane (and turns the
            # arm's axis with it), and the stereo holes' offsets c_i then drift along the arm. Their slope
            # against the position along the arm, fitted robustly over all matched holes (a median offset
            # would keep only the one or two holes nearest the median of a drifting row), with its
            # standard error from the fit's own residuals (the holes' actual disparity noise, often well
            # under the 0.25 px of the bound), tells: a slope over 3 standard errors that would move the
            # outermost stereo hole by more than _MAX_MODEL_DRIFT_M rejects the model
            tilted = False
            sg = (xs - xs.mean(0)) @ model[1]
            fit = _offset_slope(sg, ci, si)
            if fit is not None:
                beta, se_beta = fit
                out.extra["face_offset_slope"] = beta
                out.extra["face_offset_slope_se"] = se_beta
                tilted = abs(beta) > 3.0 * se_beta and abs(beta) * float(np.max(np.abs(sg))) > _MAX_MODEL_DRIFT_M
                axis_inconsistent = tilted
            med = float(np.median(ci))
            good = np.abs(ci - med) <= 3.0 * np.maximum(si, 1e-4)
            if tilted:
                log.info("stereo holes drift %.3f m per m from the mounting model's face: pole axis off, "
                         "model not used", beta)
                plane = None
            elif not good.any():
                # two holes whose offsets disagree by more than their errors (or no finite error): the stereo
                # offsets say nothing together; the mounting model stays
                log.info("stereo holes disagree on the front face's offset: mounting model kept")
            else:
                wgt = 1.0 / np.maximum(si[good], 1e-4) ** 2
                c_st, s_st = float(np.sum(wgt * ci[good]) / wgt.sum()), float(1.0 / math.sqrt(wgt.sum()))
                out.extra["face_offset_model_m"], out.extra["face_offset_stereo_m"] = c_model, c_st
                if abs(c_st - c_model) <= 3.0 * math.hypot(s_st, s_model):
                    w_m, w_s = 1.0 / s_model**2, 1.0 / s_st**2
                    plane = ((w_m * c_model + w_s * c_st) / (w_m + w_s), 1.0 / math.sqrt(w_m + w_s))
                else:
                    log.info("stereo holes put the front face %.3f m from the mounting model's: model not used",
                             c_st - c_model)
                    plane = None
    model_used = plane is not None
    li, xyz_l, right_uv = [], [], []
    n_model_only = 0
    for i in range(len(left.holes)):
        if plane is not None:
            den = float(rays[i] @ n_m)
            lam = plane[0] / den if abs(den) > 1e-6 else float("nan")
            if not (math.isfinite(lam) and lam > 0):
                continue
            xyz_i = rays[i] * lam
            n_model_only += int(i not in stereo_xyz)
        elif i in stereo_xyz:
            xyz_i = stereo_xyz[i][0]
        else:
            continue                      # neither matched nor placed by the mounting: no 3D
        li.append(i)
        xyz_l.append(xyz_i)
        right_uv.append(stereo_xyz[i][1] if i in stereo_xyz else None)
    out.extra["holes_model_only"] = n_model_only
    xyz = np.array(xyz_l).reshape(-1, 3)
    ok = np.all(np.isfinite(xyz), 1)
    for k in np.flatnonzero(ok):
        out.holes.append({"left": left.holes[li[k]], "right": right_uv[k], "position": xyz[k]})
    if ok.sum() < _MIN_HOLES_FOR_LINE:
        return out
    pts = xyz[ok]
    zc = float(np.median(pts[:, 2]))
    line_tol = max(_HOLE_LINE_TOL_M, 0.75 * zc * zc * 0.25 / (rig.focal_px * rig.baseline))
    keep = _robust_hole_line(pts, None if pole is None else pole.axis, line_tol)
    if keep.sum() < _MIN_HOLES_FOR_LINE:
        return out
    dropped = np.flatnonzero(ok)[~keep]
    out.extra["holes_off_line"] = int((~keep).sum())
    out.holes = [hh for k, hh in zip(np.flatnonzero(ok), out.holes) if k not in set(dropped)]
    pts = pts[keep]
    ok_idx = np.flatnonzero(ok)[keep]
    ok = np.zeros_like(ok)
    ok[ok_idx] = True
    c, d, rms = fit_line_3d(pts)
    out.axis = d
    out.extra["hole_line_rms_m"] = rms
    if pole is not None and pole.position is not None and pole.axis is not None:
        out.center = _closest_point_on_line(c, d, pole.position, pole.axis)
    if out.center is not None:
        # the spec's nut offsets are measured from the centre hole, the one in front of the pole's
        # axis: where a hole lies within the pole's radius of the axis' foot (other holes are farther:
        # they are on the arm beyond the pole) it is the centre, measured, rather than the foot of a
        # pole axis whose lateral error is centimetres
        r_tol = 0.5 * float(pole.diameter) if pole.diameter is not None else 0.0
        along = (pts - out.center) @ d
        k = int(np.argmin(np.abs(along))) if len(along) else -1
        if k >= 0 and abs(float(along[k])) <= r_tol:
            out.center = out.center + float(along[k]) * d
            out.extra["center_from_hole"] = True
        out.nuts = [out.center + o * d for o in arm_spec.nut_offsets_m]
    # the front face's plane through the holes' line, from stereo-matched points on the face
    view = c / np.linalg.norm(c)
    holes_left = left.holes[li][ok]
    stereo_normal, stereo_sigma = None, None
    step = max(2.0, 0.15 * left.face_height_px)
    face_uv = _face_points(left, holes_left, step_px=step)
    if stereo_face and right_bgr is not None and len(face_uv) >= _MIN_FACE_POINTS:
        ruv, score = match_points(left_bgr, right_bgr, face_uv, rig)
        good = np.all(np.isfinite(ruv), 1)
        fxyz = triangulate(face_uv[good], ruv[good], rig) if good.any() else np.zeros((0, 3))
        fxyz = fxyz[np.all(np.isfinite(fxyz), 1)]
        out.extra["face_points"] = int(len(fxyz))
        if len(fxyz) >= _MIN_FACE_POINTS:
            zc = float(c[2])
            sigma_z = zc * zc * 0.25 / (rig.focal_px * rig.baseline)
            plane = fit_plane_through_line(fxyz, c, d, inlier_tol_m=max(0.005, 2.0 * sigma_z))
            if plane is not None:
                normal, inl, prms, sigma = plane
                out.extra["face_plane_rms_m"] = prms
                out.extra["face_inliers"] = int(inl.sum())
                # neighbouring points share most of their correlation window: their errors are
                # correlated, so the fit's sigma is inflated by sqrt(window area / spacing^2)
                sigma *= max(1.0, _MATCH_WINDOW_PX / step)
                if abs(normal @ view) >= _MIN_FACE_VIEW_COS:
                    stereo_normal, stereo_sigma = normal, sigma
                    out.extra["screw_direction_stereo"] = normal
                    out.extra["screw_sigma_stereo_deg"] = math.degrees(sigma)
    n_mount = None
    # The pole's axis from the arm (see pole_axis_from_arm): where the holes are the stereo ones alone (the
    # mounting model refused or not built) and at least 3 of them make the arm's line, that line is a
    # measurement independent of the pole's stereo axis (with the model's face it is not: the model puts the
    # holes on a face made from that axis)
    n_stereo = sum(1 for hh in out.holes if hh.get("right") is not None)
    alt = None
    if pole is not None and pole.axis is not None and (axis_inconsistent or (not model_used and n_stereo >= 3)):
        # the arm line's angular error: each hole's depth error, the larger of the line's rms and what a
        # hole's centroid noise gives (a 3-hole line at 12 m can fit within millimetres by chance): a
        # centroid to _HOLE_CENTROID_PX / (hole diameter in pixels) px in each image, so Z^2 sqrt(2) that
        # / (f B) in depth; over the holes' spread
        span = float(np.ptp((pts - c) @ d))
        zc_arm = float(c[2])
        hole_px = max(rig.focal_px * arm_spec.hole_diameter_m / max(zc_arm, 1e-3), 1.0)
        sz = zc_arm ** 2 * math.sqrt(2.0) * (_HOLE_CENTROID_PX / hole_px) / (rig.focal_px * rig.baseline)
        d_sigma = max(rms, sz, 0.001) * math.sqrt(12.0 / max(len(pts), 2)) / max(span, 1e-3)
        alt = pole_axis_from_arm(left_seg, d, rig, d_sigma, c)
        if alt is not None and (alt[3] > _MAX_MOUNTING_SIGMA_DEG or abs(alt[2] @ view) < _MIN_FACE_VIEW_COS):
            out.extra["pole_axis_from_arm_rejected"] = f"sigma {alt[3]:.1f} deg or edge-on"
            alt = None
    sigma = None
    if axis_inconsistent:
        # the holes show the face tilted against the pole's measured axis: the mounting normal, made
        # from that axis, would be off by as much; from the arm, or none rather than a wrong one
        if alt is None:
            out.extra["screw_direction_reason"] = "pole axis inconsistent with the holes"
    elif pole is not None and pole.axis is not None:
        # the mounting: the front face contains the arm's axis and is parallel to the pole's axis
        n_mount = np.cross(d, pole.axis)
        if np.linalg.norm(n_mount) > 1e-6 and abs(n_mount @ view) / np.linalg.norm(n_mount) >= _MIN_FACE_VIEW_COS:
            n_mount /= np.linalg.norm(n_mount)
            if n_mount @ c > 0:
                n_mount = -n_mount
            out.extra["screw_direction_mounting"] = n_mount
            sigma = mounting_sigma_deg(d, pole.axis, pole.axis_cov)
            if sigma is not None:
                out.extra["screw_sigma_mounting_deg"] = sigma
                if sigma > _MAX_MOUNTING_SIGMA_DEG and alt is None:
                    # the pole's 3D axis is too uncertain (nearly parallel back-projected planes at a
                    # distance, ragged mask edges) for the normal made from it to be of use
                    out.extra["screw_direction_reason"] = (
                        f"pole axis too uncertain (mounting normal sigma {sigma:.1f} deg)")
                    n_mount = None
        else:
            n_mount = None
    if alt is not None and (axis_inconsistent or n_mount is None or sigma is None or alt[3] < sigma):
        # the more certain of the two normals (the stereo pole axis' or the arm's); the arm's also
        # replaces the pole's reported axis (Detector)
        u_arm, u_cov, n_arm, n_sigma = alt
        out.extra["pole_axis_from_arm"] = u_arm
        out.extra["pole_axis_from_arm_reason"] = (
            "the stereo axis is inconsistent with the holes" if axis_inconsistent else
            "no usable stereo axis" if n_mount is None or sigma is None else
            f"more certain: {n_sigma:.1f} against {sigma:.1f} deg")
        out.extra["pole_axis_from_arm_cov"] = u_cov
        out.extra["screw_sigma_mounting_deg"] = n_sigma
        out.extra.pop("screw_direction_reason", None)
        n_mount = n_arm
        out.extra["screw_direction_mounting"] = n_mount
    out.screw_direction = _fuse_normals(stereo_normal, stereo_sigma, n_mount, d,
                                        out.extra.get("screw_sigma_mounting_deg"))
    return out


def pole_axis_from_arm(seg: PoleSegment2D, arm_axis: np.ndarray, rig: StereoRig, arm_sigma_rad: float,
                       arm_point: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float] | None:
    """The pole's 3D axis from its left image axis and its cross-arm's 3D axis, and the face normal.

    The pole's axis ``u`` lies in the plane through the left camera centre and the pole's image axis
    (normal ``m``) and is perpendicular to the arm's axis ``d`` (the arm is bolted across the pole), so
    ``u = m x d`` (normalised, pointing up) and the front face's normal is ``d x u`` (towards the
    cameras). Where the two stereo views' planes are nearly parallel (a pole seen from above or below
    at a distance) their intersection's depth tilt is uncertain by degrees, the arm's axis (measured
    along the holes' row, whose disparity changes along it) is not.

    Errors, propagated numerically: the image axis' angle (half a pixel at either end of the
    segment's length) and ``arm_sigma_rad`` about each of the two directions perpendicular to ``d``.

    Returns:
        ``(u (3,), cov_u (3, 3), normal (3,), normal_sigma_deg)`` (the sigma of the normal's rotation about
        ``d``), or ``None`` when ``m`` and ``d`` are within 0.6 degrees of parallel (the returned sigma says how
        well conditioned it is otherwise).
    """
    d0 = np.asarray(arm_axis, np.float64) / np.linalg.norm(arm_axis)
    x0, y0, x1, y1 = seg.bbox
    length = max(float(np.hypot(x1 - x0, y1 - y0)), 1.0)
    theta_sigma = math.sqrt(0.5) / length

    def solve(theta: float, d: np.ndarray):
        c, s_ = math.cos(theta), math.sin(theta)
        a = seg.axis_direction
        a2 = np.array([c * a[0] - s_ * a[1], s_ * a[0] + c * a[1]])
        m = image_line_plane(seg.axis_point, seg.axis_point + 50.0 * a2, rig.K1, rig.D1)
        if m is None:
            return None
        u = np.cross(m, d)
        nu = float(np.linalg.norm(u))
        if nu < 0.01:
            return None
        u /= nu
        if u[1] > 0:
            u = -u
        n = np.cross(d, u)
        n /= np.linalg.norm(n)
        if n @ arm_point > 0:
            n = -n
        return u, n

    base = solve(0.0, d0)
    if base is None:
        return None
    u0, n0 = base
    # two directions perpendicular to the arm's axis, to turn it by its error
    e1 = np.cross(d0, n0)
    e2 = n0
    eps = 1e-5
    cov = np.zeros((3, 3))
    var_n = 0.0
    for theta, dd, sig in ((eps, d0, theta_sigma), (0.0, d0 + eps * e1, arm_sigma_rad), (0.0, d0 + eps * e2, arm_sigma_rad)):
        r = solve(theta, dd / np.linalg.norm(dd))
        if r is None:
            return None
        ju = (r[0] - u0) / eps
        cov += sig ** 2 * np.outer(ju, ju)
        dn = math.atan2(float(np.cross(n0, r[1]) @ d0), float(n0 @ r[1])) / eps
        var_n += (sig * dn) ** 2
    return u0, cov, n0, math.degrees(math.sqrt(var_n))


def mounting_sigma_deg(arm_axis: np.ndarray, pole_axis: np.ndarray, pole_axis_cov: np.ndarray | None
                       ) -> float | None:
    """Standard deviation (degrees) of the mounting normal's rotation about the arm's axis.

    The mounting normal is ``arm_axis x pole_axis`` normalised; its rotation about ``arm_axis`` is what
    a pole-axis error moves (the screw direction's error), to first order ``g . delta_axis`` with ``g``
    the numerical gradient, so its variance is ``g^T Sigma_axis g``. ``None`` without a covariance.
    """
    if pole_axis_cov is None:
        return None
    d = np.asarray(arm_axis, np.float64)
    a = np.asarray(pole_axis, np.float64)
    n0 = np.cross(d, a)
    if np.linalg.norm(n0) < 1e-9:
        return None
    n0 /= np.linalg.norm(n0)
    eps = 1e-6
    g = np.zeros(3)
    for j in range(3):
        a2 = a.copy()
        a2[j] += eps
        n2 = np.cross(d, a2 / np.linalg.norm(a2))
        n2 /= np.linalg.norm(n2)
        g[j] = math.atan2(float(np.cross(n0, n2) @ d), float(n0 @ n2)) / eps
    var = float(g @ np.asarray(pole_axis_cov, np.float64) @ g)
    return math.degrees(math.sqrt(max(var, 0.0)))


def _fuse_normals(stereo: np.ndarray | None, stereo_sigma: float | None, mounting: np.ndarray | None,
                  axis: np.ndarray, mounting_axis_sigma_deg: float | None = None) -> np.ndarray | None:
    """Inverse-variance mean of the face's rotation about the arm axis: stereo plane and mounting.

    Both normals are perpendicular to ``axis``; the stereo plane's rotation has the standard deviation
    ``stereo_sigma`` (radians, from the fit), the mounting assumption ``_MOUNTING_SIGMA_DEG`` combined
    with ``mounting_axis_sigma_deg`` (the pole axis' uncertainty, :func:`mounting_sigma_deg`). With one
    of them only, that one (the stereo one only when its sigma is below ``_MAX_STEREO_SIGMA_DEG``).
    A stereo plane less certain than ``_MAX_STEREO_SIGMA_FUSE_DEG`` does not move the mounting normal:
    on the synthetic scenes its error was 20 degrees and more where its fitted sigma said 2
    (docs/geometry.md), i.e. its sigma is not trustworthy at that level.
    """
    if stereo is None and mounting is None:
        return None
    if mounting is None:
        return stereo if math.degrees(stereo_sigma) <= _MAX_STEREO_SIGMA_DEG else None
    if stereo is None or math.degrees(stereo_sigma) > _MAX_STEREO_SIGMA_FUSE_DEG:
        return mounting
    delta = math.atan2(float(np.cross(mounting, stereo) @ axis), float(mounting @ stereo))
    # the mounting assumption's own spread plus what the pole axis' uncertainty adds to its normal
    sp2 = math.radians(_MOUNTING_SIGMA_DEG) ** 2 + math.radians(mounting_axis_sigma_deg or 0.0) ** 2
    if abs(delta) > 3.0 * math.sqrt(sp2 + stereo_sigma**2):
        log.debug("stereo face plane %.1f deg from the mounting normal: not used", math.degrees(delta))
        return mounting
    w = sp2 / (sp2 + stereo_sigma**2)
    rot = cv2.Rodrigues(axis * (w * delta))[0]
    n = rot @ mounting
    return n / np.linalg.norm(n)
    return out


def arm_angle_range_at(pole: PoleMeasurement, K: np.ndarray, D: np.ndarray, R: np.ndarray, T: np.ndarray,
                       image_size: tuple[int, int], uv: np.ndarray, max_yaw_deg: float = 40.0,
                       margin_deg: float = 5.0) -> tuple[float, float] | None:
    """Image angles an arm bolted to the pole where the camera sees the pole's axis at pixel ``uv``.

    The camera's ray through ``uv`` meets (comes closest to) the pole's 3D axis at one height; the
    arm there is perpendicular to the axis, turned by at most ``max_yaw_deg`` from facing the left
    camera: the range of its image angles (see :func:`arm_angle_range`, which takes all heights),
    widened by ``margin_deg``. ``None`` when the ray is parallel to the axis or without a 3D pole.
    """
    if pole is None or pole.position is None or pole.axis is None:
        return None
    R = np.asarray(R, np.float64)
    T = np.asarray(T, np.float64).reshape(3)
    x = cv2.undistortPoints(np.asarray(uv, np.float64).reshape(1, 1, 2), K, D,
                            criteria=_UNDISTORT_CRITERIA).reshape(2)
    origin = -R.T @ T                                   # the camera's centre in the left frame
    ray = R.T @ np.r_[x, 1.0]
    ray /= np.linalg.norm(ray)
    up = pole.axis / np.linalg.norm(pole.axis)
    p = _closest_point_on_line(pole.position, up, origin, ray)
    if p is None:
        return None
    return arm_angle_range(pole, K, D, R, T, image_size, max_yaw_deg, margin_deg,
                           heights=np.array([float((p - pole.position) @ up)]), widen_to_default=False)


def arm_angle_range(pole: PoleMeasurement, K: np.ndarray, D: np.ndarray, R: np.ndarray, T: np.ndarray,
                    image_size: tuple[int, int], max_yaw_deg: float = 40.0, margin_deg: float = 5.0,
                    heights: np.ndarray | None = None, widen_to_default: bool = True
                    ) -> tuple[float, float] | None:
    """Image angles an arm bolted to this pole can have in one camera, degrees in (-90, 90].

    The arm is perpendicular to the pole's 3D axis, at some height of the pole, turned by at most
    ``max_yaw_deg`` from facing the left camera. Its image direction at each candidate height (axis
    points from 1 m below to 6 m above the measured position that project into the image) and yaw is
    the projection of a 1 m segment; the range over all of them, widened by ``margin_deg``, is returned
    (``None`` without a 3D pole). ``R``, ``T`` map the left camera frame into the camera's frame.
    """
    if pole is None or pole.position is None or pole.axis is None:
        return None
    up = pole.axis / np.linalg.norm(pole.axis)
    w, h = image_size
    rvec = cv2.Rodrigues(np.asarray(R, np.float64))[0]
    tvec = np.asarray(T, np.float64).reshape(3, 1)
    if heights is None:
        heights = np.arange(-1.0, 6.01, 0.5)
    yaws = np.radians(np.linspace(-max_yaw_deg, max_yaw_deg, 9))
    p = pole.position[None, :] + heights[:, None] * up[None, :]            # (S, 3) axis points
    to_cam = -p - ((-p) @ up)[:, None] * up[None, :]
    norm = np.linalg.norm(to_cam, axis=1)
    good = norm > 1e-6
    p, to_cam = p[good], to_cam[good] / norm[good, None]
    a0 = np.cross(up[None, :], to_cam)                                      # (S, 3)
    a = (np.cos(yaws)[None, :, None] * a0[:, None, :]
         + np.sin(yaws)[None, :, None] * to_cam[:, None, :]).reshape(-1, 3)  # (S * Y, 3)
    centre = np.repeat(p, len(yaws), axis=0)
    seg = np.stack([centre - 0.25 * a, centre + 0.25 * a], 1)               # (S * Y, 2, 3)
    cam_z = (seg.reshape(-1, 3) @ np.asarray(R).T + tvec.reshape(3))[:, 2].reshape(-1, 2)
    in_front = np.all(cam_z > 0.1, axis=1)
    if not in_front.any():
        return None
    seg = seg[in_front]
    uv, _ = cv2.projectPoints(seg.reshape(-1, 3), rvec, tvec, K, D)
    uv = uv.reshape(-1, 2, 2)
    inside = np.all((uv[..., 0] > -w) & (uv[..., 0] < 2 * w) & (uv[..., 1] > -h) & (uv[..., 1] < 2 * h), axis=1)
    d = uv[inside, 1] - uv[inside, 0]
    angles = list((np.degrees(np.arctan2(d[:, 1], d[:, 0])) + 90.0) % 180.0 - 90.0)
    if not angles:
        return None
    angles = np.array(angles)
    # the range around the horizontal: angles near +-90 would wrap; arms are never seen vertical here
    lo, hi = float(angles.min()) - margin_deg, float(angles.max()) + margin_deg
    if widen_to_default:
        lo = min(lo, -_DEFAULT_ANGLE_DEG)
        hi = max(hi, _DEFAULT_ANGLE_DEG)
    return max(lo, -60.0), min(hi, 60.0)


def _guess_focal(image: np.ndarray) -> float:
    """Without a calibration: a 60-degree horizontal field of view."""
    w = image.shape[1]
    return w / (2 * math.tan(math.radians(30)))
