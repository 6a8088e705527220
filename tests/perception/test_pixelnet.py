"""The learned per-pixel front end: shapes, gradients, its place in the pipeline, and ONNX parity."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from polenet.perception.model import PolePerception
from polenet.perception.pixelnet import PixelNet, pixel_features

PIXELNET = {"channels": 4, "dilations": [1, 2], "stride": 2}
UNET = {"arch": "unet", "widths": [4, 6, 8], "stride": 2}


def test_shapes_and_odd_sizes():
    net = PixelNet(**PIXELNET)
    for h, w in ((32, 48), (33, 47)):
        assert net(torch.rand(2, 3, h, w)).shape == (2, 1, h, w)
    assert pixel_features(torch.rand(1, 3, 10, 12)).shape == (1, 5, 10, 12)


def test_rejects_bad_input():
    with pytest.raises(ValueError, match="RGB"):
        pixel_features(torch.rand(1, 4, 8, 8))
    with pytest.raises(ValueError, match="stride"):
        PixelNet(stride=0)


def test_gradcheck_float64():
    net = PixelNet(**PIXELNET).double()
    x = torch.rand(1, 3, 12, 14, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: net(t), (x,), eps=1e-6, atol=1e-5)


def test_front_end_gates_the_colour_window_and_passes_gradients():
    cfg = {"pixelnet": PIXELNET}
    net = PolePerception.from_config(cfg)
    assert PolePerception.from_config(net.config()).pixelnet is not None  # config round trip
    x = torch.rand(1, 3, 40, 56)
    with torch.no_grad():
        net.pixelnet.body[-1].bias.fill_(-50.0)  # "no pole anywhere"
    assert net.pixel_forward(x, hard=True)["colour"].sum() == 0
    with torch.no_grad():
        net.pixelnet.body[-1].bias.fill_(0.3)
    soft = net.pixel_forward(x, hard=False)["colour"]
    soft.sum().backward()
    assert net.pixelnet.body[0].weight.grad.abs().sum() > 0
    assert net.colour.sat_high.grad is not None


def test_bad_config():
    with pytest.raises(ValueError, match="pixelnet"):
        PolePerception.from_config({"pixelnet": 3})


@pytest.mark.parametrize("cfg, size", [(PIXELNET, (128, 128)), (UNET, (127, 125))], ids=["dilated", "unet-odd-size"])
def test_onnx_parity_with_front_end(tmp_path, cfg, size):
    pytest.importorskip("onnx")
    from polenet.export.onnx_export import export_model
    from polenet.export.parity import parity_report

    skdata = pytest.importorskip("skimage.data")
    torch.manual_seed(0)
    net = PolePerception.from_config({"pixelnet": cfg}).eval()
    path = export_model(net, tmp_path / "m.onnx")
    img = np.ascontiguousarray(skdata.astronaut()[::4, ::4, ::-1])[:size[0], :size[1]]  # real photo, BGR
    report = parity_report(net, path, images=[img])
    # hard masks: a pixel may flip only where the logit is within float error of 0 (the default export,
    # format 2, outputs segment_mask: the PixelNet-gated colour window AND NOT edges)
    assert report["segment_mask"] <= report["pixels"] * 1e-3, report
    assert report["scores_max_abs_diff"] < 1e-4


# -- the PixelNet threshold and the pixel_score feature ----------------------------------------------
def test_threshold_moves_the_hard_and_soft_forms_together():
    net = PolePerception.from_config({"pixelnet": PIXELNET})
    x = torch.rand(1, 3, 40, 56)
    with torch.no_grad():
        logit = net.pixelnet(x)
    net.pixelnet.threshold = float(logit.median())
    hard = net.pixelnet.probability(logit, hard=True)
    assert abs(float(hard.mean()) - 0.5) < 0.05  # half the pixels above their median
    soft = net.pixelnet.probability(logit)
    assert torch.equal(soft > 0.5, hard > 0.5)
    rebuilt = PolePerception.from_config(net.config())  # the threshold is part of the config
    assert rebuilt.pixelnet.threshold == net.pixelnet.threshold


def test_pixel_score_is_the_mean_probability_inside_each_segment():
    torch.manual_seed(0)
    net = PolePerception.from_config({"pixelnet": PIXELNET, "classifier": {"pixel_score": True},
                                      "segments": {"min_area": 5}})
    assert net.classifier.n_features == 11
    x = torch.rand(1, 3, 48, 64)
    px = net.pixel_forward(x, hard=True)
    assert "pole_prob" in px
    mask = torch.zeros(1, 1, 48, 64)
    mask[..., 5:40, 10:20] = 1
    mask[..., 10:20, 40:60] = 1
    labels, k = net.label_segments(mask)
    feats, valid = net.segment_features(mask, labels, k, px["pole_prob"])
    assert feats.shape == (1, k, 11) and int(valid.sum()) == 2
    for s in (1, 2):
        inside = labels[0] == s
        assert float(feats[0, s - 1, 10]) == pytest.approx(float(px["pole_prob"][0, 0][inside].mean()), abs=1e-6)
    with pytest.raises(ValueError, match="pole_prob"):
        net.segment_features(mask, labels, k)
    # gradients reach the PixelNet through the feature
    soft = net.pixel_forward(x)
    f, _ = net.segment_features(mask, labels, k, soft["pole_prob"])
    f[..., 10].sum().backward()
    assert net.pixelnet.body[0].weight.grad.abs().sum() > 0


def test_pixel_score_needs_a_pixelnet():
    with pytest.raises(ValueError, match="pixel_score"):
        PolePerception.from_config({"classifier": {"pixel_score": True}})


@pytest.fixture(scope="module")
def pixel_score_onnx(tmp_path_factory):
    """A pixel_score model and its exported file (one export for the tests below)."""
    pytest.importorskip("onnx")
    from polenet.export.onnx_export import export_model

    torch.manual_seed(0)
    net = PolePerception.from_config({"pixelnet": PIXELNET, "classifier": {"pixel_score": True},
                                      "colour": {"hue_low": 0.0, "hue_high": 6.28}, "segments": {"min_area": 10}})
    with torch.no_grad():
        net.pixelnet.body[-1].bias.fill_(0.5)
    net.eval()
    return net, export_model(net, tmp_path_factory.mktemp("pixel_score") / "m.onnx")


def test_onnx_pixel_score_model_runs_in_the_runtime(pixel_score_onnx):
    """Exported with pole_prob: the runtime's 11 features equal torch's, the scores the MLP's."""
    import onnxruntime as ort

    from polenet.export.parity import parity_report
    from polenet.runtime.features import run_perception
    from polenet.runtime.model import OnnxModel

    skdata = pytest.importorskip("skimage.data")
    net, path = pixel_score_onnx
    model = OnnxModel.load(path)
    assert model.metadata["feature_names"][-1] == "pixel_score" and "pole_prob" in model.output_names()
    assert model.format == "2" and model.output_names() == ["segment_mask", "pole_prob", "scores"]
    img = np.ascontiguousarray(skdata.astronaut()[::4, ::4, ::-1])
    report = parity_report(net, path, images=[img])
    assert report["pole_prob_max_abs_diff"] < 1e-4 and report["scores_max_abs_diff"] < 1e-4
    out = run_perception(model.session, [img], 255.0, net.top_k, net.min_area)[0]
    assert out["features"].shape[1] == 11 and len(out["features"]) > 0
    rgb = torch.from_numpy(img[..., ::-1].astype(np.float32) / 255).permute(2, 0, 1)[None]
    with torch.no_grad():
        px = net.pixel_forward(rgb, hard=True)
        labels = torch.from_numpy(out["labels"].astype(np.int64))[None]
        ref, valid = net.segment_features(px["segment_mask"], labels, len(out["stats"]), px["pole_prob"])
        scores = net.classify(ref[valid])
    np.testing.assert_allclose(out["features"][:, 10], ref[valid][:, 10].numpy(), atol=1e-4)
    np.testing.assert_allclose(out["scores"], scores.numpy(), atol=1e-3)
    assert isinstance(model.session, ort.InferenceSession)


