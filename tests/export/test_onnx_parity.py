"""The real exported file in onnxruntime against torch: masks, features and scores."""
from __future__ import annotations

import json

import cv2
import numpy as np
import onnx
import pytest
import torch

from perception_images import pole_scene, real_photos, to_tensor
from polenet.export import PIXEL_OUTPUTS, InferenceGraph, graph_outputs
from polenet.export.parity import make_session, parity_report
from polenet.export.prune import line_stage_nodes
from polenet.runtime import features as rt


# trained_net, onnx_file (format 2) and onnx_file_all (format 1): tests/export/conftest.py


@pytest.fixture(params=["runtime", "all"], ids=["format2", "format1"])
def exported(request, onnx_file, onnx_file_all):
    """(maps, file) for each graph layout ``polenet export`` writes."""
    return request.param, (onnx_file if request.param == "runtime" else onnx_file_all)


def test_file_is_clean_with_metadata(onnx_file, trained_net):
    model = onnx.load(str(onnx_file))
    onnx.checker.check_model(model, full_check=True)
    assert any(o.domain in ("", "ai.onnx") and o.version == 18 for o in model.opset_import)
    meta = {p.key: p.value for p in model.metadata_props}
    for key in ("polenet_version", "learned_bounds", "feature_normalisation", "decision_threshold",
                "input_encoding", "training_config", "data_hash"):
        assert key in meta, key
    # the robot's layout: only what the detector reads
    assert meta["polenet_format"] == "2"
    assert [o.name for o in model.graph.output] == ["segment_mask", "scores"]
    assert json.loads(meta["learned_bounds"]) == pytest.approx(trained_net.colour_bounds())
    norm = json.loads(meta["feature_normalisation"])
    np.testing.assert_allclose(norm["mean"], trained_net.classifier.feature_mean.numpy(), rtol=1e-6)
    assert meta["data_hash"] == "sha256:test" and json.loads(meta["training_config"]) == {"lr": 0.01}
    dims = [d.dim_param for d in model.graph.input[0].type.tensor_type.shape.dim[:3]]
    assert dims == ["batch", "height", "width"]
    assert [p.name for p in onnx_file.parent.iterdir()] == ["model.onnx"]  # no temporary left behind
    # everything learned is inside: the MLP weights are initializers of the graph
    inits = {tuple(onnx.numpy_helper.to_array(t).shape) for t in model.graph.initializer}
    assert (10, 10) in inits or (10, 10) in {s[::-1] for s in inits}


def _images():
    photos = real_photos((385, 247))  # odd width: dynamic sizes
    return [("astronaut", photos[0]), ("coffee", photos[1]), ("pole scene", cv2.resize(pole_scene(), (385, 247)))]


@pytest.mark.parametrize("name,bgr", _images(), ids=[n for n, _ in _images()])
def test_pixel_masks_equal_torch(exported, trained_net, name, bgr):
    maps, path = exported
    sess = make_session(path)
    names = graph_outputs(trained_net, maps)[:-1]
    assert [o.name for o in sess.get_outputs()] == [*names, "scores"]
    assert names == (["segment_mask"] if maps == "runtime" else list(PIXEL_OUTPUTS))
    batch = np.stack([bgr, bgr[::-1]]).astype(np.float32)  # a "stereo pair" as one batch
    wl = np.array([255.0], np.float32)
    out = sess.run(names, {"image": batch, "white_level": wl, "features": np.zeros((0, 10), np.float32)})
    with torch.no_grad():
        ref = InferenceGraph(trained_net, maps)(torch.from_numpy(batch), torch.from_numpy(wl), torch.zeros(0, 10))
    for n, a, b in zip(names, out, ref):
        assert a.dtype == np.uint8 and a.shape == batch.shape[:3]
        assert (a != b.numpy()).mean() <= 1e-4, (n, int((a != b.numpy()).sum()))


def test_runtime_features_and_scores_equal_torch(exported, trained_net):
    """ORT masks -> NumPy features -> ORT scores equals torch hard mask -> torch features -> torch MLP."""
    sess = make_session(exported[1])
    checked = 0
    for _, bgr in _images():
        res = rt.run_perception(sess, [bgr], 255.0, top_k=trained_net.top_k, min_area=trained_net.min_area)[0]
        with torch.no_grad():
            hard = trained_net.pixel_forward(to_tensor(bgr), hard=True)["segment_mask"]
            labels, k = trained_net.label_segments(hard)
            feats, valid = trained_net.segment_features(hard, labels, k)
            scores = trained_net.classify(feats)
        n = int(valid.sum())
        assert len(res["features"]) == n
        np.testing.assert_allclose(res["features"], feats[0, :n].numpy(), atol=1e-4)
        np.testing.assert_allclose(res["scores"], scores[0, :n].numpy(), atol=1e-4)
        checked += n
    assert checked >= 10, checked


