"""The proposal ranker (polenet.runtime.ranker): proposals, suppression, painting, its graph branch and fit."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from polenet import Detector
from polenet.errors import InputError
from polenet.runtime.demo import write_demo_pair
from polenet.runtime.features import label_top_k
from polenet.runtime.model import OnnxModel
from polenet.runtime.ranker import BOX_FEATURES, Proposals, Ranker, feature_names, make_proposals, nms, paint


def _ranker(**kw) -> Ranker:
    d = dict(cuts=(0.6, 0.9), prob_cuts=(0.5,), nms_iou=0.5, threshold=0.4, features=feature_names())
    d.update(kw)
    return Ranker(**d)


def _graft_patch_ranker(src: Path, out: Path, net, ranker: Ranker, rng, n: int):
    """``net`` grafted onto ``src`` as a 32 px patch ranker branch in ``out``; the loaded file and ``n``
    random proposal features and patches to feed it."""
    from polenet.train.fit_ranker import add_branch, patch_branch_proto

    add_branch(src, out, None, None, ranker, {}, sub=patch_branch_proto(net, len(feature_names()), 32))
    x = rng.normal(size=(n, len(feature_names()))).astype(np.float32)
    return OnnxModel.load(str(out)), x, rng.integers(0, 256, (n, 5, 32, 32)).astype(np.uint8)


def test_ranker_validates_and_round_trips():
    r = _ranker()
    assert Ranker.from_metadata(r.to_json()) == r
    assert Ranker.from_metadata(json.loads(r.to_json())) == r  # OnnxModel decodes JSON metadata
    assert len(feature_names()) == 11 + len(BOX_FEATURES)
    for bad, msg in [(dict(cuts=(1.2,)), "cuts"), (dict(nms_iou=0.0), "nms_iou"), (dict(threshold=1.0), "threshold"),
                     (dict(features=("hu1",)), "features")]:
        with pytest.raises(ValueError, match=msg):
            _ranker(**bad)


def test_nms_keeps_the_best_of_overlapping_boxes():
    boxes = np.array([[0, 0, 10, 100], [1, 0, 11, 100], [50, 0, 60, 100], [0, 0, 10, 40]], float)
    scores = np.array([0.5, 0.9, 0.3, 0.2])
    assert list(nms(boxes, scores, 0.5)) == [1, 2, 3]  # box 0 overlaps 1 at IoU 0.82; box 3 is inside 1 at 0.36
    assert list(nms(boxes, scores, 0.3)) == [1, 2]
    assert len(nms(np.zeros((0, 4)), np.zeros(0), 0.5)) == 0


def test_soft_nms_decays_overlapping_scores_instead_of_removing_them():
    from polenet.evaluate.matching import box_iou_matrix
    from polenet.runtime.ranker import soft_nms, suppress

    boxes = np.array([[0, 0, 10, 100], [1, 0, 11, 100], [50, 0, 60, 100], [0, 0, 10, 40]], float)
    scores = np.array([0.5, 0.9, 0.3, 0.2])
    iou = box_iou_matrix(boxes, boxes)
    keep, s = soft_nms(boxes, scores, 0.5)
    assert keep[0] == 1 and s[1] == 0.9 and s[2] == 0.3  # the best, and a box nothing overlaps, unchanged
    # box 3 (inside box 1) decayed by box 1 alone, and taken before box 0, which both decay: not removed
    assert s[3] == pytest.approx(0.2 * np.exp(-iou[3, 1] ** 2 / 0.5))
    assert s[0] == pytest.approx(0.5 * np.exp(-iou[0, 1] ** 2 / 0.5) * np.exp(-iou[0, 3] ** 2 / 0.5))
    assert list(keep) == [1, 2, 3, 0]
    _, s = soft_nms(boxes, scores, 0.5, linear=0.3)  # the linear form: 1 - IoU above 0.3
    assert s[3] == pytest.approx(0.2 * (1 - iou[3, 1])) and s[0] == pytest.approx(0.5 * (1 - iou[0, 1]) * (1 - iou[0, 3]))
    keep, s = soft_nms(boxes, scores, 0.5, floor=0.25)  # stops below the floor
    assert list(keep) == [1, 2]
    assert len(soft_nms(np.zeros((0, 4)), np.zeros(0), 0.5)[0]) == 0
    r = _ranker(soft_sigma=0.5)
    assert Ranker.from_metadata(r.to_json()) == r and "soft_sigma" not in _ranker().to_json()
    with pytest.raises(ValueError, match="soft_sigma"):
        _ranker(soft_sigma=-1.0)
    lab = np.zeros((100, 60), np.int32)
    for k, (x0, y0, x1, y1) in enumerate(boxes.astype(int)):
        lab[y0:y1, x0:x1][lab[y0:y1, x0:x1] == 0] = k + 1
    props = Proposals([lab], np.zeros(4, int), np.arange(1, 5), boxes, np.zeros((4, len(feature_names())), np.float32),
                      scores)
    keep, labels, stats, painted, index, _ = suppress(props, scores, boxes, r, min_area=1)
    assert set(keep) == {0, 1, 2, 3}  # greedy NMS at 0.5 would have removed box 0
    np.testing.assert_allclose(painted, soft_nms(boxes, scores, 0.5)[1][index])
    assert list(suppress(props, scores, boxes, _ranker(), min_area=1)[0]) == [1, 2, 3]


def test_paint_gives_shared_pixels_to_the_higher_score():
    big = np.zeros((60, 40), np.int32)
    big[5:55, 5:30] = 1                     # a pole joined to a blob
    small = np.zeros_like(big)
    small[5:55, 5:12] = 1                   # the pole alone
    props = Proposals([big, small], np.array([0, 1]), np.array([1, 1]),
                      np.array([[5, 5, 30, 55], [5, 5, 12, 55]], float), np.zeros((2, len(feature_names())), np.float32),
                      np.array([0.3, 0.3]))
    labels, stats, scores = paint(props, np.array([0, 1]), np.array([0.2, 0.8]), min_area=10)
    assert list(scores) == [0.8, 0.2]       # label 1 is the best
    assert (labels[5:55, 5:12] == 1).all() and (labels[5:55, 12:30] == 2).all() and (labels[:5] == 0).all()
    assert list(stats[0]) == [5, 5, 7, 50, 350] and list(stats[1]) == [12, 5, 18, 50, 900]
    # a proposal left with fewer than min_area pixels is dropped, and the labels stay 1..n
    labels, stats, scores = paint(props, np.array([0, 1]), np.array([0.2, 0.8]), min_area=1000)
    assert list(scores) == [] and labels.max() == 0
    labels, stats, scores = paint(props, np.array([0, 1]), np.array([0.9, 0.8]), min_area=10)
    assert list(scores) == [0.9] and set(np.unique(labels)) == {0, 1}  # the pole's pixels went to the blob
    # covered: the pole is still reported, with its own mask, which the label image does not hold
    labels, stats, scores, index, own = paint(props, np.array([0, 1]), np.array([0.9, 0.8]), min_area=10,
                                              which=True, covered=True)
    assert list(scores) == [0.9, 0.8] and list(index) == [0, 1] and set(np.unique(labels)) == {0, 1}
    assert list(own) == [1] and own[1][:2] == (5, 5) and own[1][2].shape == (50, 7) and own[1][2].all()
    assert list(stats[1]) == [5, 5, 7, 50, 350]
    # not covered: nothing of its own
    assert paint(props, np.array([0, 1]), np.array([0.2, 0.8]), min_area=10, which=True, covered=True)[4] == {}


def test_scale_mask_keeps_a_thin_mask_on_the_way_down_and_places_it():
    from polenet.runtime.ranker import scale_mask

    line = np.ones((40, 1), bool)                       # one pixel wide at 2x: nearest neighbour could lose it
    x0, y0, crop = scale_mask(21, 10, line, (100, 100), (50, 50))
    assert (x0, y0) == (10, 5) and crop.shape == (20, 1) and crop.all()
    x0, y0, crop = scale_mask(3, 4, np.ones((2, 3), bool), (10, 10), (20, 20))  # up: nearest neighbour
    assert (x0, y0) == (6, 8) and crop.shape == (4, 6) and crop.all()
    x0, y0, crop = scale_mask(99, 99, np.ones((1, 1), bool), (100, 100), (10, 10))  # at the far corner
    assert (x0, y0) == (9, 9) and crop.shape == (1, 1)


def test_keep_covered_round_trips_and_is_absent_from_older_files():
    r = _ranker(keep_covered=True)
    assert Ranker.from_metadata(r.to_json()) == r and json.loads(r.to_json())["keep_covered"] is True
    assert "keep_covered" not in _ranker().to_json() and not Ranker.from_metadata(_ranker().to_json()).keep_covered


def test_proposals_add_the_tight_pole_of_a_leaking_segment():
    """A pole (high probability) joined to a wall (lower probability): the cut at 0.9 gives the pole's own box."""
    h, w = 120, 80
    prob = np.zeros((h, w), np.float32)
    prob[10:110, 20:28] = 0.97
    prob[40:80, 28:60] = 0.7
    seg = (prob > 0.5).astype(np.uint8)
    labels, stats = label_top_k(seg, 16, 20)
    calls = []

    def score_fn(f):
        calls.append(len(f))
        return np.full(len(f), 0.25, np.float32)

    p = make_proposals(labels, stats, np.array([0.6]), seg, prob, _ranker(), score_fn, 16, 20)
    assert p.features.shape == (len(p.boxes), len(feature_names())) and p.features.dtype == np.float32
    assert list(p.boxes[0]) == [20, 10, 60, 110] and p.own_scores[0] == 0.6  # the model's segment first
    assert [20, 10, 28, 110] in p.boxes.tolist()    # the pole alone, from the 0.9 cut
    assert calls and all(c >= 1 for c in calls)     # the cut proposals are scored by the model
    f = dict(zip(feature_names(), p.features[0]))
    assert f["log_height"] == pytest.approx(np.log(100 / h)) and f["cut"] == 0 and f["prob_only"] == 0
    assert f["model_logit"] == pytest.approx(np.log(0.6 / 0.4), rel=1e-5)
    assert f["fill"] == pytest.approx((800 + 1280) / (40 * 100))
    last = dict(zip(feature_names(), p.features[-1]))
    assert last["prob_only"] == 1 and last["cut"] == pytest.approx(0.5)


