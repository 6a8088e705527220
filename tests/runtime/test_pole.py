"""The pole's 2D description and 3D measurement against analytic two-view scenes with exact truth."""
from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

import twoview_scene as tv
from polenet.runtime.pole import (
    describe_segment,
    inclination_deg,
    measure_pole,
    pair_segments,
    refine_edges,
    snap_edges,
)
from polenet.spec import PoleSpec


@pytest.fixture(scope="module")
def rig():
    return tv.make_rig()


def _truth_at_centroid(rig, pole: tv.Pole, centroid: np.ndarray) -> tuple[np.ndarray, float]:
    """The axis point nearest the left centroid's ray and the true diameter there."""
    c = cv2.undistortPoints(centroid.reshape(1, 1, 2).astype(np.float64), rig.K1, rig.D1).reshape(2)
    ray = np.r_[c, 1.0] / np.linalg.norm(np.r_[c, 1.0])
    a, x0 = pole.axis, pole.base
    b = a @ ray
    s = (b * (ray @ x0) - a @ x0) / (1 - b * b)
    p = x0 + s * a
    return p, 2 * pole.radius_at(p)


# Three poles at 2.5, 3.5 and 5 m: one exactly vertical (pixel-quantised edges), two leaning.
SCENES = [
    dict(distance=2.5, lateral=0.10, lean_deg=(0.0, 0.0)),
    dict(distance=3.5, lateral=-0.25, lean_deg=(4.0, -3.0)),
    dict(distance=5.0, lateral=0.30, lean_deg=(-6.0, 5.0)),
]


@pytest.fixture(scope="module", params=range(len(SCENES)), ids=[f"{s['distance']}m" for s in SCENES])
def scene(request, rig):
    kw = SCENES[request.param]
    pole = tv.standard_pole(r_bottom=0.15, r_top=0.105, top_y=-3.0, **kw)
    r = tv.render(rig, pole, None, ss=2, seed=request.param)
    return r


# ------------------------------------------------------------------------------------------- 2D
def test_describe_segment_band():
    """bbox, centroid, edges and the angle convention on a drawn parallelogram leaning right at the top."""
    mask = np.zeros((300, 400), np.uint8)
    # left edge from (100, 290) to (140, 10): the top leans right
    poly = np.array([[100, 290], [140, 10], [170, 10], [130, 290]], np.int32)
    cv2.fillPoly(mask, [poly], 1)
    seg = describe_segment(mask)
    vs, us = np.nonzero(mask)
    assert seg.bbox == (us.min(), vs.min(), us.max() + 1, vs.max() + 1)
    np.testing.assert_allclose(seg.centroid, [us.mean(), vs.mean()])
    expected = math.degrees(math.atan2(-280, 40)) % 180  # direction pointing up: (+40, -280)
    assert expected > 90
    assert abs(seg.axis_angle_deg - expected) < 0.3
    assert seg.axis_direction[1] < 0 and seg.axis_direction[0] > 0
    assert abs(seg.width_px() - 31) < 0.01  # fillPoly fills both end columns: 31 px rows (100..130)
    assert not seg.touches_border and seg.has_edges
    assert 0 <= seg.axis_angle_deg < 180


def test_describe_segment_vertical_and_leaning_left():
    mask = np.zeros((200, 200), bool)
    mask[20:180, 90:110] = True
    seg = describe_segment(mask)
    assert abs(seg.axis_angle_deg - 90.0) < 1e-6
    assert abs(seg.left_edge.u_at(100) - 89.5) < 1e-9 and abs(seg.right_edge.u_at(100) - 109.5) < 1e-9
    lean_left = np.zeros((300, 400), np.uint8)
    cv2.fillPoly(lean_left, [np.array([[140, 290], [100, 10], [130, 10], [170, 290]], np.int32)], 1)
    assert describe_segment(lean_left).axis_angle_deg < 90


def test_describe_segment_bridges_holes_inside_the_silhouette():
    """A shadowed strip left out of the lower half (the demo pole) must not move the left edge; an arm
    stuck to one side (no gap) and a separate blob beyond a wide gap do not move the edges either."""
    mask = np.zeros((300, 300), bool)
    mask[10:290, 100:160] = True
    mask[150:290, 112:125] = False           # a 13-px hole in 140 rows, inside the 60-px silhouette
    mask[60:70, 160:260] = True              # a cross-arm stub on the right, rows 60-69
    mask[200:280, 200:230] = True            # a separate blob, 40 px away
    seg = describe_segment(mask)
    assert abs(seg.left_edge.u_at(200) - 99.5) < 0.5 and abs(seg.right_edge.u_at(200) - 159.5) < 0.5
    assert seg.left_edge.rms_px < 0.5


