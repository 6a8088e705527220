"""match_points' sub-pixel refinement on rendered pairs with an exact truth: no pixel-locking at known
fractional disparities, the vertical offset of an imperfect rectification, a foreground edge that covers
part of the right window only; and the new options' checks."""
from __future__ import annotations

import numpy as np
import pytest

from polenet.stereo import StereoMatcher, StereoRig

WIDTH, HEIGHT = 320, 240


def _texture(seed: int, fmax: float = 0.25, spread: float | None = None, n: int = 60):
    """A band-limited random texture, exact at any real position: ``(x, y) -> grey`` (mean 128, std ~42).

    ``n`` plane waves of frequencies 0.03..``fmax`` cycles/px; their directions uniform, or with
    ``spread`` normal about 45 degrees with that standard deviation (radians): an oriented texture,
    whose horizontal match a vertical offset biases.
    """
    rng = np.random.default_rng(seed)
    f = rng.uniform(0.03, fmax, n)
    ang = rng.uniform(0.0, np.pi, n) if spread is None else rng.normal(np.pi / 4, spread, n)
    kx, ky = 2 * np.pi * f * np.cos(ang), 2 * np.pi * f * np.sin(ang)
    phase = rng.uniform(0.0, 2 * np.pi, n)
    amp = 60.0 / np.sqrt(n)

    def at(x, y):
        return 128.0 + sum(amp * np.cos(a * x + b * y + c) for a, b, c in zip(kx, ky, phase))

    return at


def _parallel_rig() -> StereoRig:
    """An ideal rectified rig (equal cameras, fx = fy, no distortion): the matcher resamples nothing."""
    K = np.array([[500.0, 0, WIDTH / 2], [0, 500.0, HEIGHT / 2], [0, 0, 1]])
    return StereoRig(K1=K, D1=np.zeros(5), K2=K.copy(), D2=np.zeros(5), R=np.eye(3), T=np.array([-0.1, 0, 0]),
                     image_size=(WIDTH, HEIGHT))


def _grid():
    ys, xs = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float64)
    return xs, ys


def _to_uint8(img: np.ndarray, rng: np.random.Generator, noise: float) -> np.ndarray:
    return np.clip(img + rng.normal(0.0, noise, img.shape), 0, 255).astype(np.uint8)


_POINTS = np.stack(np.meshgrid(np.linspace(60, 290, 8), np.linspace(50, 190, 6)), axis=-1).reshape(-1, 2)


def test_subpixel_has_no_pixel_locking():
    """A shifted texture at disparities 12.0, 12.1, ..., 12.9: the error does not depend on the fraction.

    The parabola through the aggregated costs alone (``refine_iterations=0``) is pulled towards whole
    pixels by up to a quarter pixel; the refinement removes that.
    """
    xs, ys = _grid()
    tex = _texture(3)
    rng = np.random.default_rng(1)
    left = _to_uint8(tex(xs, ys), rng, 1.0)
    errors = {"refined": [], "parabola": []}
    for frac in np.arange(0.0, 1.0, 0.1):
        d = 12.0 + frac
        right = _to_uint8(tex(xs + d, ys), rng, 1.0)  # right(x) = left(x + d): disparity d everywhere
        for name, kw in (("refined", {}), ("parabola", {"refine_iterations": 0})):
            res = StereoMatcher(_parallel_rig(), min_depth=1.0, **kw).match_detailed(left, right, _POINTS)
            errors[name].append(res.disparity - d)
    refined, parabola = np.array(errors["refined"]), np.array(errors["parabola"])  # (10 fractions, 48 points)
    assert np.isfinite(refined).mean() > 0.98
    bias = np.nanmean(refined, axis=1)  # per fraction: pixel-locking shows as a sawtooth in the fraction
    # measured: |bias| <= 0.010 px, median |error| 0.018 px, 88 % within 0.05 px; parabola bias up to 0.25 px
    assert np.abs(bias).max() < 0.02
    assert np.nanmedian(np.abs(refined)) < 0.03
    assert np.nanmean(np.abs(refined) < 0.05) > 0.85
    assert np.abs(np.nanmean(parabola, axis=1)).max() > 0.15  # the test can fail: the parabola locks


