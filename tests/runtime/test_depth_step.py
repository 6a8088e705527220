"""The depth step (polenet.runtime.depth_step) on pairs drawn with an exact disparity: a textured wall at
one depth, a textured vertical band (the pole) at another, each shifted by its own disparity."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from polenet.runtime.depth_step import depth_step
from polenet.runtime.pole import describe_segment
from polenet.stereo.rig import StereoRig

F, B, W, H = 800.0, 0.12, 640, 400


def _rig() -> StereoRig:
    K = np.array([[F, 0.0, W / 2], [0.0, F, H / 2], [0.0, 0.0, 1.0]])
    return StereoRig(K1=K, D1=None, K2=K.copy(), D2=None, R=np.eye(3), T=[-B, 0, 0], image_size=(W, H))


def _texture(seed: int, contrast: float = 40.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = cv2.GaussianBlur(rng.normal(0, 1, (H, 3 * W)).astype(np.float32), (0, 0), 1.5)
    return 128 + contrast * t / t.std()


def _shifted(tex: np.ndarray, d: float) -> np.ndarray:
    """The right image of a fronto-parallel plane at disparity ``d``: right(u) = left(u + d)."""
    mx = (np.arange(W, dtype=np.float32)[None, :] + W + d) * np.ones((H, 1), np.float32)
    my = np.arange(H, dtype=np.float32)[:, None] * np.ones((1, W), np.float32)
    return cv2.remap(tex, mx, my, cv2.INTER_LINEAR)


def _pair(z_pole: float, z_wall: float, band=(300, 330), wall_contrast: float = 40.0):
    wall, pole = _texture(1, wall_contrast), _texture(2)
    dp, dw = F * B / z_pole, F * B / z_wall
    u = np.arange(W)[None, :] * np.ones((H, 1))
    v = np.arange(H)[:, None] * np.ones((1, W))
    in_left = (u >= band[0]) & (u < band[1]) & (v >= 40) & (v < H - 40)
    in_right = (u + dp >= band[0]) & (u + dp < band[1]) & (v >= 40) & (v < H - 40)
    left = np.where(in_left, _shifted(pole, 0.0), _shifted(wall, 0.0))
    right = np.where(in_right, _shifted(pole, dp), _shifted(wall, dw))
    to_u8 = lambda a: cv2.cvtColor(np.clip(a + 0.5, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)
    return to_u8(left), to_u8(right), in_left


def test_a_pole_before_a_wall_steps_back_on_both_sides():
    rig = _rig()
    left, right, mask = _pair(4.0, 10.0)
    seg = describe_segment(mask)
    ds = depth_step(seg, left, right, rig)
    assert ds.sides == 2 and ds.pole_depth_m == pytest.approx(4.0, rel=0.02)
    assert ds.left == pytest.approx(0.6, abs=0.03) and ds.right == pytest.approx(0.6, abs=0.03)
    # the pole's depth given (the pair's measurement) is used as it is
    assert depth_step(seg, left, right, rig, 4.0).pole_depth_m == 4.0


def test_a_strip_of_the_wall_has_no_step():
    """A segment that is only a piece of the wall (the colour mask cut it out) lies at the wall's depth."""
    rig = _rig()
    left, right, _ = _pair(4.0, 10.0)
    strip = np.zeros((H, W), bool)
    strip[60:340, 120:150] = True
    ds = depth_step(describe_segment(strip), left, right, rig)
    assert ds.sides == 2 and abs(ds.step) < 0.03 and ds.pole_depth_m == pytest.approx(10.0, rel=0.03)


def test_a_flat_background_is_not_measured():
    """Sky, a bare wall: nothing to correlate beside the pole, so no step (not a zero step)."""
    rig = _rig()
    left, right, mask = _pair(4.0, 10.0, wall_contrast=0.0)
    ds = depth_step(describe_segment(mask), left, right, rig)
    assert ds.sides == 0 and ds.step is None and ds.left is None and ds.right is None
    assert ds.pole_depth_m == pytest.approx(4.0, rel=0.02)


def test_a_segment_without_edges_is_not_measured():
    rig = _rig()
    left, right, _ = _pair(4.0, 10.0)
    blob = np.zeros((H, W), bool)
    blob[0:12, 0:12] = True  # cut by the image border, too short
    assert depth_step(describe_segment(blob), left, right, rig).sides == 0