def test_describe_segment_rejects_bad_masks():
    with pytest.raises(ValueError, match="empty"):
        describe_segment(np.zeros((10, 10), bool))
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        describe_segment(np.ones((4, 4, 3), bool))


def test_segment_cut_by_border_has_no_edge_and_no_3d(rig):
    """A pole running off the left image border: the cut side is not an edge; 3D fields are None."""
    w, h = rig.image_size
    mask = np.zeros((h, w), bool)
    mask[:, 0:25] = True
    seg = describe_segment(mask)
    assert seg.touches_border and seg.left_edge is None and seg.right_edge is not None
    other = np.zeros((h, w), bool)
    other[:, 40:80] = True
    m = measure_pole(seg, describe_segment(other), None, None, rig)
    assert m.position is None and m.diameter is None and m.axis is None and m.position_cov is None
    assert "cut" in m.reason
    doc = m.to_json()
    assert doc["position"] is None and doc["diameter"] is None and doc["inclination_deg"] is None


# ------------------------------------------------------------------------------------------- 3D
def test_pole_measurement_against_truth(scene, rig):
    """position, axis, inclination, diameter and covariance of the default (planes) method vs truth."""
    left, right = describe_segment(scene.left_pole), describe_segment(scene.right_pole)
    m = measure_pole(left, right, scene.left_bgr, scene.right_bgr, rig, PoleSpec())
    p_true, d_true = _truth_at_centroid(rig, scene.pole, left.centroid)
    bound = p_true[2] ** 2 * 0.25 / (rig.focal_px * rig.baseline)
    err = m.position - p_true
    assert np.linalg.norm(err) < bound, (err, bound)               # well inside the stereo bound
    assert abs(m.diameter - d_true) < 0.01                          # 1 cm
    ang = math.degrees(math.acos(min(1.0, float(m.axis @ scene.pole.axis))))
    # the default fuses the silhouettes' tilt with the surface texture's (0.5-1 degree of matching noise
    # here); the silhouettes alone, on these exact masks, are within 0.5 degrees
    assert ang < 1.0                                                # same sign: both point up
    assert m.axis[1] < 0 and abs(np.linalg.norm(m.axis) - 1) < 1e-9
    assert abs(m.inclination_deg - inclination_deg(scene.pole.axis)) < 1.0
    assert m.extra["axis_tilt"] in ("fused", "texture")
    alone = measure_pole(left, right, scene.left_bgr, scene.right_bgr, rig, PoleSpec(), texture=False)
    assert math.degrees(math.acos(min(1.0, float(alone.axis @ scene.pole.axis)))) < 0.5
    assert "axis_tilt" not in alone.extra
    cov = m.position_cov
    np.testing.assert_allclose(cov, cov.T, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(cov) > -1e-15)
    # depth standard deviation of the same order as the stereo bound (the model: sigma_px per line end)
    assert 0.3 * bound < math.sqrt(cov[2, 2]) < 3 * bound
    assert m.diameter_ok is True
    assert json.loads(json.dumps(m.to_json()))["diameter"] == pytest.approx(m.diameter)


def test_refined_edges_are_not_worse_than_the_mask(scene, rig):
    left, right = describe_segment(scene.left_pole), describe_segment(scene.right_pole)
    p_true, d_true = _truth_at_centroid(rig, scene.pole, left.centroid)
    raw = measure_pole(left, right, scene.left_bgr, scene.right_bgr, rig, refine=False)
    fine = measure_pole(left, right, scene.left_bgr, scene.right_bgr, rig, refine=True)
    bound = p_true[2] ** 2 * 0.25 / (rig.focal_px * rig.baseline)
    assert np.linalg.norm(fine.position - p_true) <= np.linalg.norm(raw.position - p_true) + 0.1 * bound
    r = refine_edges(left, scene.left_bgr)
    assert r.left_edge is not None and r.right_edge is not None and r.bbox == left.bbox


