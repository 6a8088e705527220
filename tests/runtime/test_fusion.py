"""The stereo score (polenet.runtime.fusion): features, the Detector's use of it, its fit and its file."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from polenet import Detector, StereoRig
from polenet.errors import InputError
from polenet.runtime.demo import write_demo_pair
from polenet.runtime.fusion import BASE_FEATURES, FEATURES, StereoFusion
from polenet.runtime.model import OnnxModel
from polenet.train.fit_fusion import best_f1, fit_logistic


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> Path:
    return write_demo_pair(tmp_path_factory.mktemp("demo") / "pair")


def _pair(demo):
    return (cv2.imread(str(demo / "left.png")), cv2.imread(str(demo / "right.png")),
            StereoRig.load(demo / "calib.yaml"))


def test_fusion_validates_and_round_trips():
    f = StereoFusion((1.0, 0.0, 0.5, 1.0, -1.0), -0.5, 0.3)
    assert StereoFusion.from_metadata(f.to_json()) == f
    with pytest.raises(ValueError, match="weights"):
        StereoFusion((1.0, 2.0), 0.0, 0.3)
    with pytest.raises(ValueError, match="finite"):
        StereoFusion((float("nan"),) + (0.0,) * 4, 0.0, 0.3)
    with pytest.raises(ValueError, match="features"):
        StereoFusion.from_metadata({"features": ["colour"], "weights": [1.0], "bias": 0.0, "floor": 0.3})
    with pytest.raises(ValueError, match="features"):
        StereoFusion.from_metadata({"weights": [1.0], "bias": 0.0, "floor": 0.3})
    assert f.probability(np.zeros(len(FEATURES))) == pytest.approx(1 / (1 + np.exp(0.5)))
    # five weights are session 8's features; a fusion names what it uses and reads only those
    assert f.features == BASE_FEATURES and not f.uses_depth
    sub = StereoFusion.from_metadata({"features": ["depth_sides", "left_logit"], "weights": [2.0, 1.0],
                                      "bias": 0.0, "floor": 0.3})
    assert sub.uses_depth and StereoFusion.from_metadata(sub.to_json()) == sub
    x = np.zeros(len(FEATURES))
    x[FEATURES.index("left_logit")], x[FEATURES.index("depth_sides")] = 0.5, 1.0
    assert sub.probability(x) == pytest.approx(1 / (1 + np.exp(-2.5)))
    with pytest.raises(ValueError, match="FEATURES"):
        sub.probability(np.zeros(2))


def test_collected_features_are_the_pairs(demo):
    left, right, rig = _pair(demo)
    collector = StereoFusion((0.0,) * len(FEATURES), 0.0, 0.3)
    det = Detector.load("stereo", rig=rig, fusion=collector)
    res = det.detect(left, right, keep_all=True)
    measured = [c for c in res.candidates if c.features is not None]
    assert measured and all(c.score == pytest.approx(0.5) for c in measured)  # the collector's prior
    plain = Detector.load("stereo", rig=rig, fusion=None).detect(left, right, keep_all=True)
    raw = {tuple(c.bbox): c.score for c in plain.candidates}
    pole = max(measured, key=lambda c: c.features[0])
    f = dict(zip(FEATURES, pole.features))
    # the demo pole: the left segment's logit, a right partner, verified, radii within 10 %
    assert 1 / (1 + np.exp(-f["left_logit"])) == pytest.approx(raw[tuple(pole.bbox)], abs=1e-4)
    assert f["partner"] == 1 and f["partner_logit"] > 0 and f["verified"] == 1
    assert 0 <= f["radius_disagreement"] <= 0.1
    # the demo pole stands against the sky: nothing beside it to correlate, no depth step (not a zero one)
    assert f["depth_sides"] == 0 and f["depth_step_min"] == 0 == f["depth_step_max"]
    # a fusion without the depth features does not measure them
    legacy = Detector.load("stereo", rig=rig, fusion=StereoFusion((0.0,) * len(BASE_FEATURES), 0.0, 0.3))
    lf = [c.features for c in legacy.detect(left, right, keep_all=True).candidates if c.features is not None]
    assert lf and all(v[FEATURES.index("depth_sides")] == 0 for v in lf)
    # a photo (no right image) never uses the stereo score
    mono = det.detect(left, None, keep_all=True)
    assert all(c.features is None for c in mono.candidates)


def test_the_stereo_score_decides_and_is_listed(demo):
    left, right, rig = _pair(demo)
    reject = Detector.load("stereo", rig=rig, fusion=StereoFusion((0.0,) * len(FEATURES), -50.0, 0.3))
    assert reject.detect(left, right).poles == []
    accept = Detector.load("stereo", rig=rig, fusion=StereoFusion((0.0, 0.0, 0.0, 40.0, 0.0), -20.0, 0.3))
    res = accept.detect(left, right)
    assert res.poles and all(p.score >= accept.threshold for p in res.poles)  # INTERFACE.md
    scores = [p.score for p in res.poles]
    assert scores == sorted(scores, reverse=True)
    assert res.poles[0].position is not None  # the verified pole keeps its 3D


def test_model_metadata_carries_the_fusion(demo, tmp_path):
    pytest.importorskip("onnx")
    from polenet.train.fit_fusion import write_model

    left, right, rig = _pair(demo)
    src = OnnxModel.load("stereo")
    fusion = StereoFusion((0.0,) * len(FEATURES), -50.0, 0.3)
    out = tmp_path / "fused.onnx"
    write_model(Path(src.path), out, fusion, {"data": ["test"]})
    det = Detector.load(str(out), rig=rig)
    assert det.fusion == fusion and det.verify_threshold == det.threshold
    assert det.detect(left, right).poles == []
    assert det.detect(left, None).poles  # photos keep the segment score
    assert Detector.load(str(out), rig=rig, fusion=None).detect(left, right).poles
    # unreadable metadata: one clear error naming the file
    import onnx

    m = onnx.load(str(out))
    for p in m.metadata_props:
        if p.key == "stereo_fusion":
            p.value = '{"features": ["x"], "weights": [1], "bias": 0, "floor": 0.3}'
    bad = tmp_path / "bad.onnx"
    onnx.save_model(m, str(bad))
    with pytest.raises(InputError, match="bad.onnx.*stereo_fusion"):
        Detector.load(str(bad))


def test_fit_logistic_recovers_a_known_model():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(4000, 3))
    w_true, b_true = np.array([2.0, -1.0, 0.5]), -0.7
    y = (rng.random(4000) < 1 / (1 + np.exp(-(x @ w_true + b_true)))).astype(float)
    w, b = fit_logistic(x, y, l2=1e-6)
    assert np.allclose(w, w_true, atol=0.2) and b == pytest.approx(b_true, abs=0.15)


def test_best_f1_counts_poles_without_candidates():
    prob, y = np.array([0.9, 0.8, 0.4, 0.2]), np.array([1.0, 1.0, 0.0, 0.0])
    t, f1 = best_f1(prob, y, n_gt=3)  # a third pole has no candidate at all
    assert t == pytest.approx(0.8) and f1 == pytest.approx(2 * 2 / (2 + 0 + 3))


def test_detect_cli_no_stereo_score_gives_the_segment_score(demo, tmp_path):
    import json

    from polenet.cli.main import main

    left, right, rig = _pair(demo)
    plain = Detector.load("stereo", rig=rig, fusion=None).detect(left, right).poles[0].score
    fused = Detector.load("stereo", rig=rig).detect(left, right).poles[0].score
    assert fused != pytest.approx(plain, abs=1e-6)  # the shipped model stores a stereo score
    scores = {}
    for flag in ([], ["--no-stereo-score"]):
        out = tmp_path / ("plain" if flag else "fused")
        assert main(["detect", str(demo), "--out-dir", str(out)] + flag) == 0
        scores[bool(flag)] = json.loads((out / f"{demo.name}.json").read_text())["poles"][0]["score"]
    assert scores[True] == pytest.approx(plain) and scores[False] == pytest.approx(fused)


def test_fit_fusion_bad_input_is_one_line(tmp_path, capsys):
    from polenet.train.fit_fusion import main

    out = tmp_path / "x.onnx"
    assert main(["stereo", "--data", str(tmp_path / "none"), "--out", str(out)]) == 2
    assert "dataset folder does not exist" in capsys.readouterr().out
    assert main([str(tmp_path / "missing.onnx"), "--data", str(tmp_path), "--out", str(out)]) == 2
    assert "missing.onnx" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["stereo", "--data", str(tmp_path), "--out", str(out), "--floor", "1.5"])
    assert "--floor must be in [0, 1)" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["stereo", "--data", str(tmp_path), "--out", str(out), "--features", "left_logit,colour"])
    assert "--features must be distinct names" in capsys.readouterr().err
    assert not out.exists()  # nothing half-written


def test_fit_fusion_end_to_end_on_rendered_pairs(tmp_path, capsys):
    """Render labelled pairs, fit, write: the new file carries a stereo score the Detector reads, its
    graph and every other metadata entry are the source's, and the fit is recorded."""
    onnx = pytest.importorskip("onnx")
    from polenet.data.synth.generate import generate_dataset
    from polenet.train.fit_fusion import main

    data = tmp_path / "pairs"
    generate_dataset(data, 4, seed=11, workers=1, progress=False)
    out = tmp_path / "fused.onnx"
    assert main(["stereo", "--data", str(data), "--out", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    src, new = OnnxModel.load("stereo"), OnnxModel.load(str(out))
    fusion = StereoFusion.from_metadata(new.metadata["stereo_fusion"])
    assert fusion.floor == 0.3 and any(w != 0 for w in fusion.weights)
    fit = new.metadata["stereo_fusion_fit"]
    assert fit["source_sha256"] == src.sha256 and fit["candidates"] >= fit["positives"] >= 1
    same = {k: v for k, v in src.metadata.items() if not k.startswith("stereo_fusion")}
    assert {k: v for k, v in new.metadata.items() if not k.startswith("stereo_fusion")} == same
    a, b = onnx.load(str(Path(src.path))), onnx.load(str(out))
    assert a.graph.SerializeToString() == b.graph.SerializeToString()
    assert fusion.features == BASE_FEATURES  # the default fit: the shipped files' five features
    # --features all adds the depth step's three, which the file then names and the Detector measures
    deep = tmp_path / "deep.onnx"
    assert main(["stereo", "--data", str(data), "--out", str(deep), "--features", "all"]) == 0
    d = StereoFusion.from_metadata(OnnxModel.load(str(deep)).metadata["stereo_fusion"])
    assert d.features == FEATURES and d.uses_depth and Detector.load(str(deep)).fusion == d


def test_unmeasured_candidates_share_the_stereo_scale(demo):
    """Candidates under the floor (never listed) are scored by the same model, without partner or 3D."""
    left, right, rig = _pair(demo)
    fusion = StereoFusion((2.0, 0.0, 0.0, 0.0, 0.5), -0.3, 0.5)
    res = Detector.load("stereo", rig=rig, fusion=fusion).detect(left, right, keep_all=True)
    raw = {tuple(c.bbox): c.score for c in Detector.load("stereo", rig=rig, fusion=None)
           .detect(left, right, keep_all=True).candidates}
    below = [c for c in res.candidates if c.features is None]
    assert below and all(raw[tuple(c.bbox)] < 0.5 for c in below)
    for c in below:
        z = 2.0 * np.log(raw[tuple(c.bbox)] / (1 - raw[tuple(c.bbox)])) + 0.5 * 1.0 - 0.3
        assert c.score == pytest.approx(1 / (1 + np.exp(-z)), abs=1e-6)