def test_proposals_of_another_scale_join_at_the_working_size():
    """A thin pole that the working size's probability misses but a second, larger scale sees: its
    proposals come back to the working size, their boxes and masks scaled, described and scored there."""
    h, w = 60, 40
    prob = np.zeros((h, w), np.float32)          # the working size sees nothing
    seg = np.zeros((h, w), np.uint8)
    labels, stats = label_top_k(seg, 16, 10)
    big_prob = np.zeros((2 * h, 2 * w), np.float32)
    big_prob[20:100, 30:36] = 0.95               # the pole at twice the size: rows 10-50, columns 15-18 here
    big_seg = (big_prob > 0.5).astype(np.uint8)
    big_labels, big_stats = label_top_k(big_seg, 16, 40)
    extra = {"labels": big_labels, "stats": big_stats, "segment_mask": big_seg, "pole_prob": big_prob}
    r = _ranker(scales=(2.0,))
    assert Ranker.from_metadata(r.to_json()).scales == (2.0,)
    alone = make_proposals(labels, stats, np.zeros(0), seg, prob, r, lambda f: np.full(len(f), 0.3), 16, 10)
    assert len(alone.boxes) == 0
    p = make_proposals(labels, stats, np.zeros(0), seg, prob, r, lambda f: np.full(len(f), 0.3), 16, 10, [extra])
    assert len(p.boxes) and all(b == [15, 10, 18, 50] for b in p.boxes.tolist())
    for k, lab in zip(p.source, p.label):
        m = p.label_images[k] == lab
        assert p.label_images[k].shape == (h, w) and m.sum() == 3 * 40
    assert np.allclose(p.own_scores, 0.3)        # scored by the model at the working size
    f = dict(zip(feature_names(), p.features[0]))
    assert f["log_height"] == pytest.approx(np.log(40 / h))
    with pytest.raises(ValueError, match="scales"):
        _ranker(scales=(1.0,))


def test_the_mirrored_view_comes_back_unmirrored():
    """``Ranker.flip``: the network also run on the left-right mirrored photo; its segments, their stats and
    the maps the proposals read come back in the photo's own columns (the mirrored run's outputs flipped),
    one view per working size and extra scale, and its proposals join the others'."""
    import dataclasses

    from polenet.runtime.ranker import make_proposals as proposals

    from polenet.evaluate.peer import synthetic_pair

    img = synthetic_pair()[0]  # a pole the photos network sees
    det = Detector.load("photos")
    det.work_side = 320  # (small: the test's time)
    assert Ranker.from_metadata(dataclasses.replace(det.ranker, flip=True).to_json()).flip
    plain = dataclasses.replace(det.ranker, flip=False, scales=())
    outs, _ = det.perceive([img], 255.0)
    assert det.extra_scales([img], 255.0, outs, plain) == []
    for scales in ((), (0.5,)):
        views = det.extra_scales([img], 255.0, outs, dataclasses.replace(plain, flip=True, scales=scales))
        assert len(views) == 1 + 2 * len(scales)
        side = max(outs[0]["labels"].shape)
        for f, v in zip((1.0,) + scales, views[len(scales):]):
            mirrored, _ = det.perceive([cv2.flip(img, 1)], 255.0, side=max(16, round(f * side)))
            got, ref = v[0], mirrored[0]
            np.testing.assert_array_equal(got["pole_prob"], ref["pole_prob"][:, ::-1])
            np.testing.assert_array_equal(got["segment_mask"], ref["segment_mask"][:, ::-1])
            np.testing.assert_array_equal(got["labels"], ref["labels"][:, ::-1])
            for i, (x, y, bw, bh, area) in enumerate(got["stats"]):  # each segment's box, from its pixels
                ys, xs = np.nonzero(got["labels"] == i + 1)
                assert (x, y, bw, bh, area) == (xs.min(), ys.min(), np.ptp(xs) + 1, np.ptp(ys) + 1, len(xs))
    o = outs[0]
    args = (o["labels"], o["stats"], o["scores"], o["segment_mask"], o["pole_prob"])
    alone = proposals(*args, plain, det.score_features, det.top_k, det.min_area)
    views = det.extra_scales([img], 255.0, outs, dataclasses.replace(plain, flip=True))
    both = proposals(*args, plain, det.score_features, det.top_k, det.min_area, [v[0] for v in views])
    assert len(both.boxes) > len(alone.boxes)
    np.testing.assert_array_equal(both.boxes[:len(alone.boxes)], alone.boxes)