def test_seeds_method_runs_and_is_reported(scene, rig):
    """The seeds' pipeline (centroids, NCC-matched edge points) gives a real, less accurate answer."""
    left, right = describe_segment(scene.left_pole), describe_segment(scene.right_pole)
    p_true, d_true = _truth_at_centroid(rig, scene.pole, left.centroid)
    m = measure_pole(left, right, scene.left_bgr, scene.right_bgr, rig, method="seeds")
    assert m.method == "seeds"
    # centroids of differently cut silhouettes are not corresponding points: the seeds' position is
    # biased (34 cm at 5 m on the leaning pole here, docs/geometry.md); it must still be the right pole
    assert m.position is not None and abs(m.position[2] - p_true[2]) < 0.1 * p_true[2]
    if m.diameter is not None:  # the NCC matcher may refuse a silhouette edge
        assert abs(m.diameter - d_true) < 0.08


def test_no_right_segment_or_no_rig_gives_nulls(scene, rig):
    left = describe_segment(scene.left_pole)
    for m in (measure_pole(left, None, scene.left_bgr, None, rig),
              measure_pole(left, describe_segment(scene.right_pole), scene.left_bgr, scene.right_bgr, None)):
        doc = m.to_json()
        assert all(doc[k] is None for k in ("position", "position_cov", "axis", "inclination_deg", "diameter"))
        assert doc["left"]["bbox"] == list(left.bbox) and m.reason


def test_diameter_gate(scene, rig):
    left, right = describe_segment(scene.left_pole), describe_segment(scene.right_pole)
    narrow = PoleSpec(name="thin", diameter_min_m=0.05, diameter_max_m=0.12)
    m = measure_pole(left, right, scene.left_bgr, scene.right_bgr, rig, narrow)
    assert m.diameter is not None and m.diameter_ok is False


def test_diameter_gate_margin_is_the_measurements_sigma(scene, rig, monkeypatch):
    """The gate widens the spec's range by _GATE_SIGMAS standard deviations of the measured diameter: a
    range ending half a margin under the measurement passes, one ending two margins under it does not;
    with no margin (the default) the bare range decides."""
    from polenet.runtime import pole as P

    left, right = describe_segment(scene.left_pole), describe_segment(scene.right_pole)
    m0 = measure_pole(left, right, scene.left_bgr, scene.right_bgr, rig, PoleSpec())
    under = PoleSpec(name="1 mm under", diameter_min_m=0.05, diameter_max_m=m0.diameter - 0.001)
    monkeypatch.setattr(P, "_GATE_SIGMAS", 0.0)
    assert measure_pole(left, right, scene.left_bgr, scene.right_bgr, rig, under).diameter_ok is False
    monkeypatch.setattr(P, "_GATE_SIGMAS", 3.0)

    m = measure_pole(left, right, scene.left_bgr, scene.right_bgr, rig, PoleSpec())
    sd = m.extra["diameter_sigma_m"]
    z = float(m.position[2])
    # the closed form: sqrt(2) sigma_px (Z / f) sqrt(1 + (d / B)^2), millimetres at these ranges
    assert sd == pytest.approx(P.diameter_sigma(m.diameter, z, rig, 0.25), rel=0.2)
    assert 1e-4 < sd < 0.02
    margin = P._GATE_SIGMAS * sd
    inside = PoleSpec(name="just under", diameter_min_m=0.05, diameter_max_m=m.diameter - 0.5 * margin)
    beyond = PoleSpec(name="well under", diameter_min_m=0.05, diameter_max_m=m.diameter - 2.0 * margin)
    assert measure_pole(left, right, scene.left_bgr, scene.right_bgr, rig, inside).diameter_ok is True
    assert measure_pole(left, right, scene.left_bgr, scene.right_bgr, rig, beyond).diameter_ok is False
    low = PoleSpec(name="just over", diameter_min_m=m.diameter + 0.5 * margin, diameter_max_m=1.0)
    assert measure_pole(left, right, scene.left_bgr, scene.right_bgr, rig, low).diameter_ok is True


