"""The right image's network window (``Detector(right_window=True)``, the default): the network runs on the
right image only over the columns where a left candidate's partner can lie, and the result is the whole
image's, on the real shipped ONNX files."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from polenet import Detector, StereoRig
from polenet.data.synth.generate import render_pair
from polenet.data.synth.scene import random_rig, random_scene
from polenet.imageio import white_level
from polenet.runtime.detector import receptive_radius
from polenet.runtime.features import run_perception
from polenet.runtime.model import OnnxModel
from polenet.runtime.pole import partner_window
from polenet.spec import load_spec

STEREO_MODELS = ("stereo", "stereo-fast", "hand-tuned")


def distorted_rig(size=(641, 421)) -> StereoRig:
    """An odd-sized rig with visible distortion and a small rotation (no pooling grid divides its width)."""
    w, h = size
    K1 = np.array([[560.0, 0, w / 2 + 3.1], [0, 561.0, h / 2 - 2.4], [0, 0, 1]])
    K2 = np.array([[563.0, 0, w / 2 - 1.7], [0, 562.5, h / 2 + 1.9], [0, 0, 1]])
    D1 = np.array([0.06, -0.02, 3e-4, -2e-4, 0.0])
    D2 = np.array([-0.05, 0.015, -2e-4, 4e-4, 0.0])
    R = cv2.Rodrigues(np.array([0.002, -0.003, 0.002]))[0]
    T = -R @ np.array([0.15, 0.001, -0.002])
    return StereoRig(K1=K1, D1=D1, K2=K2, D2=D2, R=R, T=T, image_size=size)


@pytest.fixture(scope="module")
def scenes():
    spec = load_spec("mexican-concrete")
    rigs = [random_rig(np.random.default_rng(5), (768, 494)), distorted_rig(), random_rig(np.random.default_rng(6), (1001, 667))]
    out = []
    for k, rig in enumerate(rigs):
        scene = random_scene(300 + k, rig, spec)
        out.append((render_pair(scene), rig))
    return out


@pytest.mark.parametrize("name", STEREO_MODELS)
def test_the_window_gives_the_whole_images_result(scenes, name):
    windowed, whole = Detector.load(name), Detector.load(name, right_window=False)
    assert windowed.window_reach is not None and whole.window_reach is None
    widths = []
    real = windowed.model.session.run
    windowed.model.session.run = lambda *a, **k: widths.append(a[1]["image"].shape[2]) or real(*a, **k)
    narrower = 0
    for pair, rig in scenes:
        widths.clear()
        a = windowed.detect(pair.left, pair.right, rig=rig, keep_all=True).to_json()
        b = whole.detect(pair.left, pair.right, rig=rig, keep_all=True).to_json()
        assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)
        big = [x for x in widths if x > 8]  # (the classifier's runs take an 8x8 dummy)
        narrower += len(big) == 1 or (len(big) == 2 and big[1] < big[0])
    assert narrower >= 1  # the window was used: the right image run narrower than the left, or not at all


def test_a_pair_without_left_candidates_skips_the_right_network():
    rig = random_rig(np.random.default_rng(7), (768, 494))
    flat = np.full((494, 768, 3), 128, np.uint8)
    det = Detector.load("stereo-fast")
    calls = []
    real = det.model.session.run
    det.model.session.run = lambda *a, **k: calls.append(a[1]["image"].shape) or real(*a, **k)
    result = det.detect(flat, flat.copy(), rig=rig)
    assert result.poles == []
    assert [s for s in calls if s[1] > 8] == [(1, 247, 384, 3)]  # the left image alone (at max_side 384)


@pytest.mark.parametrize("name", ("stereo", "stereo-fast"))
def test_maps_inside_a_column_window_equal_the_whole_images(scenes, name):
    """The receptive radius and the pooling grid are what the graph has: beyond the reach from the
    window's sides the segment mask and the pole probability are the whole image's, bit for bit."""
    model = OnnxModel.load(name)
    reach, align, multiple = receptive_radius(model.metadata["perception_config"])
    pair, rig = scenes[2]  # 1001 px wide, cut to a width the PixelNet's stride divides
    image = np.ascontiguousarray(pair.right[:, :1001 // multiple * multiple])
    wl = white_level(image)
    whole = run_perception(model, [image], wl, maps=("segment_mask",))[0]
    x0 = 3 * align * 13  # a multiple of the grid
    x1 = x0 + align * 70
    part = run_perception(model, [image], wl, maps=("segment_mask",), columns=(x0, x1))[0]
    for key in ("segment_mask", "pole_prob"):
        assert np.array_equal(part[key][:, x0 + reach:x1 - reach], whole[key][:, x0 + reach:x1 - reach]), key
        assert not part[key][:, :x0].any() and not part[key][:, x1:].any()


def test_the_window_holds_the_right_views_pole(scenes):
    """Every pixel of the rendered pole in the right image lies in the window of its left box."""
    for pair, rig in scenes:
        for obj_id, obj in pair.scene.objects.items():
            if obj.category != "pole":
                continue
            left, right = pair.ids_left == obj_id, pair.ids_right == obj_id
            if left.sum() < 50 or right.sum() < 50:
                continue
            ys, xs = np.nonzero(left)
            window = partner_window([(xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)], rig)
            cols = np.flatnonzero(right.any(0))
            if window is not None:
                assert window[0] <= cols.min() and cols.max() < window[1]


def test_receptive_radius_of_unknown_graphs_is_none():
    assert receptive_radius(None) is None
    assert receptive_radius("not json") is None
    assert receptive_radius({"pixelnet": {"arch": "effnet"}}) is None
    reach, align, multiple = receptive_radius({"edges": {"steps": 2}, "lines": {"length": 31, "stride": 2},
                                               "pixelnet": {"dilations": [1, 2, 4, 8, 16], "stride": 2}})
    assert align == 4 and multiple == 2 and reach >= 2 * 33


def test_an_odd_width_under_a_strided_pixelnet_runs_whole(scenes):
    """641 px under `stereo`'s stride-2 PixelNet: no window gives the whole image's sampling, none is used."""
    pair, rig = scenes[1]
    det = Detector.load("stereo")
    shapes = []
    real = det.model.session.run
    det.model.session.run = lambda *a, **k: shapes.append(a[1]["image"].shape) or real(*a, **k)
    det.detect(pair.left, pair.right, rig=rig)
    assert all(s[2] == 641 for s in shapes if s[1] > 8)


def test_run_perception_refuses_an_empty_column_window():
    model = OnnxModel.load("hand-tuned")
    with pytest.raises(ValueError, match="hold no column"):
        run_perception(model, [np.zeros((40, 60, 3), np.uint8)], 255.0, columns=(50, 50))


def test_a_segment_in_the_windows_inexact_edge_that_may_be_a_partner_sends_the_image_whole():
    det = Detector.load("stereo-fast")
    reach = det.window_reach.reach
    labels = np.zeros((50, 400), np.int32)
    columns, window = (100, 300), (300, 500)  # working columns 100..300 at scale 0.5: the window 150..250
    labels[5:40, 110:120] = 1                 # in the left edge band (100..100+reach), inside the window's columns?
    stats = np.array([[110, 5, 10, 35, 350]])
    assert not det._crosses_window_edge(labels, stats, columns, window, 0.5)   # 110..120 < 150: no partner
    labels[5:40, 110:160] = 1                 # the same segment reaching into the partner window
    stats = np.array([[110, 5, 50, 35, 1750]])
    assert det._crosses_window_edge(labels, stats, columns, window, 0.5)
    labels[:] = 0
    labels[5:40, 100 + reach:250] = 1         # inside the exact part only
    stats = np.array([[100 + reach, 5, 150 - reach, 35, 35 * (150 - reach)]])
    assert not det._crosses_window_edge(labels, stats, columns, window, 0.5)
