"""The runtime: Detector and `polenet detect` on the real shipped ONNX models and the bundled demo pair."""
from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from polenet import Detector, StereoRig
from polenet.cli.main import main
from polenet.runtime.demo import write_demo_pair
from polenet.runtime.model import SHIPPED_MODELS, OnnxModel


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> Path:
    return write_demo_pair(tmp_path_factory.mktemp("demo") / "pair")


def _finite_or_null(doc) -> None:
    """Every number in the document is finite (NaN/inf never reach JSON)."""
    if isinstance(doc, dict):
        for v in doc.values():
            _finite_or_null(v)
    elif isinstance(doc, list):
        for v in doc:
            _finite_or_null(v)
    elif isinstance(doc, float):
        assert math.isfinite(doc)


@pytest.mark.parametrize("name", SHIPPED_MODELS)
def test_each_shipped_model_loads_and_runs(demo, name):
    det = Detector.load(name, rig=StereoRig.load(demo / "calib.yaml"))
    left, right = cv2.imread(str(demo / "left.png")), cv2.imread(str(demo / "right.png"))
    result = det.detect(left, right, keep_all=True)
    doc = result.to_json()
    json.dumps(doc, allow_nan=False)
    assert doc["image_size"] == [left.shape[1], left.shape[0]]
    assert doc["model"]["name"] == name and len(doc["model"]["sha256"]) == 64
    scores = [p["score"] for p in doc["poles"]]
    assert scores == sorted(scores, reverse=True)
    assert all(det.threshold <= s <= 1 for s in scores)
    assert all(0 <= c.score <= 1 for c in result.candidates)
    for arm in doc["crossarms"]:
        assert 0 <= arm["pole"] < len(doc["poles"])


@pytest.mark.parametrize("name", SHIPPED_MODELS)
def test_shipped_models_compute_only_what_the_runtime_reads(name):
    """Graph format 2: segment_mask (+ pole_prob for pixel_score models) and scores, no line stage."""
    from polenet.runtime.model import OnnxModel

    model = OnnxModel.load(name)
    prob = ["pole_prob"] if len(model.metadata["feature_names"]) == 11 else []
    # the photos model's second stage, with its box deltas where the ranker regresses boxes
    stored = model.metadata.get("ranker") or {}
    ranker = ["ranker_scores"] + (["ranker_boxes"] if stored.get("regress") else []) if stored else []
    assert model.format == "2" and model.output_names() == ["segment_mask", *prob, "scores", *ranker]
    onnx = pytest.importorskip("onnx")
    graph = onnx.load(str(model.path)).graph
    inits = {t.name: tuple(t.dims) for t in graph.initializer}
    # the line stage's two kernel banks are (angles, 1, 15, K) and (angles, 1, K, 15) convolutions
    line_banks = [n.name for n in graph.node if n.op_type == "Conv" and 15 in inits.get(n.input[1], ())[2:]]
    assert not line_banks


def test_stereo_model_measures_the_demo_pole(demo):
    """The shipped model on the demo scene: the target pole found, its 3D within tolerance of the truth."""
    truth = json.loads((demo / "truth.json").read_text())
    pole_t = next(p for p in truth["poles"] if p["target"])
    rig = StereoRig.load(demo / "calib.yaml")
    det = Detector.load("stereo", rig=rig)
    doc = det.detect(cv2.imread(str(demo / "left.png")), cv2.imread(str(demo / "right.png"))).to_json()
    assert doc["poles"], "no pole found in the demo pair"
    base, top = np.array(pole_t["base"]), np.array(pole_t["top"])
    axis_t = (top - base) / np.linalg.norm(top - base)

    def dist_to_axis(p):
        d = np.asarray(p) - base
        return float(np.linalg.norm(d - d.dot(axis_t) * axis_t))

    measured = [p for p in doc["poles"] if p["position"] is not None]
    assert measured, "no pole measured in 3D"
    best = min(measured, key=lambda p: dist_to_axis(p["position"]))
    z = best["position"][2]
    bound = z * z * 0.25 / (rig.focal_px * rig.baseline)
    assert dist_to_axis(best["position"]) < max(0.05, 6 * bound)
    assert np.dot(best["axis"], axis_t) > math.cos(math.radians(2.0))
    assert best["axis"][1] < 0  # points up
    if best["diameter"] is not None:
        v = best["position"][1]
        # truth radius at the measured height, linear taper between base and top
        s = np.clip((v - base[1]) / (top[1] - base[1]), 0, 1)
        d_t = 2 * (pole_t["radius_bottom_m"] + s * (pole_t["radius_top_m"] - pole_t["radius_bottom_m"]))
        assert abs(best["diameter"] - d_t) < 0.03
        # its first-order sigma from sigma_px edge noise (extra field): millimetres at these ranges
        assert 1e-4 < best["diameter_sigma"] < 0.02


