"""match_points' semi-global aggregation and slope refinement: against the plain row search on a real
scene (skimage's Motorcycle, Middlebury 2014) and on a rendered slanted plane with exact truth."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from polenet.stereo import StereoMatcher, project, triangulate
from polenet.stereo.chessboard import _pixel_rays
from polenet.stereo.match import _bilinear, _census
from stereo_rigs import MOTORCYCLE, make_rig, motorcycle_rig
from test_match import _textured_points


@pytest.fixture(scope="module")
def motorcycle():
    skdata = pytest.importorskip("skimage.data")
    left, right, disp = skdata.stereo_motorcycle()
    return (cv2.cvtColor(left, cv2.COLOR_RGB2GRAY), cv2.cvtColor(right, cv2.COLOR_RGB2GRAY), disp,
            motorcycle_rig(left.shape[0]))


def _scores(rig, uv, right_uv, disp):
    d_gt = disp[uv[:, 1].astype(int), uv[:, 0].astype(int)]
    z_gt = MOTORCYCLE["f"] * MOTORCYCLE["baseline_m"] / (d_gt + MOTORCYCLE["doffs"])
    err = np.abs(triangulate(uv, right_uv, rig)[:, 2] - z_gt) / z_gt
    return np.isfinite(err).mean(), (err <= 0.01).mean(), (err > 0.05).mean()


def test_aggregation_beats_the_plain_row_search(motorcycle):
    """Same points, same refusal thresholds: SGM matches more points, more of them within 1 %."""
    left, right, disp, rig = motorcycle
    uv = _textured_points(left, disp, 1000, seed=11)
    sgm = _scores(rig, uv, StereoMatcher(rig).match(left, right, uv)[0], disp)
    row = _scores(rig, uv, StereoMatcher(rig, aggregation="none").match(left, right, uv)[0], disp)
    # measured: sgm 0.835 / 0.768 / 0.028, none 0.753 / 0.667 / 0.029 (matched / within 1 % / wrong > 5 %);
    # these points include occluded pixels (the Middlebury benchmark leaves them out), where more
    # matches means more wrong ones
    assert sgm[0] > row[0] + 0.06
    assert sgm[1] > row[1] + 0.05
    assert sgm[2] < 0.05


def _render_slanted_plane(rig, normal, point, texture):
    """Left and right images of the textured plane ``normal . (X - point) = 0`` (left camera frame)."""
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    out = []
    for cam, K in enumerate((rig.K1, rig.K2)):
        rays = _pixel_rays(K, np.zeros(5), rig.image_size, 1).reshape(-1, 3).astype(np.float64)
        dirs, c = (rays @ rig.R, rig.right_center) if cam == 1 else (rays, np.zeros(3))
        lam = (normal @ (point - c)) / (dirs @ normal)
        P = c + lam[:, None] * dirs
        scale = texture.shape[1] / 4.0  # texture spans x, y in [-2, 2] m
        img = _bilinear(texture, (P[:, 0] + 2.0) * scale, (P[:, 1] + 2.0) * scale)
        out.append(np.clip(img, 0, 255).astype(np.uint8).reshape(rig.image_size[1], rig.image_size[0]))
    return out


def test_slope_refinement_on_a_slanted_plane():
    """A plane turned 60 degrees about the vertical axis: the affine window removes the square window's bias."""
    base = make_rig(distorted=False)
    rig = make_rig(distorted=False, R=np.eye(3), T=np.array([-0.12, 0.0, 0.0]), K2=base.K1)
    rng = np.random.default_rng(2)
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (2400, 2400)).astype(np.float32), (0, 0), 2.0)
    texture = cv2.normalize(texture, None, 0, 255, cv2.NORM_MINMAX)
    a = np.radians(60.0)
    normal, point = np.array([np.sin(a), 0.0, -np.cos(a)]), np.array([0.0, 0.0, 1.5])
    left, right = _render_slanted_plane(rig, normal, point, texture)
    uv = np.stack(np.meshgrid(np.linspace(120, 520, 12), np.linspace(80, 400, 9)), axis=-1).reshape(-1, 2)
    uv += rng.uniform(-0.5, 0.5, uv.shape)
    # truth: the left pixel's ray meets the plane, projected into the right camera
    rays = np.c_[uv, np.ones(len(uv))] @ np.linalg.inv(rig.K1).T
    X = rays * ((normal @ point) / (rays @ normal))[:, None]
    truth = project(X, rig)[1]
    errs = {}
    for slopes in (True, False):
        right_uv, _ = StereoMatcher(rig, refine_slopes=slopes, min_depth=0.3).match(left, right, uv)
        ok = np.isfinite(right_uv[:, 0])
        assert ok.mean() > 0.9
        errs[slopes] = np.abs(right_uv[ok, 0] - truth[ok, 0])
    # measured: median 0.018 px with the slopes, 0.15 px without
    assert np.median(errs[True]) < 0.05
    assert np.median(errs[True]) < 0.5 * np.median(errs[False])


def test_census_codes_known_value():
    img = np.zeros((7, 9), np.float32)
    img[3, 4] = 10.0  # a bright centre: every neighbour is darker
    code = _census(img, np.array([3]), 4, 3)
    assert int(code[3, 4]) == 2**62 - 1
    img[0, 0] = 20.0  # the first neighbour (row-major) is now brighter
    assert int(_census(img, np.array([3]), 4, 3)[3, 4]) == 2**62 - 2
    assert not code[[0, 1, 2, 4, 5, 6]].any()  # rows not asked for stay 0


def test_sgm_options_are_checked(motorcycle):
    rig = motorcycle[3]
    with pytest.raises(ValueError, match="aggregation"):
        StereoMatcher(rig, aggregation="dense")
    with pytest.raises(ValueError, match="path_length"):
        StereoMatcher(rig, path_length=0)
    with pytest.raises(ValueError, match="penalties"):
        StereoMatcher(rig, penalties=(50, 10))
    with pytest.raises(ValueError, match="census_blur"):
        StereoMatcher(rig, census_blur=-1.0)