@pytest.fixture(scope="module")
def ranked(tmp_path_factory) -> tuple[Path, dict, dict, Ranker]:
    """The shipped photos network with a ranker branch of known weights."""
    pytest.importorskip("onnx")
    pytest.importorskip("torch")
    from polenet.train.fit_ranker import add_branch

    rng = np.random.default_rng(0)
    r = len(feature_names())
    norm = {"mean": rng.normal(size=r), "std": rng.uniform(0.5, 2, r)}
    state = {"0.weight": rng.normal(size=(10, r)) * 0.3, "0.bias": rng.normal(size=10),
             "2.weight": rng.normal(size=(1, 10)), "2.bias": rng.normal(size=1)}
    ranker = _ranker(threshold=0.3)
    out = tmp_path_factory.mktemp("ranked") / "photos-ranked.onnx"
    src = OnnxModel.load("photos")
    add_branch(Path(src.path), out, norm, state, ranker, {"source_sha256": src.sha256})
    return out, norm, state, ranker


def test_graph_branch_equals_the_numpy_mlp(ranked):
    from polenet.runtime.ranker import ranker_scores
    from polenet.train.fit_ranker import mlp_numpy

    out, norm, state, ranker = ranked
    model = OnnxModel.load(str(out))
    x = np.random.default_rng(1).normal(size=(37, len(feature_names()))).astype(np.float32)
    np.testing.assert_allclose(ranker_scores(model, x), mlp_numpy(norm, state, x.astype(np.float64)), atol=1e-5)
    assert len(ranker_scores(model, x[:0])) == 0
    assert Ranker.from_metadata(model.metadata["ranker"]) == ranker
    src = OnnxModel.load("photos")  # every other entry is the source's
    strip = lambda m: {k: v for k, v in m.items() if not k.startswith("ranker")}  # noqa: E731
    assert strip(model.metadata) == strip(src.metadata)
    # the branch replaced the source's own (the shipped photos model has one): one input and output more
    import onnx

    assert [i.name for i in onnx.load(str(out)).graph.input] == ["image", "white_level", "features", "ranker_features"]
    assert model.input_names() == ["image", "white_level", "features"]  # the ranker's input is optional
    assert [i.name for i in model.session.get_overridable_initializers()] == ["ranker_features"]
    assert model.output_names()[-1] == "ranker_scores" and model.output_names().count("ranker_scores") == 1


def test_detector_uses_the_ranker_and_without_it_is_unchanged(ranked, tmp_path):
    out, _, _, ranker = ranked
    img = cv2.imread(str(write_demo_pair(tmp_path / "demo") / "left.png"))
    det = Detector.load(str(out))
    assert det.ranker == ranker and det.threshold == ranker.threshold
    assert det.segment_threshold == OnnxModel.load("photos").metadata["decision_threshold"]
    res = det.detect(img, None, keep_all=True)
    assert all(p.score >= ranker.threshold for p in res.poles)
    masks = [c.mask for c in res.candidates]
    assert masks and sum(m.astype(int) for m in masks).max() == 1  # painted: no pixel in two segments
    # the same file without its ranker gives the network's own segments, and its own threshold
    plain, ref = Detector.load(str(out), ranker=None), Detector.load("photos", ranker=None)
    assert plain.threshold == ref.threshold
    a, b = plain.detect(img, None, keep_all=True), ref.detect(img, None, keep_all=True)
    assert [c.bbox for c in a.candidates] == [c.bbox for c in b.candidates]
    assert [c.score for c in a.candidates] == [c.score for c in b.candidates]
    assert Detector.load(str(out), threshold=0.9).threshold == 0.9


def test_a_ranker_named_without_its_branch_is_one_clear_error(tmp_path):
    onnx = pytest.importorskip("onnx")
    from polenet.export.metadata import rewrite_metadata
    from polenet.train.fit_ranker import strip_branch

    bare, bad = tmp_path / "bare.onnx", tmp_path / "bad.onnx"
    m = onnx.load(str(OnnxModel.load("photos").path))
    strip_branch(m.graph)
    onnx.save_model(m, str(bare))
    rewrite_metadata(bare, bad, {"ranker": _ranker().to_json()})
    with pytest.raises(InputError, match="no ranker_scores"):
        Detector.load(str(bad))
    rewrite_metadata(bare, bad, {"ranker": '{"cuts": [2]}'})
    with pytest.raises(InputError, match="unreadable ranker metadata"):
        Detector.load(str(bad))


def test_fit_recovers_a_separable_rule():
    pytest.importorskip("torch")
    from polenet.train.fit_ranker import fit, mlp_numpy

    rng = np.random.default_rng(0)
    items = []
    for _ in range(20):
        x = rng.normal(size=(30, len(feature_names()))).astype(np.float32)
        items.append({"features": x, "iou": np.where(x[:, 3] + x[:, 15] > 1.0, 0.8, 0.1)})
    norm, states = fit(items, 10)
    x = np.concatenate([it["features"] for it in items]).astype(np.float64)
    y = np.concatenate([it["iou"] >= 0.5 for it in items])
    p = mlp_numpy(norm, states[max(states)], x)
    assert ((p > 0.5) == y).mean() > 0.97
    with pytest.raises(InputError, match="both kinds"):
        fit([{"features": x[:5].astype(np.float32), "iou": np.zeros(5)}], 10)


def test_fit_ranker_bad_input_is_one_line(tmp_path, capsys):
    pytest.importorskip("torch")
    from polenet.train.fit_ranker import main

    out = tmp_path / "x.onnx"
    assert main(["photos", "--data", str(tmp_path / "none"), "--out", str(out)]) == 2
    assert "dataset folder does not exist" in capsys.readouterr().out
    assert main(["hand-tuned", "--data", str(tmp_path), "--out", str(out)]) == 2
    assert "pixel-score model" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["photos", "--data", str(tmp_path), "--out", str(out), "--cuts", "0.5,1.5"])
    assert "--cuts" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["photos", "--data", str(tmp_path), "--out", str(out), "--patches", "8"])
    assert "patch_size must be 0 or 16-256" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["photos", "--data", str(tmp_path), "--out", str(out), "--ensemble", "3"])
    err = capsys.readouterr().err
    assert "--ensemble" in err and "needs --patches" in err
    for bad in (["--spatial"], ["--spatial", "--patches", "40"]):
        with pytest.raises(SystemExit):
            main(["photos", "--data", str(tmp_path), "--out", str(out)] + bad)
        assert "--spatial needs --patches, a multiple of 16" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["photos", "--data", str(tmp_path), "--out", str(out), "--photometric"])
    assert "--photometric needs --patches" in capsys.readouterr().err
    for flag in ("--iou-target", "--cosine", "--prob-jitter"):
        with pytest.raises(SystemExit):
            main(["photos", "--data", str(tmp_path), "--out", str(out), flag])
        assert f"{flag} needs --patches" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["photos", "--data", str(tmp_path), "--out", str(out), "--mirror"])
    assert "--mirror needs --patches or --join" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["photos", "--data", str(tmp_path), "--out", str(out), "--scales", "1.0"])
    assert "scales must be in [0.1, 4] and not 1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["photos", "--data", str(tmp_path), "--out", str(out), "--work-side", "5"])
    assert "--work-side must be 16-8192" in capsys.readouterr().err
    assert not out.exists()  # nothing half-written


