"""match_points: real Middlebury scene (skimage's motorcycle) against ground truth, a distorted
unrectified synthetic rig, refusals, input types."""
from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from polenet.stereo import Refusal, StereoMatcher, match_points, triangulate
from polenet.stereo.chessboard import _pixel_rays
from polenet.stereo.match import _bilinear
from stereo_rigs import MOTORCYCLE, make_rig, motorcycle_rig


@pytest.fixture(scope="module")
def motorcycle():
    skdata = pytest.importorskip("skimage.data")
    try:
        left, right, disp = skdata.stereo_motorcycle()
    except Exception as exc:  # pragma: no cover - depends on the skimage install
        pytest.skip(f"skimage stereo_motorcycle not available: {exc}")
    left = cv2.cvtColor(left, cv2.COLOR_RGB2BGR)
    right = cv2.cvtColor(right, cv2.COLOR_RGB2BGR)
    return left, right, disp, motorcycle_rig(left.shape[0])


def _textured_points(gray, disp, n, seed=0, min_std=4.0, win=11, border=20):
    g = gray.astype(np.float64)
    mu = cv2.blur(g, (win, win))
    sd = np.sqrt(np.maximum(cv2.blur(g * g, (win, win)) - mu * mu, 0))
    ok = np.isfinite(disp) & (sd >= min_std)
    ok[:border] = ok[-border:] = False
    ok[:, :border] = ok[:, -border:] = False
    vs, us = np.nonzero(ok)
    pick = np.random.default_rng(seed).choice(us.size, n, replace=False)
    return np.stack([us[pick], vs[pick]], axis=1).astype(np.float64)


def test_motorcycle_against_ground_truth(motorcycle):
    left, right, disp, rig = motorcycle
    uv = _textured_points(cv2.cvtColor(left, cv2.COLOR_BGR2GRAY), disp, 2000)
    gray_l = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY)
    gray_r = cv2.cvtColor(right, cv2.COLOR_BGR2GRAY)
    t0 = time.perf_counter()
    right_uv, score = match_points(gray_l, gray_r, uv, rig)
    elapsed = time.perf_counter() - t0
    d_gt = disp[uv[:, 1].astype(int), uv[:, 0].astype(int)]
    z_gt = MOTORCYCLE["f"] * MOTORCYCLE["baseline_m"] / (d_gt + MOTORCYCLE["doffs"])
    z = triangulate(uv, right_uv, rig)[:, 2]
    err = np.abs(z - z_gt) / z_gt
    matched = np.isfinite(err)
    # measured with the defaults (grey input): matched 0.868, within 1 % 0.788, wrong > 5 % 0.025,
    # median disparity error 0.120 px (aggregation="none": 0.751, 0.671, 0.023, 0.148 px); these points
    # include occluded pixels, which the Middlebury benchmark leaves out
    assert matched.mean() > 0.82
    assert (err <= 0.01).mean() > 0.72
    assert (err > 0.05).mean() < 0.04
    d_err = np.abs((uv[:, 0] - right_uv[:, 0]) - d_gt)
    assert np.nanmedian(d_err) < 0.15  # sub-pixel
    assert np.all(np.isfinite(score[matched])) and np.all(np.abs(score[matched]) <= 1)
    assert np.all(np.isnan(score[~matched])) and np.all(np.isnan(right_uv[~matched]))
    assert np.all(np.abs(right_uv[matched, 1] - uv[matched, 1]) < 1e-9)  # rectified rig: same row
    assert elapsed < 20.0  # 2000 points; about 4 s of CPU on the shared 2-core machine (aggregation="none": 0.7 s)