def test_runtime_refuses_a_pixel_score_model_without_pole_prob(pixel_score_onnx, tmp_path):
    """An 11-feature graph whose pole_prob output was cut off is refused with one clear error."""
    onnx = pytest.importorskip("onnx")
    from polenet.errors import InputError
    from polenet.runtime.model import OnnxModel

    _, path = pixel_score_onnx
    model = onnx.load(str(path))
    keep = [o for o in model.graph.output if o.name != "pole_prob"]
    del model.graph.output[:]
    model.graph.output.extend(keep)
    cut = tmp_path / "cut.onnx"
    onnx.save(model, str(cut))
    with pytest.raises(InputError, match="pixel_score feature but has no pole_prob output"):
        OnnxModel.load(cut)


# -- the U-Net variant (arch "unet"; its ONNX parity is test_onnx_parity_with_front_end's) -------------


def test_unet_shapes_odd_sizes_and_config_round_trip():
    net = PixelNet(**UNET)
    for h, w in ((32, 48), (33, 47), (17, 9)):
        assert net(torch.rand(2, 3, h, w)).shape == (2, 1, h, w)
    again = PolePerception.from_config({"pixelnet": net.config()}).pixelnet
    assert again.arch == "unet" and again.widths == (4, 6, 8)
    assert "arch" not in PixelNet(**PIXELNET).config()  # older files' config unchanged
    with pytest.raises(ValueError, match="arch"):
        PixelNet(arch="resnet")
    with pytest.raises(ValueError, match="widths"):
        PixelNet(arch="unet", widths=[8])


def test_unet_gradcheck_float64():
    torch.manual_seed(0)
    net = PixelNet(**UNET).double()
    x = torch.rand(1, 3, 11, 13, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: net(t), (x,), eps=1e-6, atol=1e-5)


def test_unet_sees_farther_than_the_dilated_net():
    # which input pixels the centre's logit depends on (its gradient's support), with weights that
    # keep every ReLU alive: the U-Net's coarse levels reach the whole 129 px image, the two-layer
    # dilated net only its receptive field (1 + 2 * (1 + 2) = 7 cells at stride 2: 14 px)
    def support(cfg):
        torch.manual_seed(0)
        net = PixelNet(**cfg).eval()  # eval: batch norm is a per-pixel affine map, as exported
        for m in net.modules():
            if isinstance(m, torch.nn.Conv2d):
                torch.nn.init.normal_(m.weight, std=0.3)
            if isinstance(m, (torch.nn.Conv2d, torch.nn.BatchNorm2d)) and m.bias is not None:
                torch.nn.init.constant_(m.bias, 0.1)
        x = torch.rand(1, 3, 129, 129, requires_grad=True)
        net(x)[0, 0, 64, 64].backward()
        rows = torch.nonzero(x.grad.abs().sum((0, 1)).sum(1))
        return int(rows.max() - rows.min() + 1)

    assert support(dict(UNET, widths=[4, 4, 4, 4])) == 129
    assert support(PIXELNET) <= 16