def test_16_bit_input(onnx_file, trained_net):
    bgr8 = cv2.resize(pole_scene(), (200, 150))
    bgr16 = bgr8.astype(np.uint16) * 257  # full 16-bit range: same colours
    sess = make_session(onnx_file)
    feed = lambda im, wl: {"image": im[None].astype(np.float32), "white_level": np.array([wl], np.float32),  # noqa: E731
                           "features": np.zeros((0, 10), np.float32)}
    m16 = sess.run(["segment_mask"], feed(bgr16, 65535.0))[0]
    m8 = sess.run(["segment_mask"], feed(bgr8, 255.0))[0]
    with torch.no_grad():
        ref = InferenceGraph(trained_net)(torch.from_numpy(bgr16[None].astype(np.float32)),
                                          torch.tensor([65535.0]), torch.zeros(0, 10))
    assert m16.any() and (m16 != ref[0].numpy()).mean() <= 1e-4
    assert (m16 != m8).mean() <= 1e-3  # 16-bit scaling reproduces the 8-bit result


def test_scores_path_alone(onnx_file, trained_net):
    sess = make_session(onnx_file)
    f = np.random.default_rng(3).normal(size=(50, 10)).astype(np.float32)
    got = sess.run(["scores"], {"image": np.zeros((1, 8, 8, 3), np.float32), "white_level": np.array([255.0], np.float32),
                                "features": f})[0]
    np.testing.assert_allclose(got, trained_net.classify(torch.from_numpy(f)).detach().numpy(), atol=1e-5)


def test_layouts_agree_bit_for_bit(onnx_file, onnx_file_all):
    """Format 2 computes the same segment_mask and scores as format 1, only without the other maps."""
    s2, s1 = make_session(onnx_file), make_session(onnx_file_all)
    inside = 0
    for _, bgr in _images():
        feed = {"image": np.stack([bgr, bgr[::-1]]).astype(np.float32), "white_level": np.array([255.0], np.float32),
                "features": np.random.default_rng(4).normal(size=(20, 10)).astype(np.float32)}
        m2, sc2 = s2.run(["segment_mask", "scores"], feed)
        m1, sc1 = s1.run(["segment_mask", "scores"], feed)
        assert np.array_equal(m2, m1) and np.array_equal(sc2, sc1)
        inside += int(m2.sum())
    assert inside > 1000  # the comparison saw segments (the pole scene has them, a photo may not)


def _conv_weight_shapes(model) -> dict[str, tuple | None]:
    """Node name -> shape of its weight initializer, for every Conv of the graph."""
    inits = {t.name: tuple(t.dims) for t in model.graph.initializer}
    return {n.name: inits.get(n.input[1]) for n in model.graph.node if n.op_type == "Conv"}


def test_format_2_has_no_line_stage(onnx_file, onnx_file_all, trained_net):
    """The robot's graph holds no node of the line stage: fewer nodes, no line-kernel convolution."""
    f2, f1 = onnx.load(str(onnx_file)), onnx.load(str(onnx_file_all))
    lines = line_stage_nodes(f1)
    assert len(lines) >= 10  # two kernel-bank Convs, block max, repeat, threshold, casts
    assert len(f2.graph.node) <= len(f1.graph.node) - len(lines), (len(f2.graph.node), len(f1.graph.node), len(lines))
    conv1, conv2 = _conv_weight_shapes(f1), _conv_weight_shapes(f2)
    line_banks = {conv1[n] for n in conv1 if n in lines}
    assert len(line_banks) == 2 and None not in line_banks  # the vertical and the horizontal kernel bank
    assert len(conv2) == len(conv1) - 2 and not line_banks & set(conv2.values()), (line_banks, conv2)
    report = parity_report(trained_net, onnx_file)  # `export --check` on a format-2 file compares what it has
    assert set(report) == {"segment_mask", "pixels", "scores_max_abs_diff"} and report["segment_mask"] == 0