@pytest.mark.parametrize("aggregation, wrong_kept, matched_kept", [("sgm", 0.5, 0.85), ("none", 0.2, 0.65)])
def test_refusals_beat_no_refusals(motorcycle, aggregation, wrong_kept, matched_kept):
    """The refusals remove wrong matches far more than right ones."""
    left, right, disp, rig = motorcycle
    uv = _textured_points(cv2.cvtColor(left, cv2.COLOR_BGR2GRAY), disp, 800, seed=3)
    d_gt = disp[uv[:, 1].astype(int), uv[:, 0].astype(int)]
    loose = StereoMatcher(rig, min_score=-1, max_ambiguity=1.0, lr_tolerance=1e9, lr_subpixel=np.inf,
                          aggregation=aggregation).match_detailed(left, right, uv)
    strict = StereoMatcher(rig, aggregation=aggregation).match_detailed(left, right, uv)
    wrong_loose = np.abs(loose.disparity - d_gt) > 3
    wrong_strict = np.abs(strict.disparity - d_gt) > 3
    # measured: sgm 82 wrong of 784 without refusals, 18 of 679 with them (the aggregation and the
    # refinement alone already remove 31 % of the row search's wrong matches); none 119 of 745, 16 of 591
    assert wrong_strict.sum() < wrong_kept * wrong_loose.sum()
    assert strict.matched.sum() > matched_kept * loose.matched.sum()
    assert np.all(np.isfinite(strict.ambiguity[strict.matched]))
    assert np.all(strict.ambiguity[strict.matched] <= 0.9)


def _render_plane(rig, z, texture, ss=1):
    """Left and right images of a fronto-parallel textured plane at depth ``z`` (left frame)."""
    out = []
    for cam, (K, D) in enumerate(((rig.K1, rig.D1), (rig.K2, rig.D2))):
        rays = _pixel_rays(K, D, rig.image_size, ss).reshape(-1, 3).astype(np.float64)
        if cam == 1:  # right ray -> left frame: direction R^T r, from centre C2
            dirs = rays @ rig.R
            c = rig.right_center
        else:
            dirs, c = rays, np.zeros(3)
        lam = (z - c[2]) / dirs[:, 2]
        P = c + lam[:, None] * dirs
        scale = texture.shape[1] / 2.0  # texture spans x in [-1, 1] m
        tx = (P[:, 0] + 1.0) * scale
        ty = (P[:, 1] + 1.0) * scale
        img = _bilinear(texture, tx, ty).reshape(rig.image_size[1] * ss, rig.image_size[0] * ss)
        out.append(np.clip(img, 0, 255).astype(np.uint8))
    return out


@pytest.mark.parametrize("options", [{}, {"support": "box"}, {"slant": True}, {"symmetric": True}])
def test_distorted_unrectified_rig_round_trip(options):
    rig = make_rig()  # distortion, rotation, vertical offset, different intrinsics
    rng = np.random.default_rng(5)
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (1200, 1200)).astype(np.float32), (0, 0), 1.5)
    texture = cv2.normalize(texture, None, 0, 255, cv2.NORM_MINMAX)
    z = 2.0
    left, right = _render_plane(rig, z, texture)
    uv = np.stack(np.meshgrid(np.linspace(60, 560, 20), np.linspace(50, 430, 15)), axis=-1).reshape(-1, 2)
    uv += rng.uniform(-0.5, 0.5, uv.shape)
    right_uv, score = match_points(left, right, uv, rig, **options)
    ok = np.isfinite(right_uv[:, 0])
    assert ok.mean() > 0.9
    X = triangulate(uv, right_uv, rig)
    rel = np.abs(X[ok, 2] - z) / z
    assert np.median(rel) < 0.002 and np.mean(rel < 0.01) > 0.97
    # the matched right pixel is where the 3D point projects (distortion model applied both ways)
    from polenet.stereo import project

    _, proj_r = project(X[ok] * (z / X[ok, 2:3]), rig)
    assert np.median(np.linalg.norm(proj_r - right_uv[ok], axis=1)) < 0.2


