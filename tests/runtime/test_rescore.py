"""The ranker's box re-scoring (polenet.runtime.rescore) and its fit (polenet.train.fit_rescorer)."""
from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest

from polenet.runtime.rescore import FEATURES, Rescorer, context_features


def _rescorer(rng, hidden: int = 4, members: int = 2) -> Rescorer:
    f = len(FEATURES)
    return Rescorer(FEATURES, rng.normal(size=f), rng.uniform(0.5, 2.0, f),
                    tuple((rng.normal(size=(f, hidden)), rng.normal(size=hidden), rng.normal(size=hidden),
                           float(rng.normal())) for _ in range(members)))


def test_context_features_of_a_fragment_inside_a_pole():
    """A box inside a better one: its inside fraction is 1, the better box's is 0 (nothing scores higher);
    the covering box covers all of the fragment; the gaps are the logits' differences."""
    scores = np.array([0.9, 0.3, 0.6])
    boxes = np.array([[10, 0, 30, 100], [12, 10, 28, 40], [200, 0, 210, 50]], float)
    x = context_features(scores, boxes, (400, 200))
    f = {n: x[:, k] for k, n in enumerate(FEATURES)}
    logit = np.log(scores / (1 - scores))
    np.testing.assert_allclose(f["logit"], logit)
    assert f["inside_max"][0] == 0 and f["covers_max"][0] == 0 and f["iou_max"][0] == 0
    assert f["inside_max"][1] == pytest.approx(1.0)
    assert f["iou_max"][1] == pytest.approx(16 * 30 / (20 * 100))
    assert f["gap_inside"][1] == pytest.approx(logit[0] - logit[1])
    assert f["inside_max"][2] == 0 and f["gap_iou"][2] == 0  # apart from the others
    np.testing.assert_allclose(f["log_rank"], np.log1p([0, 2, 1]))
    np.testing.assert_allclose(f["gap_best"], logit[0] - logit)
    np.testing.assert_allclose(f["log_aspect"], np.log([100 / 20, 30 / 16, 50 / 10]))
    np.testing.assert_allclose(f["log_confident"], np.log1p(3))
    assert context_features(np.zeros(0), np.zeros((0, 4)), (10, 10)).shape == (0, len(FEATURES))


def test_context_features_are_scale_free():
    """Every geometric feature is a ratio: the same photo's boxes at twice the size give the same features
    (the fit reads boxes at the photo's size, the runtime at its working size)."""
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 300, (12, 2))
    boxes = np.c_[xy, xy + rng.uniform(5, 80, (12, 2))]
    scores = rng.uniform(0.01, 0.99, 12)
    np.testing.assert_allclose(context_features(scores, boxes * 2, (800, 760)),
                               context_features(scores, boxes, (400, 380)), atol=1e-12)


def test_rescorer_validates_and_round_trips():
    rng = np.random.default_rng(1)
    r = _rescorer(rng)
    scores, boxes = rng.uniform(0, 1, 7), np.c_[rng.uniform(0, 50, (7, 2)), rng.uniform(60, 120, (7, 2))]
    back = Rescorer.from_metadata(json.dumps(r.to_dict()))
    np.testing.assert_array_equal(back(scores, boxes, (200, 200)), r(scores, boxes, (200, 200)))
    p = r(scores, boxes, (200, 200))
    assert p.shape == (7,) and np.all((p > 0) & (p < 1))
    with pytest.raises(ValueError, match="not this runtime's"):
        dataclasses.replace(r, features=FEATURES[:-1])
    with pytest.raises(ValueError, match="std > 0"):
        dataclasses.replace(r, std=np.zeros(len(FEATURES)))
    with pytest.raises(ValueError, match="finite"):
        bad = list(r.members[0])
        bad[3] = float("nan")
        dataclasses.replace(r, members=(tuple(bad),))
    with pytest.raises(ValueError, match="do not fit"):
        w1, b1, w2, b2 = r.members[0]
        dataclasses.replace(r, members=((w1, b1, w2[:-1], b2),))