# -------------------------------------------------------------------------------------- pairing
def test_pair_segments_picks_the_same_pole(scene, rig):
    left, right = describe_segment(scene.left_pole), describe_segment(scene.right_pole)
    h, w = scene.left_pole.shape
    # a distractor in the right image: a pole-like band at the left centroid's row with the wrong
    # disparity sign (to the right of where the left pole is)
    fake = np.zeros((h, w), bool)
    u = int(left.centroid[0]) + 40
    fake[:, u:u + int(left.width_px())] = True
    fake_seg = describe_segment(fake)
    assert pair_segments([left], [fake_seg, right], rig) == [1]
    assert pair_segments([left], [right, fake_seg], rig) == [0]
    assert pair_segments([left], [fake_seg], rig) == [None]
    assert pair_segments([], [right], rig) == [] and pair_segments([left], [], rig) == [None]


def _half_mask(mask: np.ndarray, keep: str) -> np.ndarray:
    """The mask with one half of every row cut off at its middle (a network that missed a shadowed half)."""
    out = mask.copy()
    for v in range(mask.shape[0]):
        c = np.flatnonzero(mask[v])
        if c.size:
            mid = (c[0] + c[-1]) // 2
            if keep == "left":
                out[v, mid:] = False
            else:
                out[v, :mid] = False
    return out


@pytest.mark.parametrize("keep", ["left", "right"])
def test_half_mask_edges_snap_to_the_outline(scene, rig, keep):
    """A mask that ends inside the pole: the edge moves to the outline's colour step, the 3D is right."""
    left = describe_segment(_half_mask(scene.left_pole, keep))
    right = describe_segment(_half_mask(scene.right_pole, keep))
    p_true, d_true = _truth_at_centroid(rig, scene.pole, describe_segment(scene.left_pole).centroid)
    bound = p_true[2] ** 2 * 0.25 / (rig.focal_px * rig.baseline)
    plain = measure_pole(left, right, scene.left_bgr, scene.right_bgr, rig, refine=False)
    assert abs(plain.diameter - d_true) > 0.05  # the half mask alone measures half a pole
    m = measure_pole(left, right, scene.left_bgr, scene.right_bgr, rig, PoleSpec())
    assert m.extra["edges_snapped"] == ([False, True] if keep == "left" else [True, False])
    assert abs(m.diameter - d_true) < 0.01
    # the axis is the same line (the position's height along it follows the half mask's centroid)
    d = m.position - scene.pole.base
    off_axis = d - (d @ scene.pole.axis) * scene.pole.axis
    assert np.linalg.norm(off_axis) < 3 * bound
    assert m.left.bbox == left.bbox  # the 2D report stays the mask's


def test_full_mask_edges_do_not_snap(scene):
    """On a mask that reaches the outline, no edge moves (the outline is the strongest step)."""
    assert snap_edges(describe_segment(scene.left_pole), scene.left_bgr) is None
    assert snap_edges(describe_segment(scene.right_pole), scene.right_bgr) is None


def test_edge_moved_in_one_view_only_is_not_used(scene, rig):
    """The same edge must move in both views (a background edge beside the pole moves in one only)."""
    left = describe_segment(_half_mask(scene.left_pole, "left"))
    right = describe_segment(scene.right_pole)
    assert snap_edges(left, scene.left_bgr) is not None
    m = measure_pole(left, right, scene.left_bgr, scene.right_bgr, rig, PoleSpec())
    assert "edges_snapped" not in m.extra


def test_gate_failure_is_retried_with_edges_snapped_on_different_sides(scene, rig, monkeypatch):
    """Masks 6 px short of the outline on different sides in the two views (the left view's right edge,
    the right view's left edge; close-val-8300 scene 30 in the validation sets): the measurement fails a
    spec of the true diameter +- 2 cm, and is retried with the snapped silhouettes, which pass it and
    agree on the radius."""
    from polenet.runtime import pole as P

    def cut(mask, side, n):  # the mask short of the outline by n px on one side
        out = mask.astype(bool).copy()
        for v in range(out.shape[0]):
            c = np.flatnonzero(out[v])
            if c.size > 2 * n:
                out[v, c[-n:] if side == "right" else c[:n]] = False
        return out

    left = describe_segment(cut(scene.left_pole, "right", 6))
    right = describe_segment(cut(scene.right_pole, "left", 6))
    _, d_true = _truth_at_centroid(rig, scene.pole, describe_segment(scene.left_pole).centroid)
    spec = PoleSpec(name="this pole", diameter_min_m=d_true - 0.02, diameter_max_m=d_true + 0.02)
    monkeypatch.setattr(P, "_TILTED_SNAP", False)  # (the later retry, tested below, would find it too)
    monkeypatch.setattr(P, "_MIXED_SNAP", False)
    off = measure_pole(left, right, scene.left_bgr, scene.right_bgr, rig, spec)
    assert off.diameter_ok is False
    monkeypatch.setattr(P, "_MIXED_SNAP", True)
    m = measure_pole(left, right, scene.left_bgr, scene.right_bgr, rig, spec)
    assert m.diameter_ok is True and m.extra["edges_snapped"] == "mixed"
    assert abs(m.diameter - d_true) < 0.01
    assert m.left.bbox == left.bbox and m.right.bbox == right.bbox  # the 2D report stays the masks'