def test_photometric_jitter_changes_the_image_channels_only_and_stays_in_range():
    torch = pytest.importorskip("torch")
    from polenet.train.fit_ranker import _photometric

    g = torch.Generator().manual_seed(0)
    pb = torch.randint(0, 256, (64, 5, 12, 12), dtype=torch.uint8)
    out = _photometric(pb, g)
    assert out.dtype == torch.float32 and out.shape == pb.shape
    assert torch.equal(out[:, 3:], pb[:, 3:].to(torch.float32))  # mask and probability untouched
    assert out.min() >= 0 and out.max() <= 255
    change = (out[:, :3] - pb[:, :3].to(torch.float32)).abs().mean((1, 2, 3))
    assert (change > 1.0).float().mean() > 0.8  # most patches are visibly changed
    # a patch's pixel order is kept: the jitter is a monotone map of each channel's values
    a, b = pb[0, 0].flatten().to(torch.float32), out[0, 0].flatten()
    order = torch.argsort(a)
    assert torch.all(torch.diff(b[order]) >= -1e-4)
    # the same generator state, the same jitter (seeded fits repeat)
    assert torch.equal(_photometric(pb, torch.Generator().manual_seed(0)), out)


def test_prob_jitter_makes_the_probability_channel_less_sure_and_leaves_the_rest():
    """``fit_ranker --prob-jitter``: only the probability channel changes, it stays in 0-255, a sure map
    (0 / 255) becomes less sure on average yet keeps the pole's pixels well above the rest, and the same
    generator state gives the same jitter."""
    torch = pytest.importorskip("torch")
    from polenet.train.fit_ranker import _prob_jitter

    g = torch.Generator().manual_seed(0)
    pb = torch.randint(0, 256, (64, 5, 12, 12), dtype=torch.uint8)
    pb[:, 4] = torch.where(torch.rand(64, 12, 12) < 0.5, 0, 255).to(torch.uint8)  # a sure map
    out = _prob_jitter(pb, g)
    assert out.dtype == torch.float32 and out.shape == pb.shape
    assert torch.equal(out[:, :4], pb[:, :4].to(torch.float32))  # image and mask untouched
    assert out.min() >= 0 and out.max() <= 255
    hi, lo = pb[:, 4] == 255, pb[:, 4] == 0
    assert out[:, 4][hi].mean() < 250 and out[:, 4][lo].mean() > 0.5  # pulled away from 0 / 255
    assert (out[:, 4][hi].mean() - out[:, 4][lo].mean()) > 100  # still a map of the pole
    assert torch.equal(_prob_jitter(pb, torch.Generator().manual_seed(0)), out)  # seeded fits repeat


def test_patches_hold_the_image_the_mask_and_the_probability():
    from polenet.runtime.ranker import patches

    h, w = 100, 60
    img = np.zeros((h, w, 3), np.uint16)
    img[:, :, 2] = 4095                      # a 12-bit red image
    prob = np.zeros((h, w), np.float32)
    prob[20:80, 20:30] = 1.0
    lab = np.zeros((h, w), np.int32)
    lab[20:80, 20:30] = 1
    props = Proposals([lab], np.array([0]), np.array([1]), np.array([[20, 20, 30, 80]], float),
                      np.zeros((1, len(feature_names())), np.float32), np.array([0.5]))
    p = patches(img, 4095.0, prob, props, size=32, context=0.25)
    assert p.shape == (1, 5, 32, 32) and p.dtype == np.uint8
    assert (p[0, 2] == 255).all() and (p[0, :2] == 0).all()   # BGR scaled by the white level
    # the box grown by a quarter of its size each side (2.5 px -> 3 of 10 across, 15 of 60 down): the
    # mask fills the middle, the margin is empty
    assert p[0, 3, 16, 16] == 255 and p[0, 3, 16, 0] == 0 and p[0, 3, 0, 16] == 0
    np.testing.assert_array_equal(p[0, 3], p[0, 4])
    with pytest.raises(ValueError, match="patch_size"):
        _ranker(patch_size=8)


def test_a_patch_ranker_branch_equals_its_torch_network(ranked, tmp_path):
    """The convolutional ranker exported and grafted onto the file: onnxruntime equals torch; the detector
    feeds it patches; a refit replaces it (the MLP file of the fixture is the source)."""
    torch = pytest.importorskip("torch")
    from polenet.runtime.ranker import ranker_scores
    from polenet.train.fit_ranker import patch_ranker

    src, *_ = ranked
    r = len(feature_names())
    rng = np.random.default_rng(2)
    torch.manual_seed(0)
    net = patch_ranker(r, rng.normal(size=r), rng.uniform(0.5, 2, r)).eval()
    ranker = _ranker(patch_size=32, threshold=0.2)
    out = tmp_path / "patch.onnx"
    model, x, p = _graft_patch_ranker(src, out, net, ranker, rng, 9)
    with torch.no_grad():
        ref = net(torch.from_numpy(x), torch.from_numpy(p)).numpy()
    np.testing.assert_allclose(ranker_scores(model, x, p), ref, atol=1e-5)
    assert Ranker.from_metadata(model.metadata["ranker"]) == ranker
    assert model.output_names().count("ranker_scores") == 1
    assert {i.name for i in model.session.get_overridable_initializers()} == {"ranker_features", "ranker_patches"}
    img = cv2.imread(str(write_demo_pair(tmp_path / "demo") / "left.png"))
    res = Detector.load(str(out)).detect(img, None, keep_all=True)
    assert res.candidates and all(0.0 <= c.score <= 1.0 for c in res.candidates)
    # the network's own outputs are untouched by the graft
    plain = Detector.load(str(out), ranker=None).detect(img, None, keep_all=True)
    ref_plain = Detector.load("photos", ranker=None).detect(img, None, keep_all=True)
    assert [c.score for c in plain.candidates] == [c.score for c in ref_plain.candidates]


def test_box_deltas_and_refine_boxes_are_inverse_and_stay_in_the_image():
    from polenet.runtime.ranker import MAX_DELTA, box_deltas, refine_boxes

    boxes = np.array([[10, 20, 30, 120], [0, 0, 5, 5]], float)
    targets = np.array([[5, 10, 40, 150], [1, 1, 4, 4]], float)
    d = box_deltas(boxes, targets)
    np.testing.assert_allclose(d[0], [-0.25, -0.1, 0.5, 0.3])
    np.testing.assert_array_equal(refine_boxes(boxes, d, (200, 200)), targets)
    # clipped to the image, at least one pixel, deltas capped
    r = refine_boxes(boxes, np.array([[-9, -9, 9, 9], [5, 5, -9, -9]]), (50, 60))
    assert list(r[0]) == [0, 0, 50, 60] and r[1, 2] > r[1, 0] and r[1, 3] > r[1, 1]
    assert np.abs(box_deltas(boxes, targets * 100)).max() == MAX_DELTA
    with pytest.raises(ValueError, match="regress"):
        _ranker(regress=True)  # a box-regressing ranker needs patches
    r = _ranker(patch_size=32, regress=True)
    assert Ranker.from_metadata(r.to_json()) == r and "regress" not in _ranker().to_json()


