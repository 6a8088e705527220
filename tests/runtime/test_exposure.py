"""Exposure normalisation of the network's input (polenet.runtime.exposure, polenet.train.set_exposure)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from polenet import Detector, StereoRig
from polenet.errors import InputError
from polenet.runtime.demo import write_demo_pair
from polenet.runtime.exposure import Exposure, median_luminance
from polenet.runtime.features import run_perception
from polenet.runtime.model import OnnxModel


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> Path:
    return write_demo_pair(tmp_path_factory.mktemp("demo") / "pair")


def test_gain_rule_and_round_trip():
    grey = np.full((40, 60, 3), 64, np.uint8)
    assert median_luminance([grey, grey], 255.0) == pytest.approx(64 / 255)
    assert Exposure(0.5, 1.0).gain(grey, 255.0) == pytest.approx(0.5 / (64 / 255))
    assert Exposure(0.5, 0.5).gain(grey, 255.0) == pytest.approx((0.5 / (64 / 255)) ** 0.5)
    assert Exposure(0.5, 0.0).gain(grey, 255.0) == 1.0
    # 16-bit data of one scene (raw 10-bit, full 16-bit range): the 8-bit image's gain exactly
    noisy = np.random.default_rng(0).integers(0, 256, (40, 60, 3)).astype(np.uint8)
    g8 = Exposure(0.5, 1.0).gain(noisy, 255.0)
    assert Exposure(0.5, 1.0).gain(noisy.astype(np.uint16) * 257, 65535.0) == pytest.approx(g8, rel=1e-6)
    assert Exposure(0.5, 1.0).gain(grey.astype(np.uint16) * 4, 1023.0) == pytest.approx(0.5 / (256 / 1023))
    # bounded; a black image gets the largest gain, not a division by zero
    assert Exposure(0.5, 1.0, 0.5, 2.0).gain(np.zeros_like(grey), 255.0) == 2.0
    assert Exposure(0.01, 1.0, 0.5, 2.0).gain(grey, 255.0) == 0.5
    e = Exposure(0.51, 0.5)
    assert Exposure.from_metadata(e.to_json()) == e
    for bad in ({"power": 1}, {"target": 0.5, "colour": 1}, [1, 2]):
        with pytest.raises(ValueError):
            Exposure.from_metadata(bad)
    for args in ((0.0, 1.0), (0.5, 1.5), (0.5, 1.0, 2.0, 4.0), (float("nan"), 1.0)):
        with pytest.raises(ValueError):
            Exposure(*args)


def test_gain_is_the_scaled_image_through_the_graph(demo):
    model = OnnxModel.load("stereo")
    left = cv2.imread(str(demo / "left.png"))
    dark = (left // 2).astype(np.uint8)
    a = run_perception(model, [dark], 255.0, gain=2.0)[0]
    b = run_perception(model, [np.minimum(dark.astype(np.float32) * 2.0, 255.0)], 255.0)[0]
    assert np.array_equal(a["segment_mask"], b["segment_mask"]) and np.allclose(a["scores"], b["scores"])
    with pytest.raises(ValueError, match="gain"):
        run_perception(model, [dark], 255.0, gain=0.0)


def test_detector_reads_the_models_exposure_and_a_dark_pair_is_found(demo, tmp_path, capsys):
    pytest.importorskip("onnx")
    from polenet.train.set_exposure import main

    left, right = cv2.imread(str(demo / "left.png")), cv2.imread(str(demo / "right.png"))
    rig = StereoRig.load(demo / "calib.yaml")
    out = tmp_path / "exp.onnx"
    assert main(["stereo", "--target", "0.5", "--power", "1", "--out", str(out)]) == 0
    det = Detector.load(str(out), rig=rig)
    assert det.exposure == Exposure(0.5, 1.0)
    assert Detector.load(str(out), rig=rig, exposure=None).exposure is None
    # a pair a sixth as bright: normalised, the network sees about the original again, and the pole's
    # masks (so its diameter) are the bright pair's (without it the shipped network gives 0.37 m here)
    bright = det.detect(left, right).poles[0].diameter
    seen = det.detect(left // 6, right // 6)
    assert seen.poles and seen.poles[0].diameter == pytest.approx(bright, abs=0.01)
    # --off removes it again; the graph is never touched
    plain = tmp_path / "plain.onnx"
    assert main([str(out), "--off", "--out", str(plain)]) == 0
    assert "exposure" not in OnnxModel.load(str(plain)).metadata
    import onnx

    assert onnx.load(str(plain)).graph.SerializeToString() == onnx.load(str(out)).graph.SerializeToString()
    capsys.readouterr()
    with pytest.raises(SystemExit):
        main(["stereo", "--out", str(tmp_path / "x.onnx")])
    with pytest.raises(SystemExit):
        main(["stereo", "--target", "1.5", "--out", str(tmp_path / "x.onnx")])
    assert main([str(tmp_path / "missing.onnx"), "--off", "--out", str(tmp_path / "x.onnx")]) == 2
    assert "missing.onnx" in capsys.readouterr().out and not (tmp_path / "x.onnx").exists()


def test_unreadable_exposure_metadata_is_an_input_error(tmp_path):
    pytest.importorskip("onnx")
    from polenet.export.metadata import rewrite_metadata

    src = OnnxModel.load("stereo")
    bad = tmp_path / "bad.onnx"
    rewrite_metadata(src.path, bad, {"exposure": '{"target": 7}'})
    with pytest.raises(InputError, match="exposure"):
        Detector.load(str(bad))