def test_gate_failure_is_retried_with_a_tilted_outline(scene, rig, monkeypatch):
    """Masks short of the right outline by 2 px at the top row to 24 px at the bottom, in both views
    (synth-val scene 24: a pole in shadow against the sky): the fixed-offset snap smears that outline,
    the measurement fails a spec of the true diameter +- 2 cm; the tilted search finds it."""
    from polenet.runtime import pole as P

    def cut(mask, lo, hi):
        out = mask.astype(bool).copy()
        rows = np.flatnonzero(out.any(1))
        for v in rows:
            n = int(round(lo + (hi - lo) * (v - rows[0]) / max(rows[-1] - rows[0], 1)))
            c = np.flatnonzero(out[v])
            if n and c.size > 2 * n:
                out[v, c[-n:]] = False
        return out

    full = describe_segment(scene.left_pole)
    left = describe_segment(cut(scene.left_pole, 2, 24))
    right = describe_segment(cut(scene.right_pole, 2, 24))
    _, d_true = _truth_at_centroid(rig, scene.pole, full.centroid)
    spec = PoleSpec(name="this pole", diameter_min_m=d_true - 0.02, diameter_max_m=d_true + 0.02)
    monkeypatch.setattr(P, "_TILTED_SNAP", False)
    off = measure_pole(left, right, scene.left_bgr, scene.right_bgr, rig, spec)
    monkeypatch.setattr(P, "_TILTED_SNAP", True)
    m = measure_pole(left, right, scene.left_bgr, scene.right_bgr, rig, spec)
    assert off.diameter_ok is False
    assert m.diameter_ok is True and m.extra["edges_snapped"] == "tilted"
    assert abs(m.diameter - d_true) < 0.01


def test_axis_covariance_is_honest(scene, rig):
    """axis_cov: symmetric, PSD, no spread along the (unit) axis itself, and the true axis within 3 sigma."""
    left, right = describe_segment(scene.left_pole), describe_segment(scene.right_pole)
    m = measure_pole(left, right, scene.left_bgr, scene.right_bgr, rig, PoleSpec())
    S = m.axis_cov
    assert S is not None and S.shape == (3, 3)
    np.testing.assert_allclose(S, S.T, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(S) > -1e-12)
    assert float(m.axis @ S @ m.axis) < 1e-3 * float(np.trace(S)) + 1e-15
    err = math.acos(min(1.0, float(m.axis @ scene.pole.axis)))
    assert err < 3.0 * math.sqrt(float(np.trace(S))) + 1e-4


