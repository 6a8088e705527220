"""Cross-arm detection and geometry against analytic two-view scenes with exact truth."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from polenet.crossarm import (
    epipolar_epsilon,
    epipolar_residuals,
    find_arm_2d,
    fit_line_3d,
    fit_plane_through_line,
    match_holes,
    measure_crossarm,
)
from polenet.runtime.pole import describe_segment, measure_pole
from polenet.spec import PoleSpec
from polenet.stereo import project


def _angle_deg(a, b):
    return math.degrees(math.acos(min(1.0, abs(float(a @ b)) / np.linalg.norm(a) / np.linalg.norm(b))))


@pytest.fixture(scope="module")
def rig(tv):
    return tv.make_rig()


# ------------------------------------------------------------------------------- pure geometry
def test_epipolar_residual_is_pixel_distance(rig):
    pts = np.array([[0.3, -0.4, 3.0], [-0.5, 0.2, 4.5], [0.0, 0.0, 2.0], [0.8, 0.5, 6.0]])
    uv_l, uv_r = project(pts, rig)
    res, scale = epipolar_residuals(uv_l, uv_r, rig)
    assert np.all(np.diag(res) / scale < 0.01)  # true matches lie on their epipolar lines
    shifted = uv_r + np.array([0.0, 5.0])       # 5 px across the (near-horizontal) epipolar lines
    res2, scale2 = epipolar_residuals(uv_l, shifted, rig)
    np.testing.assert_allclose(np.diag(res2) / scale2, 5.0, rtol=0.1)
    eps = epipolar_epsilon(rig, tol_px=2.0)
    assert eps > 0 and epipolar_epsilon(rig, tol_px=4.0) == pytest.approx(2 * eps)


def test_fit_line_and_plane_through_line():
    rng = np.random.default_rng(0)
    d = np.array([0.98, 0.05, -0.19]); d /= np.linalg.norm(d)
    c = np.array([0.1, -0.5, 3.0])
    pts = c + np.outer(np.linspace(-0.8, 0.8, 9), -d) + rng.normal(0, 1e-4, (9, 3))
    c2, d2, rms = fit_line_3d(pts)
    assert d2[0] > 0 and _angle_deg(d2, d) < 0.05 and rms < 5e-4
    # a plane containing the line, tilted 10 degrees from vertical, with 20 % outliers
    up = np.cross(np.array([0.0, 0.0, -1.0]), d); up /= np.linalg.norm(up)
    normal = np.cross(d, up); normal = cv2.Rodrigues(d * math.radians(10))[0] @ normal
    inplane = np.cross(normal, d)
    s, t = rng.uniform(-0.8, 0.8, 200), rng.uniform(-0.04, 0.04, 200)
    face = c + np.outer(s, d) + np.outer(t, inplane) + np.outer(rng.normal(0, 0.001, 200), normal)
    face[:40] += np.outer(rng.uniform(0.03, 0.1, 40), normal)
    n, inl, prms, sigma = fit_plane_through_line(face, c, d, inlier_tol_m=0.005)
    assert n @ c < 0                                   # towards the camera
    assert _angle_deg(n, normal) < 1.0 and inl[40:].mean() > 0.95 and inl[:40].mean() < 0.1
    assert 0 < math.degrees(sigma) < 1.0


def test_match_holes_uses_depth_and_order(rig):
    """Five collinear holes on one epipolar line: pairing needs the depth window, order kept."""
    holes = np.array([[x, -0.4, 3.0] for x in (-0.75, -0.4, 0.0, 0.4, 0.75)])
    uv_l, uv_r = project(holes, rig)
    perm = np.array([3, 0, 4, 1, 2])
    right = np.vstack([uv_r[perm], [[uv_r[2, 0] + 60, uv_r[2, 1]]]])  # a spurious blob
    pairs = match_holes(uv_l, right, rig, depth_range_m=(2.0, 4.0), depth_hint_m=3.0)
    assert pairs == [(i, int(np.flatnonzero(perm == i)[0])) for i in range(5)]
    # a right point far off the epipolar line is never paired
    off = uv_r + np.array([0.0, 8.0])
    assert match_holes(uv_l, off, rig, (2.0, 4.0), 3.0, tol_px=2.0) == []


# -------------------------------------------------------------------------------- full scenes
ARM_SCENES = [
    dict(distance=2.5, lateral=0.05, lean=(2.0, -3.0), yaw=12.0),
    dict(distance=4.0, lateral=-0.15, lean=(-3.0, 2.0), yaw=-15.0),
]


@pytest.fixture(scope="module", params=range(len(ARM_SCENES)), ids=[f"{s['distance']}m" for s in ARM_SCENES])
def arm_scene(request, tv, rig):
    kw = ARM_SCENES[request.param]
    pole = tv.standard_pole(kw["distance"], kw["lateral"], kw["lean"], top_y=-0.9)
    arm = tv.arm_on_pole(pole, pole.length - 0.35, kw["yaw"])
    return tv.render(rig, pole, arm, ss=2, seed=10 + request.param)


def _measure(scene, rig, spec=PoleSpec()):
    left, right = describe_segment(scene.left_pole), describe_segment(scene.right_pole)
    pole = measure_pole(left, right, scene.left_bgr, scene.right_bgr, rig, spec)
    return measure_crossarm(scene.left_bgr, scene.right_bgr, rig, left, right, pole, spec), left


def _visible_holes(scene, rig):
    uv_l, uv_r = project(scene.arm.holes, rig)
    w, h = rig.image_size
    inside = lambda uv: (uv[:, 0] >= 3) & (uv[:, 0] < w - 3) & (uv[:, 1] >= 3) & (uv[:, 1] < h - 3)
    return inside(uv_l) & inside(uv_r)


def test_crossarm_holes_nuts_screw_against_truth(arm_scene, rig):
    spec = PoleSpec()
    arm = arm_scene.arm
    out, left = _measure(arm_scene, rig, spec)
    assert out is not None
    # the 2D box holds the arm's pixels
    ys, xs = np.nonzero(arm_scene.left_arm)
    x0, y0, x1, y1 = out.left.bbox
    assert np.mean((xs >= x0) & (xs < x1) & (ys >= y0) & (ys < y1)) > 0.9
    # holes: recall over those visible in both images, each within 3 cm of a true hole
    visible = _visible_holes(arm_scene, rig)
    found = [min(range(len(arm.holes)), key=lambda k: np.linalg.norm(h["position"] - arm.holes[k]))
             for h in out.holes]
    errs = [np.linalg.norm(h["position"] - arm.holes[k]) for h, k in zip(out.holes, found)]
    assert max(errs) < 0.03
    assert len(set(found) & set(np.flatnonzero(visible))) >= 0.8 * visible.sum()
    # arm axis: positive x, along the truth
    assert out.axis[0] > 0 and _angle_deg(out.axis, arm.axis) < 1.5
    # nuts: centre + offset * axis, within 1.5 cm
    truth_nuts = [arm.center + o * arm.axis for o in spec.crossarm.nut_offsets_m]
    assert len(out.nuts) == len(truth_nuts)
    assert max(np.linalg.norm(n - t) for n, t in zip(out.nuts, truth_nuts)) < 0.015
    # screw direction: unit, towards the cameras (negative z), within 3 degrees of the face normal
    n = out.screw_direction
    assert abs(np.linalg.norm(n) - 1) < 1e-9 and n[2] < 0 and n @ arm.center < 0
    assert _angle_deg(n, arm.normal) < 3.0
    doc = out.to_json(0)
    assert doc["pole"] == 0 and len(doc["holes"]) == len(out.holes) and len(doc["nuts"]) == 4


def test_no_arm_in_scene_gives_none(tv, rig):
    pole = tv.standard_pole(3.0, 0.0, (2.0, 1.0), top_y=-0.9)
    scene = tv.render(rig, pole, None, ss=2, seed=3)
    out, _ = _measure(scene, rig)
    assert out is None


def test_edge_on_arm_has_no_3d_face(tv, rig):
    """An arm pointing at the cameras: its front face is not seen; no holes, axis or screw direction."""
    pole = tv.standard_pole(3.0, 0.0, (1.0, -1.0), top_y=-0.9)
    arm = tv.arm_on_pole(pole, pole.length - 0.35, 89.0)
    scene = tv.render(rig, pole, arm, ss=2, seed=4)
    out, _ = _measure(scene, rig)
    if out is not None:
        assert len(out.holes) < 2
        assert out.axis is None and out.screw_direction is None and all(n is None for n in out.nuts)
        assert out.to_json()["screw_direction"] is None


def test_no_right_image_gives_2d_only(arm_scene, rig):
    left = describe_segment(arm_scene.left_pole)
    out = measure_crossarm(arm_scene.left_bgr, None, rig, left, None, None, PoleSpec())
    assert out is not None and out.right is None and out.holes == [] and out.screw_direction is None
    assert len(out.left.holes) >= 2
    doc = out.to_json()
    assert doc["right"] is None and doc["axis"] is None and all(n["position"] is None for n in doc["nuts"])


def test_find_arm_2d_sizes_follow_depth(arm_scene, rig):
    left = describe_segment(arm_scene.left_pole)
    z = 3.0
    a = find_arm_2d(arm_scene.left_bgr, left, z, rig.K1[0, 0], 1.8, 0.09, 0.022)
    assert a is not None and a.expected_hole_px == pytest.approx(0.022 * rig.K1[0, 0] / z)


# ------------------------------------------------------------------ far arms: the mounting model
def test_far_arm_holes_placed_on_front_face(tv, rig):
    """At 8 m on this rig one hole's stereo depth error is ~0.2 m (Z^2 0.25 px / (f B)); placed on the
    front face from the pole's 3D axis and the spec (the mounting model), holes and nuts are within
    centimetres. Stereo triangulation alone gave 6-26 cm on this kind of scene (docs/geometry.md)."""
    spec = PoleSpec()
    pole = tv.standard_pole(8.0, 0.1, (2.0, -1.0), top_y=-2.6)   # arm seen ~16 degrees above the rig
    arm = tv.arm_on_pole(pole, pole.length - 0.35, 15.0)
    scene = tv.render(rig, pole, arm, ss=2, seed=3)
    out, _ = _measure(scene, rig, spec)
    assert out is not None and len(out.holes) >= 4
    assert "face_offset_model_m" in out.extra                      # the model was used, not refused
    errs = [min(np.linalg.norm(h["position"] - q) for q in arm.holes) for h in out.holes]
    assert max(errs) < 0.02, errs
    truth_nuts = [arm.center + o * arm.axis for o in spec.crossarm.nut_offsets_m]
    assert max(np.linalg.norm(n - t) for n, t in zip(out.nuts, truth_nuts)) < 0.015
    assert _angle_deg(out.screw_direction, arm.normal) < 3.0 and out.screw_direction[2] < 0


def test_arm_angle_range_at_the_arms_height_is_narrow(rig):
    """An arm level with the camera's centre projects onto one image row whatever its yaw: the range is
    the margin alone; seen from 3 m below, yaw tilts its image, and the range widens."""
    from polenet.crossarm import arm_angle_range_at
    from polenet.runtime.pole import PoleMeasurement

    pole = PoleMeasurement(left=None, right=None, position=np.array([0.0, 0.0, 10.0]), axis=np.array([0.0, -1.0, 0.0]))
    uv_level = project(np.array([[0.0, 0.0, 10.0]]), rig)[0][0]
    lo, hi = arm_angle_range_at(pole, rig.K1, rig.D1, np.eye(3), np.zeros(3), rig.image_size, uv_level, margin_deg=5.0)
    assert -5.5 < lo < -4.5 and 4.5 < hi < 5.5
    uv_high = project(np.array([[0.0, -3.0, 10.0]]), rig)[0][0]
    lo2, hi2 = arm_angle_range_at(pole, rig.K1, rig.D1, np.eye(3), np.zeros(3), rig.image_size, uv_high, margin_deg=5.0)
    assert hi2 - lo2 > 15.0


# --------------------------------------------------- a pole axis whose depth tilt is off: the arm corrects it
def test_wrong_pole_axis_is_caught_by_the_holes_and_replaced_from_the_arm(tv, rig):
    """The pole's stereo axis tipped 15 degrees towards the camera (what nearly parallel planes of the two
    views give a pole seen from above): the mounting model would tilt the face and turn the arm by as
    much. The stereo holes' offsets drift along the arm, the model is refused, the holes stay where the
    stereo puts them, and the pole's axis comes from its left image axis and the arm's 3D axis.

    (The 4 m scene: at 2.5 m the arm is level with the camera, the mounting model is not built, and
    nothing checks the axis against the holes; see docs/geometry.md.)"""
    from polenet.runtime.pole import inclination_deg

    kw = ARM_SCENES[1]
    pole3d = tv.standard_pole(kw["distance"], kw["lateral"], kw["lean"], top_y=-0.9)
    arm_scene = tv.render(rig, pole3d, tv.arm_on_pole(pole3d, pole3d.length - 0.35, kw["yaw"]), ss=2, seed=11)
    spec = PoleSpec()
    left, right = describe_segment(arm_scene.left_pole), describe_segment(arm_scene.right_pole)
    pole = measure_pole(left, right, arm_scene.left_bgr, arm_scene.right_bgr, rig, spec)
    good = measure_crossarm(arm_scene.left_bgr, arm_scene.right_bgr, rig, left, right, pole, spec)
    assert "pole_axis_from_arm" not in good.extra            # a consistent axis is kept
    tipped = cv2.Rodrigues(np.array([math.radians(15.0), 0.0, 0.0]))[0] @ pole.axis
    pole.axis = tipped / np.linalg.norm(tipped)
    out = measure_crossarm(arm_scene.left_bgr, arm_scene.right_bgr, rig, left, right, pole, spec)
    assert abs(out.extra["face_offset_slope"]) > 3 * out.extra["face_offset_slope_se"]
    arm = arm_scene.arm
    errs = [min(np.linalg.norm(h["position"] - q) for q in arm.holes) for h in out.holes]
    assert len(out.holes) >= 3 and max(errs) < 0.03, errs
    assert _angle_deg(out.axis, arm.axis) < 1.5
    u = out.extra["pole_axis_from_arm"]
    assert _angle_deg(u, arm_scene.pole.axis) < 2.0
    assert u[1] < 0 and abs(u @ out.axis) < 1e-9              # up, and across the arm
    assert abs(inclination_deg(u) - inclination_deg(pole.axis)) > 5.0
    assert np.all(np.linalg.eigvalsh(out.extra["pole_axis_from_arm_cov"]) > -1e-12)
    n = out.screw_direction
    assert n is not None and _angle_deg(n, arm.normal) < 3.0 and n @ arm.center < 0
    assert 0 < out.extra["screw_sigma_mounting_deg"] < 10.0     # the gate (conservative: the error is < 3)


def test_offset_slope_is_robust_to_a_mismatched_hole():
    from polenet.crossarm.geometry import _offset_slope

    sg = np.linspace(-0.7, 0.7, 7)
    ci = -4.0 + 0.3 * sg + np.array([1, -1, 1, -1, 1, -1, 1]) * 1e-3
    ci[2] += 0.4                                                # one hole paired one pitch off
    beta, se = _offset_slope(sg, ci, np.full(7, 0.01))
    assert beta == pytest.approx(0.3, abs=0.01) and 0 < se < 0.01
    assert _offset_slope(sg[:2], ci[:2], np.full(2, 0.01)) is None
    assert _offset_slope(np.zeros(5), ci[:5], np.full(5, 0.01)) is None


def test_uncertain_pole_axis_gives_way_to_the_arms_when_the_holes_are_stereo_only(tv, rig):
    """The 4 m scene with the pole's axis tipped 8 degrees and its covariance saying 8 degrees: the mounting
    model is not built (its yaw is uncertain from there), so the holes are the stereo ones, whose line is
    independent of the pole's axis; the normal from the arm is the more certain one and is used."""
    kw = ARM_SCENES[1]
    pole3d = tv.standard_pole(kw["distance"], kw["lateral"], kw["lean"], top_y=-0.9)
    arm = tv.arm_on_pole(pole3d, pole3d.length - 0.35, kw["yaw"])
    scene = tv.render(rig, pole3d, arm, ss=2, seed=11)
    spec = PoleSpec()
    left, right = describe_segment(scene.left_pole), describe_segment(scene.right_pole)
    pole = measure_pole(left, right, scene.left_bgr, scene.right_bgr, rig, spec)
    tipped = cv2.Rodrigues(np.array([math.radians(8.0), 0.0, 0.0]))[0] @ pole.axis
    pole.axis = tipped / np.linalg.norm(tipped)
    pole.axis_cov = np.eye(3) * math.radians(8.0) ** 2
    out = measure_crossarm(scene.left_bgr, scene.right_bgr, rig, left, right, pole, spec)
    assert "mounting_model" in out.extra and "face_offset_slope" not in out.extra   # no model, no slope test
    assert "pole_axis_from_arm" in out.extra
    assert _angle_deg(out.extra["pole_axis_from_arm"], pole3d.axis) < 2.0
    assert _angle_deg(out.screw_direction, arm.normal) < 3.0
    assert _angle_deg(np.cross(out.axis, pole.axis), arm.normal) > 5.0      # what the tipped axis would give