def test_a_box_regressing_ranker_reports_its_boxes(ranked, tmp_path):
    """The regressing branch in onnxruntime equals torch (scores and deltas); the detector reports the
    moved box as the pole's bbox and the segment's own box as ``segment_bbox``."""
    torch = pytest.importorskip("torch")
    from polenet.runtime.ranker import ranker_scores, refine_boxes
    from polenet.train.fit_ranker import patch_ranker

    src, *_ = ranked
    r = len(feature_names())
    rng = np.random.default_rng(3)
    torch.manual_seed(0)
    net = patch_ranker(r, rng.normal(size=r), rng.uniform(0.5, 2, r), regress=True).eval()
    with torch.no_grad():  # a fixed move: every box 10 % wider on the right, 20 % taller at the top
        net.head[2].weight[1:].zero_()
        net.head[2].bias[1:] = torch.tensor([0.0, -0.2, 0.1, 0.0])
        net.head[2].bias[0] = 8.0  # and every proposal a pole
    ranker = _ranker(patch_size=32, threshold=0.2, regress=True)
    out = tmp_path / "regress.onnx"
    model, x, p = _graft_patch_ranker(src, out, net, ranker, rng, 7)
    with torch.no_grad():
        s_ref, d_ref = (t.numpy() for t in net(torch.from_numpy(x), torch.from_numpy(p)))
    s, d = ranker_scores(model, x, p, boxes=True)
    np.testing.assert_allclose(s, s_ref, atol=1e-5)
    np.testing.assert_allclose(d, d_ref, atol=1e-5)
    img = cv2.imread(str(write_demo_pair(tmp_path / "demo") / "left.png"))
    res = Detector.load(str(out)).detect(img, None)
    assert res.poles
    h, w = img.shape[:2]
    for pole in res.poles:
        seg = pole.extra["segment_bbox"]
        want = refine_boxes(np.array([seg], float), [[0.0, -0.2, 0.1, 0.0]], (w, h))[0]
        # the moved box of the segment's proposal (whose mask may have lost pixels to a better one)
        assert abs(pole.left.bbox[2] - pole.left.bbox[0]) >= (seg[2] - seg[0])
        assert pole.left.bbox[1] <= seg[1] and pole.left.bbox[3] >= seg[3] - 1
        assert pole.left.bbox[1] <= want[1] + 2
    assert "segment_bbox" in res.poles[0].to_json()


def test_the_regressing_fit_learns_to_move_boxes_onto_their_poles():
    """Proposals whose feature 3 is positive are poles cut short at the top (their labelled box is 3x as
    tall: IoU 0.33, not a match as they are), some others whole poles, the rest overlap nothing. The fit
    must learn to move the short boxes up, leave the whole ones (one move for all cannot match both),
    and score both as poles: a held-out AP50 on the moved boxes that no uniform move reaches."""
    torch = pytest.importorskip("torch")
    from polenet.train.fit_ranker import fit_patches

    rng = np.random.default_rng(0)

    def item():
        x = rng.normal(size=(48, len(feature_names()))).astype(np.float32)
        cols, rows = np.meshgrid(np.arange(8), np.arange(6))
        boxes = np.stack([cols.ravel() * 40 + 5, rows.ravel() * 100 + 60, cols.ravel() * 40 + 25,
                          rows.ravel() * 100 + 100], 1).astype(float)
        short, whole = x[:, 3] > 0, (x[:, 3] <= 0) & (x[:, 4] > 0)
        gt_box = np.zeros_like(boxes)
        gt_box[short | whole] = boxes[short | whole]
        gt_box[short, 1] -= 2.0 * (boxes[short, 3] - boxes[short, 1])
        iou = np.where(short, 1 / 3, np.where(whole, 1.0, 0.0))
        return {"features": x, "iou": iou, "boxes": boxes, "gt_box": gt_box, "gt": gt_box[short | whole],
                "size": (330, 700), "patches": rng.integers(0, 256, (48, 5, 16, 16)).astype(np.uint8)}

    items, held = [item() for _ in range(100)], [item() for _ in range(6)]
    net, ep, n_iou, ap, f1, thr = fit_patches(items, held, seed=0, regress=True)
    # unmoved, the short poles (two thirds of the poles) never match; moved all alike, the whole ones
    assert ap > 0.8 and f1 > 0.8
    x = np.concatenate([it["features"] for it in held])
    with torch.no_grad():
        s, d = (t.numpy() for t in net(torch.from_numpy(x), torch.from_numpy(np.concatenate([it["patches"] for it in held]))))
    short, whole = x[:, 3] > 0, (x[:, 3] <= 0) & (x[:, 4] > 0)
    # the top edge moves (the truth: -2 box heights), or not (0): one move for all would give both the same
    assert np.median(d[short, 1]) < -1.5 and np.abs(np.median(d[whole, 1])) < 0.6
    assert np.median(d[short, 1]) - np.median(d[whole, 1]) < -1.2
    assert np.abs(np.median(d[short | whole][:, [0, 2, 3]])) < 0.1  # the other edges stay


def test_an_ensemble_of_regressing_rankers_exports_as_their_mean(ranked, tmp_path):
    """``fit_ranker --ensemble K``'s net: the members' mean score and mean box deltas, one branch in
    onnxruntime equal to torch; mixing regressing and plain members is refused."""
    torch = pytest.importorskip("torch")
    from polenet.runtime.ranker import ranker_scores
    from polenet.train.fit_ranker import patch_ranker, ranker_ensemble

    src, *_ = ranked
    r = len(feature_names())
    rng = np.random.default_rng(4)
    torch.manual_seed(0)
    members = [patch_ranker(r, rng.normal(size=r), rng.uniform(0.5, 2, r), regress=True).eval() for _ in range(3)]
    with torch.no_grad():  # members that disagree on the box: their mean is none of them
        for k, m in enumerate(members):
            m.head[2].bias[1:] = torch.tensor([0.1 * k, -0.3 * k, 0.0, 0.2])
    net = ranker_ensemble(members)
    out = tmp_path / "ensemble.onnx"
    model, x, p = _graft_patch_ranker(src, out, net, _ranker(patch_size=32, regress=True), rng, 6)
    with torch.no_grad():
        each = [m(torch.from_numpy(x), torch.from_numpy(p)) for m in members]
    s, d = ranker_scores(model, x, p, boxes=True)
    np.testing.assert_allclose(s, np.mean([e[0].numpy() for e in each], 0), atol=1e-5)
    np.testing.assert_allclose(d, np.mean([e[1].numpy() for e in each], 0), atol=1e-5)
    assert np.abs(d[:, 1] - each[0][1].numpy()[:, 1]).min() > 0.05  # not the first member's alone
    with pytest.raises(ValueError, match="regress"):
        ranker_ensemble([members[0], patch_ranker(r, np.zeros(r), np.ones(r))])