def test_refusal_reasons():
    rig = make_rig(distorted=False)
    flat = np.full((480, 640), 128, np.uint8)
    res = StereoMatcher(rig).match_detailed(flat, flat, [[320, 240], [2, 240], [np.nan, 3], [320, 478]])
    assert list(res.reason) == [Refusal.FLAT, Refusal.OFF_IMAGE, Refusal.NOT_FINITE, Refusal.OFF_IMAGE]
    assert np.all(np.isnan(res.right_uv)) and np.all(np.isnan(res.score))
    # a periodic pattern along the row: the match is ambiguous
    x = np.arange(640)
    stripes = np.tile(127 + 100 * np.sin(2 * np.pi * x / 16.0), (480, 1))
    noise = np.random.default_rng(1).normal(0, 4, (2, 480, 640))
    s_left, s_right = (np.clip(stripes + n, 0, 255).astype(np.uint8) for n in noise)
    parallel = make_rig(distorted=False, R=np.eye(3), T=np.array([-0.12, 0.0, 0.0]), K2=rig.K1)
    pts = np.stack([np.linspace(300, 600, 20), np.linspace(40, 440, 20)], axis=1)
    res = StereoMatcher(parallel, min_depth=0.3).match_detailed(s_left, s_right, pts)
    assert not res.matched.any()  # every point refused ...
    assert np.mean(res.reason == Refusal.AMBIGUOUS) >= 0.5  # ... most of them by the ratio test
    assert np.all(np.isin(res.reason, [Refusal.AMBIGUOUS, Refusal.LEFT_RIGHT]))


def test_input_types_and_errors(motorcycle):
    left, right, disp, rig = motorcycle
    uv = _textured_points(cv2.cvtColor(left, cv2.COLOR_BGR2GRAY), disp, 200, seed=9)
    a, sa = match_points(left, right, uv, rig)  # BGR uint8
    b, sb = match_points(left.astype(np.uint16) * 4, right.astype(np.uint16) * 4, uv, rig)  # 10-bit data
    # the same up to the rounding of the 8-bit grey conversion
    both = np.isfinite(a[:, 0]) & np.isfinite(b[:, 0])
    assert np.mean(np.isfinite(a[:, 0]) == np.isfinite(b[:, 0])) > 0.97
    assert np.mean(np.abs(a[both, 0] - b[both, 0]) < 0.05) > 0.97
    with pytest.raises(ValueError, match=r"left image is 320x240, the rig is for 741x500"):
        match_points(left[:240, :320], right, uv, rig)
    with pytest.raises(ValueError, match=r"left_uv must be an \(N, 2\)"):
        match_points(left, right, np.zeros((3, 3)), rig)
    with pytest.raises(ValueError, match="window"):
        StereoMatcher(rig, window=4)
    with pytest.raises(ValueError, match="side-by-side"):
        StereoMatcher(make_rig(T=np.array([0.0, -0.12, 0.0])))
    empty_r, empty_s = match_points(left, right, np.zeros((0, 2)), rig)
    assert empty_r.shape == (0, 2) and empty_s.shape == (0,)


def test_bench_matching_runs_from_the_installed_package(tmp_path, monkeypatch):
    """`polenet bench matching` needs no checkout: a Middlebury-layout scene made from skimage's Motorcycle."""
    import json

    skdata = pytest.importorskip("skimage.data")
    from polenet.cli.main import main

    left, right, disp = skdata.stereo_motorcycle()
    scene = tmp_path / "data" / "Motorcycle"
    scene.mkdir(parents=True)
    cv2.imwrite(str(scene / "im0.png"), left[..., ::-1])
    cv2.imwrite(str(scene / "im1.png"), right[..., ::-1])
    h, w = disp.shape
    with open(scene / "disp0GT.pfm", "wb") as fh:
        fh.write(f"Pf\n{w} {h}\n-1.0\n".encode())
        fh.write(np.ascontiguousarray(disp[::-1].astype("<f4")).tobytes())
    cv2.imwrite(str(scene / "mask0nocc.png"), np.where(np.isfinite(disp), 255, 0).astype(np.uint8))
    m = MOTORCYCLE
    (scene / "calib.txt").write_text(f"cam0=[{m['f']} 0 {m['cx0']}; 0 {m['f']} {m['cy']}; 0 0 1]\n"
                                     f"cam1=[{m['f']} 0 {m['cx1']}; 0 {m['f']} {m['cy']}; 0 0 1]\n"
                                     f"doffs={m['doffs']}\nbaseline={1000 * m['baseline_m']}\nwidth={w}\n"
                                     f"height={h}\nndisp=70\nvmin=6\nvmax=62\n")
    monkeypatch.chdir(tmp_path)  # not the repository: the benchmark comes from the package
    out = tmp_path / "m.json"
    assert main(["bench", "matching", str(tmp_path / "data"), "--points", "60", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["mean"]["polenet"]["matched"] > 0.3 and doc["mean"]["sgbm"]["matched"] > 0.3
