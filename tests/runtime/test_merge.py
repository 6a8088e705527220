"""Collinear fragments of one pole joined by polenet.runtime.merge, scored by the shipped model's real classifier."""
from __future__ import annotations

import numpy as np
import pytest

from polenet.runtime.features import label_top_k, score_segments, segment_features
from polenet.runtime.merge import merge_collinear
from polenet.runtime.model import OnnxModel


@pytest.fixture(scope="module")
def model():
    return OnnxModel.load("stereo")


#: the decision threshold of these tests: the shipped classifier scores these synthetic rectangles
#: 0.79-0.84 (session 8's stereo; session 6's 0.81-0.94): the merge's rules are under test here, not
#: where the model puts its operating point
THRESHOLD = 0.75


def _run(model, mask, threshold=None):
    thr = THRESHOLD if threshold is None else threshold
    prob = mask.astype(np.float32) * 0.9
    labels, stats = label_top_k(mask, 16, 50)
    feats, _ = segment_features(labels, len(stats), stats, prob)
    scores = score_segments(model, feats)
    out = merge_collinear(labels, stats, scores, thr, lambda f: score_segments(model, f), prob)
    return (labels, stats, scores), out, thr


def _blank():
    return np.zeros((494, 768), np.uint8)


def test_a_pole_cut_across_is_one_segment_again(model):
    mask = _blank()
    mask[100:250, 300:330] = 1       # above its cross-arm
    mask[262:450, 301:331] = 1       # below it
    mask[200:400, 600:640] = 1       # another body, elsewhere
    (_, stats0, scores0), (labels, stats, scores, groups), thr = _run(model, mask)
    assert len(stats0) == 3 and (scores0 >= thr).all()
    assert len(stats) == 2 and sorted(len(g) for g in groups) == [1, 2]
    k = next(i for i, g in enumerate(groups) if len(g) == 2)
    x, y, w, h, area = stats[k]
    assert (x, y, x + w, y + h) == (300, 100, 331, 450)
    assert area == 150 * 30 + 188 * 30 == int((labels == k + 1).sum())
    assert scores[k] >= thr
    # labels are 1..n', nothing lost
    assert set(np.unique(labels)) == {0, 1, 2} and int((labels > 0).sum()) == int(mask.sum())


@pytest.mark.parametrize("second, why", [
    ((slice(262, 450), slice(360, 390)), "beside the line, not on it"),
    ((slice(262, 450), slice(305, 310)), "a sixth of the width"),
    ((slice(420, 480), slice(300, 330)), "170 px below: a gap of 5.7 widths"),
])
def test_fragments_off_the_line_stay_apart(model, second, why):
    mask = _blank()
    mask[100:250, 300:330] = 1
    mask[second] = 1
    (_, stats0, _), (_, stats, _, groups), _ = _run(model, mask)
    assert len(stats) == len(stats0) == 2, why
    assert all(len(g) == 1 for g in groups)


def test_only_accepted_segments_grow(model):
    mask = _blank()
    mask[100:250, 300:330] = 1
    mask[262:450, 301:331] = 1
    (_, stats0, _), (_, stats, _, groups), _ = _run(model, mask, threshold=1.01)  # nothing is accepted
    assert len(stats) == len(stats0) == 2 and all(len(g) == 1 for g in groups)


def test_a_single_segment_is_returned_unchanged(model):
    mask = _blank()
    mask[100:250, 300:330] = 1
    (labels0, stats0, scores0), (labels, stats, scores, groups), _ = _run(model, mask)
    assert np.array_equal(labels, labels0) and np.array_equal(stats, stats0) and groups == [[0]]
    assert np.allclose(scores, scores0)


def test_detector_merge_switch_and_cli_flag(tmp_path):
    import json

    from polenet import Detector
    from polenet.cli.main import main

    assert Detector.load("stereo").merge is True
    assert Detector.load("stereo", merge=False).merge is False
    # the demo pole is one segment: merging or not, the same pole
    assert main(["detect", "--demo", str(tmp_path / "a")]) == 0
    assert main(["detect", "--demo", str(tmp_path / "b"), "--no-merge"]) == 0
    a = json.loads(next((tmp_path / "a").glob("*.json")).read_text())
    b = json.loads(next((tmp_path / "b").glob("*.json")).read_text())
    assert len(a["poles"]) == len(b["poles"]) == 1
    assert a["poles"][0]["left"]["bbox"] == b["poles"][0]["left"]["bbox"]