def test_a_mirrored_ranker_averages_each_patch_and_its_mirror_image(ranked, tmp_path):
    """``fit_ranker --mirror``: every member also scores the patch mirrored left-right; the branch reports
    the mean of both views' scores and of their box deltas, the mirrored view's x moves mirrored back, in
    onnxruntime equal to torch; a box move to the left seen in the mirror is still a move to the left."""
    torch = pytest.importorskip("torch")
    from polenet.runtime.ranker import ranker_scores
    from polenet.train.fit_ranker import patch_ranker, ranker_ensemble

    src, *_ = ranked
    r = len(feature_names())
    rng = np.random.default_rng(6)
    torch.manual_seed(1)
    nets = [patch_ranker(r, rng.normal(size=r), rng.uniform(0.5, 2, r), regress=True, spatial=32).eval()
            for _ in range(2)]
    with torch.no_grad():  # the box moves depend on the patch's side (spatial cells), unequal edges
        for k, m in enumerate(nets):
            m.head[2].weight.normal_(0, 1.0)
            m.head[2].bias[1:] = torch.tensor([0.3, -0.1 * k, -0.2, 0.1])
    net = ranker_ensemble(nets, mirror=True)
    model, x, p = _graft_patch_ranker(src, tmp_path / "mirror.onnx", net, _ranker(patch_size=32, regress=True), rng, 5)
    p[:, :, :, :16] //= 4  # a dark left half: the two views differ
    with torch.no_grad():
        fx, fp = torch.from_numpy(x), torch.from_numpy(p)
        plain = [m(fx, fp) for m in nets]
        mirrored = [m(fx, fp.flip(3)) for m in nets]
    score = np.mean([o[0].numpy() for o in plain + mirrored], 0)
    back = [(lambda m: np.stack([-m[:, 2], m[:, 1], -m[:, 0], m[:, 3]], 1))(o[1].numpy()) for o in mirrored]
    deltas = np.mean([o[1].numpy() for o in plain] + back, 0)
    s, d = ranker_scores(model, x, p, boxes=True)
    np.testing.assert_allclose(s, score, atol=1e-5)
    np.testing.assert_allclose(d, deltas, atol=1e-5)
    assert np.abs(s - np.mean([o[0].numpy() for o in plain], 0)).max() > 1e-3  # the mirror view counts
    # a patch symmetric left-right: both views agree, so the moves are symmetric (left -x0 = right x1 ...)
    sym = np.concatenate([p[:, :, :, :16], p[:, :, :, :16][..., ::-1]], 3)
    _, ds = ranker_scores(model, x, np.ascontiguousarray(sym), boxes=True)
    np.testing.assert_allclose(ds[:, 0], -ds[:, 2], atol=1e-5)


def test_a_spatial_patch_ranker_sees_where_in_the_patch_the_pole_is(ranked, tmp_path):
    """``fit_ranker --spatial``: the last feature map's cells are flattened, not averaged, so the head
    weighs each cell on its own (a column on the patch's left and on its right score apart); exported,
    its scores and box deltas in onnxruntime equal torch's."""
    torch = pytest.importorskip("torch")
    from polenet.runtime.ranker import ranker_scores
    from polenet.train.fit_ranker import patch_ranker

    src, *_ = ranked
    r = len(feature_names())
    rng = np.random.default_rng(7)
    torch.manual_seed(0)
    net = patch_ranker(r, np.zeros(r), np.ones(r), regress=True, spatial=32).eval()
    assert net.head[0].in_features == 64 * 4 + r  # 32 px -> 2x2 cells of 64 channels
    model, x, p = _graft_patch_ranker(src, tmp_path / "spatial.onnx", net, _ranker(patch_size=32, regress=True), rng, 5)
    with torch.no_grad():
        s_t, d_t = net(torch.from_numpy(x), torch.from_numpy(p))
    s, d = ranker_scores(model, x, p, boxes=True)
    np.testing.assert_allclose(s, s_t.numpy(), atol=1e-5)
    np.testing.assert_allclose(d, d_t.numpy(), atol=1e-5)
    # a pole-like bright column on the left of the patch against the same column on the right
    left = np.zeros((1, 5, 32, 32), np.uint8)
    left[:, :, :, 4:10] = 255
    right = left[:, :, :, ::-1].copy()
    feats = np.zeros((1, r), np.float32)
    with torch.no_grad():
        net.head[0].weight.zero_()
        net.head[0].weight[0, :64 * 4] = torch.linspace(-1, 1, 64 * 4)
        a = [float(net(torch.from_numpy(feats), torch.from_numpy(q))[0]) for q in (left, right)]
    assert abs(a[0] - a[1]) > 1e-3


def test_collected_proposals_are_cached_and_collected_again_when_their_inputs_change(tmp_path, caplog):
    """fit_ranker --cache: the real collection (shipped photos network, the YOLO fixture) is written once,
    read back equal, and not used for other proposal settings, another model or a broken file."""
    pytest.importorskip("torch")
    import logging
    import shutil

    from polenet.train.fit_ranker import cached_collect

    data = tmp_path / "yolo"
    shutil.copytree(Path(__file__).parents[1] / "data" / "fixtures" / "yolo", data)
    cache = tmp_path / "proposals.pkl"
    sha = OnnxModel.load("photos").sha256
    r = _ranker(patch_size=16)
    caplog.set_level(logging.INFO, logger="polenet.train.fit_ranker")
    first = cached_collect("photos", sha, [str(data)], r, None, cache)
    assert cache.is_file() and "cached" in caplog.text
    caplog.clear()
    again = cached_collect("photos", sha, [str(data)], r, None, cache)
    assert "from the cache" in caplog.text
    assert len(again) == len(first) > 0
    for a, b in zip(first, again):
        assert a["group"] == b["group"]
        np.testing.assert_array_equal(a["boxes"], b["boxes"])
        np.testing.assert_array_equal(a["patches"], b["patches"])
    copy = tmp_path / "elsewhere" / "yolo"  # the same files copied (new times, another place): the same key
    shutil.copytree(data, copy, copy_function=shutil.copy)
    caplog.clear()
    cached_collect("photos", sha, [str(copy)], r, None, cache)
    assert "from the cache" in caplog.text
    lab = next((copy / "labels").glob("*.txt"))
    lab.write_text(lab.read_text() + "0 0.5 0.5 0.1 0.2\n")  # one label's bytes changed
    r2 = _ranker(patch_size=16, prob_cuts=(0.3,))
    for args in [(sha, r), (sha, r2), ("0" * 64, r2)]:  # each differs from the one before in one thing
        caplog.clear()
        cached_collect("photos", args[0], [str(copy)], args[1], None, cache)
        assert "collecting again" in caplog.text
    cache.write_bytes(b"not a pickle")
    caplog.clear()
    assert len(cached_collect("photos", sha, [str(data)], r, None, cache)) == len(first)
    assert "unreadable cache" in caplog.text
    with pytest.raises(InputError, match="a folder"):
        cached_collect("photos", sha, [str(data)], r, None, tmp_path)
    with pytest.raises(InputError, match="not a writable folder"):  # before the collection, not after it
        cached_collect("photos", sha, [str(data)], r, None, cache / "under-a-file.pkl")