def test_a_ranker_with_rescore_round_trips_and_older_files_have_none():
    from polenet.runtime.ranker import Ranker, feature_names

    plain = Ranker((0.6,), (0.5,), 0.5, 0.4, feature_names())
    assert "rescore" not in json.loads(plain.to_json()) and Ranker.from_metadata(plain.to_json()).rescore is None
    r = dataclasses.replace(plain, rescore=_rescorer(np.random.default_rng(2)))
    back = Ranker.from_metadata(r.to_json())
    x = np.random.default_rng(3).normal(size=(5, len(FEATURES)))
    np.testing.assert_array_equal(back.rescore.probabilities(x), r.rescore.probabilities(x))
    assert back == r and back.rescore == r.rescore and hash(back) == hash(r)
    assert back != plain and dataclasses.replace(r, rescore=_rescorer(np.random.default_rng(9))) != r


def test_rank_reports_the_rescored_scores_with_the_labels_renumbered():
    """``rank`` with a re-scoring: the same segments as without it, each with the re-scoring's score of its
    reported box, label 1 again the best, and every label's pixels and stats its own."""
    from polenet.evaluate.peer import synthetic_pair
    from polenet import Detector
    from polenet.runtime.ranker import CONTEXT_OUTPUT, rank

    img = synthetic_pair()[0]
    det = Detector.load("photos")
    det.work_side = 320  # (small: the test's time)
    plain = dataclasses.replace(det.ranker, flip=False, scales=(), rescore=None)
    o = det.perceive([img], 255.0)[0][0]
    args = (det.model, None, o["labels"], o["stats"], o["scores"], o["segment_mask"], o["pole_prob"],
            det.score_features, det.top_k, det.min_area, o["image"], 255.0)

    def run(ranker):
        a = list(args)
        a[1] = ranker
        return rank(*a, context=o.get(CONTEXT_OUTPUT))

    lab0, st0, sc0, bx0, own0 = run(plain)
    assert len(sc0) >= 3  # (enough boxes for the order to change)
    # a re-scoring that reverses the order: its one member's output is minus the logit feature
    f = len(FEATURES)
    w1 = np.zeros((f, 1))
    w1[FEATURES.index("logit"), 0] = -1.0
    rs = Rescorer(FEATURES, np.zeros(f), np.ones(f), ((w1, np.zeros(1), np.array([6.0]), 0.0),))
    lab1, st1, sc1, bx1, own1 = run(dataclasses.replace(plain, rescore=rs))
    h, w = lab0.shape
    expect = rs(sc0, bx0, (w, h))
    perm = np.argsort(-expect, kind="stable")
    np.testing.assert_allclose(sc1, expect[perm])
    assert np.all(np.diff(sc1) <= 0)
    np.testing.assert_array_equal(st1, st0[perm])
    np.testing.assert_array_equal(bx1, bx0[perm])
    for new, old in enumerate(perm):
        np.testing.assert_array_equal(lab1 == new + 1, lab0 == old + 1)
    assert {int(np.flatnonzero(perm == k)[0]): True for k in own0} == {k: True for k in own1}


def _report(tmp_path, sha: str, name: str = "photos") -> tuple:
    """A polenet evaluate report of 30 photos (640x480 files), each with one labelled pole: its box scores
    0.5-0.7; a fragment inside it scores higher (0.6-0.8) in half of them; a background box 0.3-0.5."""
    rng = np.random.default_rng(4)
    images = []
    photo = tmp_path / "p.png"
    cv2.imwrite(str(photo), np.zeros((480, 640, 3), np.uint8))
    for k in range(30):
        x = float(rng.uniform(50, 500))
        gt = [x, 40.0, x + 30, 440.0]
        boxes = [gt, [x + 5, 60.0, x + 25, 200.0], [x + 60, 100.0, x + 90, 150.0]]
        s_pole, s_frag, s_bg = rng.uniform(0.5, 0.7), rng.uniform(0.6, 0.8), rng.uniform(0.3, 0.5)
        if k % 2:
            s_frag = rng.uniform(0.2, 0.4)
        images.append({"name": f"p{k}.png", "path": str(photo), "gt_boxes": [gt], "pred_scores": [s_pole, s_frag, s_bg],
                       "pred_boxes": boxes, "pred_is_tp": [True, False, False], "error": None})
    doc = {"models": [{"model": name, "model_info": {"sha256": sha}}], "images": {name: images}}
    path = tmp_path / "report.json"
    path.write_text(json.dumps(doc))
    return path, images