def test_single_photo_gives_2d_only(demo):
    det = Detector.load("stereo")
    doc = det.detect(cv2.imread(str(demo / "left.png"))).to_json()
    for p in doc["poles"]:
        assert p["right"] is None and p["position"] is None and p["diameter"] is None and p["axis"] is None


def test_16bit_input_equals_8bit(demo):
    left8 = cv2.imread(str(demo / "left.png"))
    left16 = left8.astype(np.uint16) * 257  # the same picture at full 16-bit range (white level 65535)
    det = Detector.load("stereo")
    a = det.detect(left8, keep_all=True)
    b = det.detect(left16, keep_all=True)
    assert [c.bbox for c in a.candidates] == [c.bbox for c in b.candidates]
    np.testing.assert_allclose([c.score for c in a.candidates], [c.score for c in b.candidates], atol=1e-4)


def test_cli_batch_reports_the_bad_pair_and_writes_the_others(demo, tmp_path, capsys):
    good = tmp_path / "good"
    shutil.copytree(demo, good)
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "left.png").write_bytes(b"not a png")
    single = tmp_path / "single"
    single.mkdir()
    shutil.copy(demo / "left.png", single / "left.png")
    out = tmp_path / "out"
    rc = main(["detect", str(good), str(bad), str(single), "--out-dir", str(out), "--overlay"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len([e for e in err if e.startswith("polenet: error:")]) == 1
    assert "bad" in err[-1] and "left.png" in err[-1]
    doc = json.loads((out / "good.json").read_text())
    assert doc["poles"] and doc["poles"][0]["position"] is not None
    single_doc = json.loads((out / "single.json").read_text())
    assert all(p["position"] is None for p in single_doc["poles"])
    assert cv2.imread(str(out / "good.png")) is not None
    assert not (out / "bad.json").exists()


def test_cli_default_output_is_pair_folder(demo, tmp_path):
    pair = tmp_path / "pair"
    shutil.copytree(demo, pair)
    assert main(["detect", str(pair)]) == 0
    assert json.loads((pair / "detections.json").read_text())["polenet_version"]


def test_cli_left_right_json(demo, tmp_path, capsys):
    out = tmp_path / "r.json"
    rc = main(["detect", "--left", str(demo / "left.png"), "--right", str(demo / "right.png"),
               "--calib", str(demo / "calib.yaml"), "--json", str(out)])
    assert rc == 0
    assert json.loads(out.read_text())["image_size"]
    rc = main(["detect", "--left", str(demo / "left.png")])
    doc = json.loads(capsys.readouterr().out)
    assert rc == 0 and "poles" in doc
    # --left with --out-dir: OUT_DIR/<left image name>.json, the overlay beside it (it was ignored before)
    rc = main(["detect", "--left", str(demo / "left.png"), "--out-dir", str(tmp_path / "o"), "--overlay"])
    assert rc == 0 and json.loads((tmp_path / "o" / "left.json").read_text())["image_size"]
    assert cv2.imread(str(tmp_path / "o" / "left.png")) is not None
    capsys.readouterr()
    for bad, says in ((["--overlay"], "needs --json or --out-dir"), (["--json", str(out), "--out-dir", "x"], "not both")):
        assert main(["detect", "--left", str(demo / "left.png")] + bad) == 2
        err = capsys.readouterr().err
        assert says in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("case", ["size", "calib", "model", "spec"])
def test_cli_bad_input_one_line_exit_2(demo, tmp_path, capsys, case):
    pair = tmp_path / "pair"
    shutil.copytree(demo, pair)
    args = ["detect", str(pair)]
    if case == "size":
        img = cv2.imread(str(pair / "right.png"))
        cv2.imwrite(str(pair / "right.png"), img[:-10])
        expect = "right.png"
    elif case == "calib":
        rig = StereoRig.load(pair / "calib.yaml")
        StereoRig(rig.K1, rig.D1, rig.K2, rig.D2, rig.R, rig.T, (640, 480)).save(pair / "calib.yaml")
        expect = "640x480"
    elif case == "model":
        (tmp_path / "m.onnx").write_bytes(b"\x08\x01garbage" * 10)
        args += ["--model", str(tmp_path / "m.onnx")]
        expect = "m.onnx"
    else:
        (tmp_path / "s.yaml").write_text("pole: {diameter_min_m: 0.5, diameter_max_m: 0.1}\n")
        args += ["--pole-spec", str(tmp_path / "s.yaml")]
        expect = "s.yaml"
    rc = main(args)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("polenet: error:") and expect in err[0], err


def test_runtime_runs_without_torch(demo):
    code = f"""
import sys
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in ('torch', 'kornia', 'lightning', 'pytorch_lightning', 'onnx'):
            raise ImportError('blocked ' + name)
sys.meta_path.insert(0, Block())
import cv2
from polenet import Detector, StereoRig
from polenet.stereo import match_points, triangulate
rig = StereoRig.load({str(demo / 'calib.yaml')!r})
det = Detector.load(rig=rig)
res = det.detect(cv2.imread({str(demo / 'left.png')!r}), cv2.imread({str(demo / 'right.png')!r}))
assert res.to_json()['poles']
from polenet.cli.main import main
sys.exit(main(['detect', '--left', {str(demo / 'left.png')!r}, '--json', {str(demo.parent / 'nt.json')!r}]))
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_stereo_verification_admits_a_low_scoring_pole(demo):
    """Under the decision threshold but above verify_threshold, a segment is a pole only when its stereo
    measurement confirms it (paired, measured, diameter in the spec, both cameras' radii agree)."""
    rig = StereoRig.load(demo / "calib.yaml")
    left, right = cv2.imread(str(demo / "left.png")), cv2.imread(str(demo / "right.png"))
    for name in ("stereo", "stereo-fast"):  # off in the shipped files (INTERFACE.md lists no pole under the threshold)
        det = Detector.load(name, rig=rig)
        assert det.verify_threshold == det.threshold
    # a model that stores one (and no stereo score) uses it at its own threshold; a threshold of one's
    # own is the whole operating point, and the stored verification is off with it
    model = OnnxModel.load("stereo")
    model.metadata = {**{k: v for k, v in model.metadata.items() if k != "stereo_fusion"},
                      "verify_threshold": 0.6}  # this instance only
    assert Detector(model, rig=rig).verify_threshold == pytest.approx(0.6)
    assert Detector(model, rig=rig, threshold=0.9).verify_threshold == pytest.approx(0.9)
    strict = Detector.load("stereo", rig=rig, threshold=0.999, fusion=None)
    assert strict.verify_threshold == 0.999
    assert not strict.detect(left, right).poles
    verifying = Detector.load("stereo", rig=rig, threshold=0.999, verify_threshold=0.3)
    assert verifying.fusion is None  # a verification of one's own turns the stored stereo score off
    poles = verifying.detect(left, right).poles
    assert len(poles) == 1 and poles[0].score < 0.999 and poles[0].diameter is not None
    # a single photo has no 3D to verify with: the decision threshold alone
    assert not verifying.detect(left).poles


@pytest.mark.parametrize("small, size", [((247, 384), (768, 494)), ((213, 320), (640, 427)), ((100, 157), (500, 333))])
def test_upsampled_label_stats_equal_a_full_search(small, size):
    """The perception's labels brought to full size: each segment's stats, found in its scaled-up small
    box, equal OpenCV's over the whole upsampled image (integer and non-integer scales)."""
    from polenet.runtime.features import label_top_k, resample_labels

    rng = np.random.default_rng(3)
    mask = (cv2.GaussianBlur(rng.random(small).astype(np.float32), (0, 0), 3) > 0.5).astype(np.uint8)
    labels, stats = label_top_k(mask, 16, 5)
    assert len(stats) >= 3
    big, big_stats = resample_labels(labels, stats, size)
    assert big.shape == (size[1], size[0])
    for i in range(len(stats)):
        m = (big == i + 1).astype(np.uint8)
        assert list(big_stats[i]) == list(cv2.boundingRect(m)) + [int(m.sum())]


def test_a_weak_right_partner_gives_a_confident_left_pole_its_3d(demo):
    """The right pole cut to rows 180-300 (the background copied over the rest) scores 0.90, under a
    decision threshold of 0.93 that the left pole (0.96) passes: not a pole on its own, but the partner of
    the left one above the partner threshold (0.6 x 0.93 by default), and the 3D is the full pair's."""
    rig = StereoRig.load(demo / "calib.yaml")
    left, right = cv2.imread(str(demo / "left.png")), cv2.imread(str(demo / "right.png"))
    # the segment scores themselves (the stereo score would add the partner's): fusion off
    full = Detector.load("stereo", rig=rig, fusion=None).detect(left, right).poles[0]
    cut = right.copy()
    cut[:180, 270:365] = right[:180, 240:241]
    cut[300:, 270:365] = right[300:, 240:241]
    det = Detector.load("stereo", rig=rig, threshold=0.93, fusion=None)
    assert det.partner_threshold == pytest.approx(0.558)
    frag = [c.score for c in det.detect(cut, keep_all=True).candidates if c.bbox[0] < 365 and c.bbox[2] > 270]
    assert frag and det.partner_threshold < max(frag) < det.threshold
    (p,) = det.detect(left, cut).poles
    assert p.right is not None and p.score == pytest.approx(full.score)
    assert np.linalg.norm(np.asarray(p.position) - np.asarray(full.position)) < 0.05
    assert abs(p.diameter - full.diameter) < 0.01
    # partners held to the decision threshold (and no stereo verification, whose candidates are partners
    # too): the left pole stays, in 2D only
    strict = Detector.load("stereo", rig=rig, threshold=0.93, verify_threshold=0.93, partner_threshold=0.93)
    (q,) = strict.detect(left, cut).poles
    assert q.right is None and q.position is None and q.diameter is None


def test_16bit_pair_gives_the_8bit_pair_3d(demo):
    """The stereo path (silhouettes, surface texture, cross-arm) reads 16-bit pairs as their 8-bit originals
    (within 2 mm, 5 % of the stereo bound at 4 m: the masks are the same, but the sub-pixel edges read grey
    levels that 16 bits quantise more finely; 1.0 mm here with session 9's masks, 0.2 mm with session 8's)."""
    rig = StereoRig.load(demo / "calib.yaml")
    l8, r8 = cv2.imread(str(demo / "left.png")), cv2.imread(str(demo / "right.png"))
    det = Detector.load("stereo", rig=rig)
    a = det.detect(l8, r8).poles
    b = det.detect(l8.astype(np.uint16) * 257, r8.astype(np.uint16) * 257).poles
    assert len(a) == len(b) == 1 and a[0].position is not None
    np.testing.assert_allclose(b[0].position, a[0].position, atol=2e-3)
    np.testing.assert_allclose(b[0].axis, a[0].axis, atol=1e-3)
    assert b[0].diameter == pytest.approx(a[0].diameter, abs=2e-4)  # 0.1 mm here


def _with_metadata(src: str, out: Path, **values) -> Path:
    """A copy of a shipped model with metadata entries set (JSON values)."""
    import onnx

    model = onnx.load(str(OnnxModel.load(src).path))
    props = {p.key: p.value for p in model.metadata_props}
    props.update({k: json.dumps(v) if not isinstance(v, str) else v for k, v in values.items()})
    del model.metadata_props[:]
    for k, v in props.items():
        e = model.metadata_props.add()
        e.key, e.value = k, v
    onnx.save_model(model, str(out))
    return out


def test_work_side_resizes_the_perception_up_or_down(demo, tmp_path):
    pytest.importorskip("onnx")
    rig = StereoRig.load(demo / "calib.yaml")
    left, right = cv2.imread(str(demo / "left.png")), cv2.imread(str(demo / "right.png"))
    base = Detector.load("stereo-fast", rig=rig).detect(left, right).to_json()
    # stereo-fast runs at max_side 384 on the 768-px pair: work_side 384 is the same working size
    same = Detector.load(_with_metadata("stereo-fast", tmp_path / "same.onnx", work_side=384), rig=rig)
    assert same.work_side == 384
    doc = same.detect(left, right).to_json()
    assert [p["left"]["bbox"] for p in doc["poles"]] == [p["left"]["bbox"] for p in base["poles"]]
    assert [p["score"] for p in doc["poles"]] == pytest.approx([p["score"] for p in base["poles"]])
    # above the image's size: the perception runs on the upscaled pair, the segments come back to 768 px
    up = Detector.load(_with_metadata("stereo-fast", tmp_path / "up.onnx", work_side=1000), rig=rig)
    segs = up.segments([left, right], 255.0)
    for s in segs:
        assert s.labels.shape == left.shape[:2]
        assert len(s.stats) and (s.stats[:, 4] > 0).all()
        for i in range(len(s.stats)):
            ys, xs = np.nonzero(s.labels == i + 1)
            x, y, w, h, area = s.stats[i]
            assert area == xs.size and (x, y, w, h) == (xs.min(), ys.min(), xs.max() - xs.min() + 1,
                                                        ys.max() - ys.min() + 1)
    result = up.detect(left, right, keep_all=True)  # (a network fitted at 384 px need not find the pole at 1000)
    assert result.to_json()["image_size"] == [left.shape[1], left.shape[0]]
    assert result.candidates
    for c in result.candidates:
        x0, y0, x1, y1 = c.bbox
        assert 0 <= x0 < x1 <= left.shape[1] and 0 <= y0 < y1 <= left.shape[0]


def test_work_side_with_a_ranker_reports_boxes_at_the_image_size(demo, tmp_path):
    pytest.importorskip("onnx")
    left = cv2.imread(str(demo / "left.png"))
    det = Detector.load(_with_metadata("photos", tmp_path / "photos-up.onnx", work_side=1000))
    assert det.ranker is not None and det.work_side == 1000
    result = det.detect(left, keep_all=True)
    for c in result.candidates:
        x0, y0, x1, y1 = c.bbox
        assert 0 <= x0 < x1 <= left.shape[1] and 0 <= y0 < y1 <= left.shape[0]


def test_keep_covered_reports_every_survivor_and_the_rest_as_before(demo, tmp_path):
    """A ranker with keep_covered: the candidates are the plain file's (same boxes and scores) and the
    survivors that painting left without pixels, each with a mask of its own inside the image."""
    pytest.importorskip("onnx")
    left = cv2.imread(str(demo / "left.png"))
    r = json.loads(Detector.load("photos").ranker.to_json())
    r.pop("keep_covered", None)  # (the shipped file has it since session 27)
    r.pop("rescore", None)  # (since session 31: it re-scores each box from all of them, tests/runtime/test_rescore.py)
    plain = Detector.load(_with_metadata("photos", tmp_path / "photos-plain.onnx", ranker=json.dumps(r)))
    r["keep_covered"] = True
    det = Detector.load(_with_metadata("photos", tmp_path / "photos-kc.onnx", ranker=json.dumps(r)))
    assert det.ranker.keep_covered and not plain.ranker.keep_covered
    a, b = plain.detect(left, keep_all=True).candidates, det.detect(left, keep_all=True).candidates
    key = lambda c: (tuple(c.bbox), round(c.score, 6))  # noqa: E731
    assert len(b) > len(a) and not (set(map(key, a)) - set(map(key, b)))
    for c in b:
        assert c.mask.shape == left.shape[:2] and c.mask.any()
        x0, y0, x1, y1 = c.bbox
        assert 0 <= x0 < x1 <= left.shape[1] and 0 <= y0 < y1 <= left.shape[0]


@pytest.mark.parametrize("bad", [0, -5, "big", 100000])
def test_bad_work_side_metadata_is_one_clear_error(tmp_path, bad):
    pytest.importorskip("onnx")
    from polenet.errors import InputError

    path = _with_metadata("stereo-fast", tmp_path / "bad.onnx", work_side=bad)
    with pytest.raises(InputError, match="work_side"):
        Detector.load(path)


def test_a_ranker_with_extra_scales_runs_and_adds_their_proposals(demo, tmp_path):
    pytest.importorskip("onnx")
    from polenet.runtime.ranker import Ranker, make_proposals

    left = cv2.imread(str(demo / "left.png"))
    plain = Detector.load("photos")
    r = json.loads(plain.ranker.to_json())
    r["scales"] = [0.5]
    r.pop("flip", None)  # (the shipped file's mirrored views: tests/runtime/test_ranker.py)
    det = Detector.load(_with_metadata("photos", tmp_path / "photos-ms.onnx", ranker=json.dumps(r)))
    assert det.ranker == Ranker.from_metadata(r)
    outs, _ = det.perceive([left], 255.0)
    extra = det.extra_scales([left], 255.0, outs)
    assert len(extra) == 1 and max(extra[0][0]["labels"].shape) == round(0.5 * max(outs[0]["labels"].shape))
    o = outs[0]
    args = (o["labels"], o["stats"], o["scores"], o["segment_mask"], o["pole_prob"], det.ranker,
            det.score_features, det.top_k, det.min_area)
    assert len(make_proposals(*args, [e[0] for e in extra]).boxes) > len(make_proposals(*args).boxes)
    result = det.detect(left, keep_all=True)
    for c in result.candidates:
        x0, y0, x1, y1 = c.bbox
        assert 0 <= x0 < x1 <= left.shape[1] and 0 <= y0 < y1 <= left.shape[0]