def test_the_iou_target_fit_scores_the_better_placed_box_of_a_pole_higher():
    """Every proposal here is a pole's box, placed at IoU 0.5-1 (told by feature 2); suppression keeps the
    highest-scoring of overlapping boxes, so the score should follow the IoU. With ``iou_target`` it
    does; the binary target (all of them >= 0.5) has nothing to order them by."""
    torch = pytest.importorskip("torch")
    from polenet.train.fit_ranker import fit_patches

    rng = np.random.default_rng(0)

    def item():
        x = rng.normal(size=(40, len(feature_names()))).astype(np.float32)
        iou = np.where(x[:, 4] > 0.5, 0.0, 0.5 + 0.5 / (1 + np.exp(-2 * x[:, 2])))  # a fifth overlap nothing
        boxes = np.tile([10.0, 10.0, 30.0, 110.0], (40, 1))
        return {"features": x, "iou": iou, "boxes": boxes, "gt_box": boxes.copy(), "gt": boxes[:1],
                "size": (64, 128), "patches": rng.integers(0, 256, (40, 5, 16, 16)).astype(np.uint8)}

    items, held = [item() for _ in range(60)], [item() for _ in range(4)]
    x = np.concatenate([it["features"] for it in held])
    iou = np.concatenate([it["iou"] for it in held])
    pos = iou > 0
    p = torch.from_numpy(np.concatenate([it["patches"] for it in held]))

    def rank_corr(net):
        with torch.no_grad():
            s = net(torch.from_numpy(x), p).numpy()[pos]
        a, b = np.argsort(np.argsort(s)), np.argsort(np.argsort(iou[pos]))
        return float(np.corrcoef(a, b)[0, 1])

    soft = fit_patches(items, held, seed=0, iou_target=True, cosine=True)[0]  # (the decaying rate as well)
    hard = fit_patches(items, held, seed=0)[0]
    rs, rh = rank_corr(soft), rank_corr(hard)
    assert rs > 0.6 and rs > rh + 0.3, (rs, rh)


def test_fitted_rankers_join_as_their_ensemble_and_mismatched_files_are_refused(tmp_path, capsys):
    """``fit_ranker --join A --join B``: the convolutional rankers of two files (rebuilt from their branches
    by ``patch_rankers_of``, the folded batch norms included) become one branch that equals their mean in
    onnxruntime, collected and chosen on the real YOLO fixture with the shipped photos network; a file
    fitted on another network, with other proposal settings or without a patch ranker is one clear line,
    and --join with fitting flags or one file is refused."""
    torch = pytest.importorskip("torch")
    import shutil

    from polenet.runtime.ranker import ranker_scores
    from polenet.train.fit_ranker import add_branch, main, patch_branch_proto, patch_ranker, patch_rankers_of

    data = tmp_path / "yolo"
    shutil.copytree(Path(__file__).parents[1] / "data" / "fixtures" / "yolo", data)
    shutil.copy(data / "images" / "street_02.png", data / "images" / "b.png")  # a photo the split holds out
    shutil.copy(data / "labels" / "street_02.txt", data / "labels" / "b.txt")
    src = OnnxModel.load("photos")
    r = len(feature_names())
    rng = np.random.default_rng(5)
    torch.manual_seed(0)
    files, nets = [], []
    for k, spatial in enumerate((0, 16)):
        net = patch_ranker(r, rng.normal(size=r), rng.uniform(0.5, 2, r), regress=True, spatial=spatial)
        with torch.no_grad():  # batch norms that are not identities, members whose boxes disagree
            for m in net.cnn:
                if isinstance(m, torch.nn.BatchNorm2d):
                    m.running_mean.uniform_(-0.2, 0.2)
                    m.running_var.uniform_(0.5, 2.0)
                    m.weight.uniform_(0.5, 1.5)
            net.head[2].bias[1:] = torch.tensor([0.1 * k, -0.2 * k, 0.0, 0.1])
        nets.append(net.eval())
        files.append(tmp_path / f"member{k}.onnx")
        add_branch(Path(src.path), files[-1], None, None, _ranker(patch_size=16, regress=True),
                   {"source_sha256": src.sha256, "seed": k}, sub=patch_branch_proto(net, r, 16))
    x = rng.normal(size=(6, r)).astype(np.float32)
    p = rng.integers(0, 256, (6, 5, 16, 16)).astype(np.uint8)
    with torch.no_grad():
        each = [n(torch.from_numpy(x), torch.from_numpy(p)) for n in nets]
        back = patch_rankers_of(files[1])[0][0](torch.from_numpy(x), torch.from_numpy(p))
    np.testing.assert_allclose(back[0].numpy(), each[1][0].numpy(), atol=1e-5)
    np.testing.assert_allclose(back[1].numpy(), each[1][1].numpy(), atol=1e-5)

    out = tmp_path / "joined.onnx"
    base = ["photos", "--data", str(data), "--out", str(out)]
    assert main(base + ["--join", str(files[0]), "--join", str(files[1])]) == 0
    model = OnnxModel.load(str(out))
    s, d = ranker_scores(model, x, p, boxes=True)
    np.testing.assert_allclose(s, (each[0][0].numpy() + each[1][0].numpy()) / 2, atol=1e-5)
    np.testing.assert_allclose(d, (each[0][1].numpy() + each[1][1].numpy()) / 2, atol=1e-5)
    fit = model.metadata["ranker_fit"]
    assert fit["ensemble"] == 2 and fit["joined"] == [str(f) for f in files]
    assert [m["seed"] for m in fit["members"]] == [0, 1]
    got = Ranker.from_metadata(model.metadata["ranker"])
    assert (got.patch_size, got.regress, got.prob_cuts) == (16, True, (0.5,))
    assert len(patch_rankers_of(out)[0]) == 2  # a joined file is itself a member of a later join
    soft = tmp_path / "soft.onnx"  # --soft-nms: chosen on the held-out fifth only where it beats greedy NMS there
    assert main(base[:-1] + [str(soft), "--join", str(files[0]), "--join", str(files[1]), "--soft-nms"]) == 0
    sm = OnnxModel.load(str(soft))
    sigma = sm.metadata["ranker_fit"]["soft_nms"]
    assert Ranker.from_metadata(sm.metadata["ranker"]).soft_sigma == sigma and sigma in (0.0, 0.3, 0.5, 1.0)
    assert patch_rankers_of(soft)[1].soft_sigma == sigma
    kc = tmp_path / "kc.onnx"  # --keep-covered: one file, the flag stored
    assert main(base[:-1] + [str(kc), "--join", str(files[0]), "--keep-covered"]) == 0
    assert Ranker.from_metadata(OnnxModel.load(str(kc)).metadata["ranker"]).keep_covered
    from polenet.export.metadata import rewrite_metadata  # a member with a re-scoring: the join has none
    from polenet.runtime.rescore import FEATURES, Rescorer

    f = len(FEATURES)
    rs = Rescorer(FEATURES, np.zeros(f), np.ones(f), ((np.ones((f, 1)), np.zeros(1), np.ones(1), 0.0),))
    rewrite_metadata(files[0], tmp_path / "rescored.onnx", {"ranker": dataclasses.replace(
        Ranker.from_metadata(OnnxModel.load(str(files[0])).metadata["ranker"]), rescore=rs).to_json()})
    assert main(base[:-1] + [str(kc), "--join", str(tmp_path / "rescored.onnx"), "--keep-covered"]) == 0
    assert Ranker.from_metadata(OnnxModel.load(str(kc)).metadata["ranker"]).rescore is None
    views = tmp_path / "views.onnx"  # --flip / --scales: test-time views of one file, collected and chosen with them
    assert main(base[:-1] + [str(views), "--join", str(files[0]), "--flip", "--scales", "0.5"]) == 0
    vm = OnnxModel.load(str(views))
    got = Ranker.from_metadata(vm.metadata["ranker"])
    assert got.flip and got.scales == (0.5,) and got.prob_cuts == (0.5,)
    assert vm.metadata["ranker_fit"]["flip"] is True and vm.metadata["ranker_fit"]["scales"] == [0.5]
    assert vm.metadata["ranker_fit"]["images"] == vm.metadata["ranker_fit"]["held_out_images"]  # held-out only
    assert main(base + ["--join", str(files[1]), "--mirror"]) == 0  # one file, both views of each patch
    model = OnnxModel.load(str(out))
    assert model.metadata["ranker_fit"]["mirror"] is True
    s, _ = ranker_scores(model, x, p, boxes=True)
    with torch.no_grad():
        flipped = nets[1](torch.from_numpy(x), torch.from_numpy(p).flip(3))[0].numpy()
    np.testing.assert_allclose(s, (each[1][0].numpy() + flipped) / 2, atol=1e-5)

    capsys.readouterr()
    out.unlink()
    import onnx
    from onnx import numpy_helper

    other_net = onnx.load(src.path)  # another network: one of its weights changed
    t = next(t for t in other_net.graph.initializer if t.name.startswith("perception.") and t.dims)
    t.CopyFrom(numpy_helper.from_array(numpy_helper.to_array(t) * 1.01, t.name))
    onnx.save(other_net, tmp_path / "other-net.onnx")
    other, same = tmp_path / "other.onnx", tmp_path / "same.onnx"
    add_branch(tmp_path / "other-net.onnx", other, None, None, _ranker(patch_size=16, regress=True),
               {"source_sha256": "0" * 64}, sub=patch_branch_proto(nets[0], r, 16))
    # fitted on another file of the same network (the file given has a ranker of its own, say): joined
    add_branch(Path(src.path), same, None, None, _ranker(patch_size=16, regress=True), {"source_sha256": "1" * 64},
               sub=patch_branch_proto(nets[0], r, 16))
    assert main(base + ["--join", str(files[1]), "--join", str(same)]) == 0 and out.exists()
    capsys.readouterr()
    out.unlink()
    # a member with test-time views of its own joins one without (the join's own --scales / --flip decide)
    assert main(base + ["--join", str(files[1]), "--join", str(views)]) == 0 and out.exists()
    assert not Ranker.from_metadata(OnnxModel.load(str(out)).metadata["ranker"]).flip
    capsys.readouterr()
    out.unlink()
    cuts = tmp_path / "cuts.onnx"
    add_branch(Path(src.path), cuts, None, None, _ranker(patch_size=16, regress=True, prob_cuts=(0.3,)),
               {"source_sha256": src.sha256}, sub=patch_branch_proto(nets[0], r, 16))
    for bad, says in ((other, "fitted on another network"), (cuts, "settings or working size differ"),
                      (tmp_path / "none.onnx", "none.onnx"), (Path(OnnxModel.load("hand-tuned").path), "no ranker")):
        assert main(base + ["--join", str(files[0]), "--join", str(bad)]) == 2
        line = capsys.readouterr().out.strip()
        assert says in line and "\n" not in line
    for extra in (["--join", str(files[0])], ["--join", str(files[0]), "--join", str(files[1]), "--patches", "16"]):
        with pytest.raises(SystemExit):
            main(base + extra)
        assert "--join takes two or more files" in capsys.readouterr().err
    assert not out.exists()