def test_texture_corrects_the_tilt_of_a_ragged_silhouette(rig):
    """The right mask cut by 0 px at the bottom to 6 px at the top (a mask edge lost to shading): the two
    cameras' axis planes turn the 3D axis 9.6 degrees towards the cameras; the surface texture matched
    along the left image axis puts it back within 1 degree (docs/geometry.md)."""
    from polenet.runtime.pole import texture_axis
    from polenet.imageio import to_gray_u8

    pole = tv.standard_pole(r_bottom=0.15, r_top=0.105, top_y=-3.0, distance=4.0, lateral=0.1, lean_deg=(0.0, 4.0))
    sc = tv.render(rig, pole, None, ss=2, seed=1)
    mask = sc.right_pole.copy()
    rows = np.flatnonzero(mask.any(1))
    for v in rows:
        cols = np.flatnonzero(mask[v])
        cut = int(round(6.0 * (rows.max() - v) / (rows.max() - rows.min())))
        if cut:
            mask[v, cols[-cut:]] = False
    left, right = describe_segment(sc.left_pole), describe_segment(mask)
    angle = lambda a: math.degrees(math.acos(min(1.0, abs(float(a @ pole.axis)))))
    bad = measure_pole(left, right, sc.left_bgr, sc.right_bgr, rig, PoleSpec(), texture=False)
    good = measure_pole(left, right, sc.left_bgr, sc.right_bgr, rig, PoleSpec())
    assert angle(bad.axis) > 5.0
    assert angle(good.axis) < 1.0 and good.extra["axis_tilt"] in ("fused", "texture")
    # the point: on the silhouettes' axis, moved along the centroid's ray towards the texture's (fused)
    assert good.extra["position_depth"] in ("fused", "texture", "silhouettes")
    p_true, _ = _truth_at_centroid(rig, pole, left.centroid)
    bound = p_true[2] ** 2 * 0.25 / (rig.focal_px * rig.baseline)
    assert np.linalg.norm(good.position - p_true) < bound
    assert np.linalg.norm(good.position - p_true) <= np.linalg.norm(bad.position - p_true) + 0.2 * bound
    tx = texture_axis(left, to_gray_u8(sc.left_bgr), to_gray_u8(sc.right_bgr), rig, float(good.position[2]))
    d, sigma, n, normal = tx.direction, tx.sigma, tx.n_points, tx.plane_normal
    assert n >= 12 and 0 < math.degrees(sigma) < 2.0 and abs(float(d @ normal)) < 1e-9 and d[1] < 0
    # a flat, textureless pole gives no texture axis (and the silhouettes' tilt stays)
    flat_l, flat_r = sc.left_bgr.copy(), sc.right_bgr.copy()
    flat_l[sc.left_pole] = 128
    flat_r[sc.right_pole] = 128
    assert texture_axis(left, to_gray_u8(flat_l), to_gray_u8(flat_r), rig, float(good.position[2])) is None
    m = measure_pole(left, describe_segment(sc.right_pole), flat_l, flat_r, rig, PoleSpec())
    assert m.extra["axis_tilt"].startswith("silhouettes")


def test_fuse_texture_position_along_the_centroid_ray(rig):
    """A vertical pole of radius 0.12 m on the left centroid's ray at Z = 5: the texture's surface line at
    Z = 4.88 puts the axis at 5.00. The silhouettes' point 0.3 m too near with a tight covariance gives
    way to the texture (inconsistent, texture more certain); 2 cm off with a loose one is averaged."""
    from polenet.runtime.pole import TextureAxis, _undistort, fuse_texture_position

    w, h = rig.image_size
    mask = np.zeros((h, w), bool)
    mask[40:460, 370:400] = True
    seg = describe_segment(mask)
    ray = np.r_[_undistort(seg.centroid[None], rig.K1, rig.D1)[0], 1.0]
    ray /= np.linalg.norm(ray)
    axis_pt = ray * (5.0 / ray[2])
    up = np.array([0.0, -1.0, 0.0])
    sin = math.sqrt(1 - float(ray @ up) ** 2)
    front = axis_pt - 0.12 / sin * ray                              # where the ray meets the surface
    tx = TextureAxis(direction=up, sigma=0.01, n_points=30, plane_normal=np.array([1.0, 0.0, 0.0]),
                     line_point=front + 0.7 * up, line_point_sigma=0.004)
    near = axis_pt - 0.3 * ray
    p, cov, how = fuse_texture_position(near, np.eye(3) * 0.01 ** 2, tx, seg, rig, 0.12)
    assert how == "texture" and np.linalg.norm(p - axis_pt) < 1e-6
    assert math.sqrt(float(ray @ cov @ ray)) == pytest.approx(math.hypot(0.004, 0.005), rel=1e-6)
    off = axis_pt + 0.02 * ray
    p, cov, how = fuse_texture_position(off, np.eye(3) * 0.03 ** 2, tx, seg, rig, 0.12)
    s_t2 = 0.004 ** 2 + 0.005 ** 2
    w_exp = 0.03 ** 2 / (0.03 ** 2 + s_t2)
    assert how == "fused" and np.linalg.norm(p - (off - w_exp * 0.02 * ray)) < 1e-9
    assert np.all(np.linalg.eigvalsh(cov) >= -1e-15) and float(ray @ cov @ ray) < 0.03 ** 2
    # a silhouettes' point more certain than the texture's, and far from it: kept
    p, cov2, how = fuse_texture_position(near, np.eye(3) * 0.001 ** 2, tx, seg, rig, 0.12)
    assert how == "silhouettes" and np.allclose(p, near)