def test_vertical_offset_of_the_rows_is_refined_away():
    """The right image 0.4 px lower (an imperfect rectification), an oriented texture: without the vertical
    offset the horizontal match is biased by about tan(45 deg) x 0.4 px."""
    xs, ys = _grid()
    tex = _texture(3, spread=0.6)
    rng = np.random.default_rng(2)
    left = _to_uint8(tex(xs, ys), rng, 1.0)
    errs = {True: [], False: []}
    for frac in (0.0, 0.25, 0.5, 0.75):
        d = 12.0 + frac
        right = _to_uint8(tex(xs + d, ys + 0.4), rng, 1.0)
        for vertical in (True, False):
            res = StereoMatcher(_parallel_rig(), min_depth=1.0, refine_vertical=vertical).match_detailed(
                left, right, _POINTS)
            errs[vertical].append(res.disparity - d)
            if vertical:  # the right pixel stays on the rectified row
                ok = res.matched
                assert np.allclose(res.right_uv[ok, 1], _POINTS[ok, 1])
    with_v, without = np.concatenate(errs[True]), np.concatenate(errs[False])
    # measured: median error +0.002 px with the vertical offset (all matched), +0.23 px without (90 %)
    assert np.isfinite(with_v).mean() > 0.95
    assert abs(np.nanmedian(with_v)) < 0.04
    assert np.nanmedian(without) > 0.1


def test_foreground_edge_in_the_right_window_only():
    """Background points 11-14 px left of a foreground band with 10 px more disparity: their left windows
    see background only, their right windows partly the band. The symmetric, robust weights ignore
    the band; plain NCC windows are pulled by up to 0.6 px."""
    xs, ys = _grid()
    bg, fg = _texture(3), _texture(8)
    x0, x1, d_bg, d_fg = 160, 200, 10.0, 20.0
    band = lambda x, y: 0.5 * fg(x, y) + 120.0  # noqa: E731 - a darker, lower-contrast surface
    left = np.where((xs >= x0) & (xs < x1), band(xs, ys), bg(xs, ys))
    xf = xs + d_fg
    right = np.where((xf >= x0) & (xf < x1), band(xf, ys), bg(xs + d_bg, ys))
    rng = np.random.default_rng(0)
    left, right = _to_uint8(left, rng, 1.0), _to_uint8(right, rng, 1.0)
    uv = np.stack(np.meshgrid(x0 - np.arange(11.0, 15.0), np.linspace(40, 200, 20)), axis=-1).reshape(-1, 2)
    robust = StereoMatcher(_parallel_rig(), min_depth=1.0).match_detailed(left, right, uv)
    plain = StereoMatcher(_parallel_rig(), min_depth=1.0, support="box", robust=0).match_detailed(left, right, uv)
    err_robust, err_plain = np.abs(robust.disparity - d_bg), np.abs(plain.disparity - d_bg)
    # measured: median 0.011 px, 96 % matched; plain windows 0.35 px, 82 % matched; path agreement
    # 5.5 of 8 here, 8.0 in the background 40 px further left
    assert robust.matched.mean() > 0.9
    assert np.nanmedian(err_robust) < 0.05
    assert np.nanmedian(err_plain) > 0.15
    # the paths agree less next to the band than far from it
    far = StereoMatcher(_parallel_rig(), min_depth=1.0).match_detailed(left, right, uv - [40.0, 0.0])
    assert np.nanmean(robust.path_agreement) < np.nanmean(far.path_agreement)


def test_refinement_options_are_checked():
    rig = _parallel_rig()
    for name, value in (("robust", -1.0), ("max_vertical", -0.5), ("switch_margin", -0.1), ("lr_subpixel", 0.0)):
        with pytest.raises(ValueError, match=name):
            StereoMatcher(rig, **{name: value})
    res = StereoMatcher(rig, aggregation="none").match_detailed(np.zeros((HEIGHT, WIDTH), np.uint8),
                                                                np.zeros((HEIGHT, WIDTH), np.uint8), _POINTS[:2])
    assert res.path_agreement is None  # only the aggregation has paths