def test_out_of_fold_proposals_come_from_the_model_that_never_saw_the_photo(tmp_path, capsys):
    """``fit_ranker --fold-model A --fold-model B``: each photo's proposals are those of the file of its
    fold (``fold_of(source, 2)``), checked against each file's own collection (the demo pair's views);
    the cache keeps them apart from the plain collection; one fold file is refused."""
    pytest.importorskip("torch")
    import onnx
    from onnx import numpy_helper

    from polenet.data.dataset import fold_of, load_dataset
    from polenet.train.fit_ranker import cached_collect, collect, main

    src = OnnxModel.load("photos")
    other = onnx.load(src.path)  # a second network: its pixel logits raised (other probabilities and features)
    for t in other.graph.initializer:
        if t.name == "perception.pixelnet.body.head.bias":
            t.CopyFrom(numpy_helper.from_array(numpy_helper.to_array(t) + 1.5, t.name))
    onnx.save(other, tmp_path / "other.onnx")
    folds = (str(src.path), str(tmp_path / "other.onnx"))
    data = tmp_path / "yolo"  # the demo pair's two views as photos of a YOLO set, one in each fold
    (data / "images").mkdir(parents=True)
    (data / "labels").mkdir()
    demo = write_demo_pair(tmp_path / "demo")
    for view in ("left", "right"):
        cv2.imwrite(str(data / "images" / f"{view}_a.png"), cv2.imread(str(demo / f"{view}.png")))
        (data / "labels" / f"{view}_a.txt").write_text("0 0.5 0.5 0.1 0.8\n")
    data = str(data)
    r = _ranker(patch_size=16)
    each = [collect(f, [data], r) for f in folds]
    oof = collect(src.path, [data], r, fold_models=folds)
    sources = [it.source for it in load_dataset(data)]
    assert [fold_of(s, 2) for s in sources] == [0, 1]  # left_a, right_a
    assert any(not np.array_equal(a["features"], b["features"]) for a, b in zip(*each))  # the files differ
    for i, (it, s) in enumerate(zip(oof, sources)):
        want = each[fold_of(s, 2)][i]
        np.testing.assert_array_equal(it["features"], want["features"])
        np.testing.assert_array_equal(it["boxes"], want["boxes"])
    cache = tmp_path / "c.pkl"
    plain = cached_collect(src.path, src.sha256, [data], r, None, cache)
    again = cached_collect(src.path, src.sha256, [data], r, None, cache, folds)  # not the plain cache's
    assert [len(a["boxes"]) for a in again] == [len(a["boxes"]) for a in oof]
    assert any(not np.array_equal(a["features"], b["features"]) for a, b in zip(plain, again))
    with pytest.raises(SystemExit):
        main(["photos", "--data", data, "--out", str(tmp_path / "o.onnx"), "--fold-model", folds[0]])
    assert "--fold-model takes one file per fold" in capsys.readouterr().err