def test_fit_rescorer_learns_that_a_fragment_inside_a_pole_is_not_one(tmp_path, capsys):
    pytest.importorskip("torch")
    from polenet.runtime.model import OnnxModel
    from polenet.runtime.ranker import Ranker
    from polenet.train.fit_rescorer import main

    from polenet.export.metadata import rewrite_metadata

    shipped = OnnxModel.load("photos")  # (it has a re-scoring: the fit is given the file without it)
    plain = Ranker.from_metadata(shipped.metadata["ranker"])
    rewrite_metadata(shipped.path, tmp_path / "plain.onnx",
                     {"ranker": dataclasses.replace(plain, rescore=None).to_json()})
    src = OnnxModel.load(str(tmp_path / "plain.onnx"))
    report, images = _report(tmp_path, src.sha256)
    out = tmp_path / "rescored.onnx"
    assert main([str(src.path), "--report", str(report), "--out", str(out), "--members", "2", "--epochs", "300"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["ap50_after_in_sample"] > info["ap50_before_in_sample"]
    new = OnnxModel.load(str(out))
    r = Ranker.from_metadata(new.metadata["ranker"])
    assert r.rescore is not None and 0 < r.threshold < 1
    assert {k: v for k, v in new.metadata.items() if k != "ranker"} == \
        {k: v for k, v in src.metadata.items() if k != "ranker"}
    for im in images:  # the pole's box now beats its fragment in every photo
        p = r.rescore(np.array(im["pred_scores"]), np.array(im["pred_boxes"]), (640, 480))
        assert p[0] > p[1]
    # one line, exit 2: a re-scored file, a report of another file, a report that is not one
    again = tmp_path / "again.onnx"
    assert main([str(out), "--report", str(report), "--out", str(again)]) == 2
    assert "already has a re-scoring" in capsys.readouterr().err
    (tmp_path / "o").mkdir()
    other, _ = _report(tmp_path / "o", "0" * 64)
    assert main([str(src.path), "--report", str(other), "--out", str(again)]) == 2
    assert "sha256 differs" in capsys.readouterr().err
    (tmp_path / "bad.json").write_text("{")
    assert main([str(src.path), "--report", str(tmp_path / "bad.json"), "--out", str(again)]) == 2
    err = capsys.readouterr().err
    assert "not a readable polenet evaluate report" in err and len(err.strip().splitlines()) == 1
    doc = json.loads(report.read_text())
    del doc["images"]["photos"][3]["pred_boxes"]
    (tmp_path / "broken.json").write_text(json.dumps(doc))
    assert main([str(src.path), "--report", str(tmp_path / "broken.json"), "--out", str(again)]) == 2
    err = capsys.readouterr().err
    assert "an image record is not a polenet evaluate one" in err and len(err.strip().splitlines()) == 1
    assert not again.exists()


def test_held_links_are_the_rankers_held_out_fifth(tmp_path):
    from polenet.train.fit_ranker import is_held
    from polenet.train.fit_rescorer import held_links

    data = tmp_path / "train"
    (data / "images").mkdir(parents=True)
    (data / "labels").mkdir()
    names = [f"photo{k}_jpg.rf.{k:032x}" for k in range(20)]
    for n in names:
        cv2.imwrite(str(data / "images" / f"{n}.jpg"), np.zeros((32, 32, 3), np.uint8))
        (data / "labels" / f"{n}.txt").write_text("0 0.5 0.5 0.2 0.8\n")
    held = [n for n in names if is_held("images/" + n.split(".rf.")[0])]
    assert 0 < len(held) < len(names)
    assert held_links(str(data), str(tmp_path / "held")) == len(held)
    assert sorted(p.stem for p in (tmp_path / "held" / "images").iterdir()) == sorted(held)
    assert sorted(p.stem for p in (tmp_path / "held" / "labels").iterdir()) == sorted(held)
