"""The plain-OpenCV peer and the speed benchmark, on rendered pairs."""
from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from polenet.cli.main import main
from polenet.evaluate import peer as P
from polenet.evaluate import speed as S


def test_inrange_bounds_plain_and_wrapping():
    (lo, hi), = P.bounds_to_inrange(P.HAND_TUNED_BOUNDS)
    # 2.827..4.524 rad = 162..259.2 degrees = 81..129.6 on OpenCV's 0..179 scale
    assert lo.tolist() == [81, 0, 13] and hi.tolist() == [129, 255, 242]
    wrap = dict(P.HAND_TUNED_BOUNDS, hue_low=5.5, hue_high=0.5)
    (lo1, hi1), (lo2, hi2) = P.bounds_to_inrange(wrap)
    # 5.5 rad = 157.56 -> 158; width (0.5 - 5.5) mod 2π = 1.2832 rad = 36.76 -> end 194.3 -> 14 after wrapping
    assert (lo1[0], hi1[0], lo2[0], hi2[0]) == (158, 179, 0, 14)
    with pytest.raises(ValueError, match="hue_low"):
        P.bounds_to_inrange({"hue_high": 1.0})


def test_inrange_matches_opencv_pixels():
    """Pixels just inside and outside the hue window, through the peer's ranges and cv2.inRange."""
    hsv = np.array([[[80, 100, 100], [81, 100, 100], [129, 100, 100], [130, 100, 100], [100, 100, 12],
                     [100, 100, 13]]], np.uint8)
    bgr = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)
    peer = P.OpenCVPeer()
    got = cv2.inRange(cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV), *peer.ranges[0]).reshape(-1) > 0
    back = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV).reshape(-1, 3)
    expect = (back[:, 0] >= 81) & (back[:, 0] <= 129) & (back[:, 2] >= 13) & (back[:, 2] <= 242)
    np.testing.assert_array_equal(got, expect)
    assert expect.tolist()[:4] == [False, True, True, False]


def test_axis_angle_and_rule():
    def angle(mask):
        return P.segment_axis_angle(cv2.moments(mask.astype(np.uint8), binaryImage=True))

    m = np.zeros((60, 60), np.uint8)
    m[5:55, 28:32] = 1
    assert angle(m) == pytest.approx(90.0)
    assert angle(m.T) == pytest.approx(0.0)
    diag = np.eye(60, dtype=np.uint8)[::-1]  # from bottom-left to top-right: 45 degrees with v down
    assert angle(diag) == pytest.approx(45.0)
    assert P.rule_score(0.5, 90.0, 0.6) > 0.99
    assert P.rule_score(1 / 6, 0.0, 0.2) < 0.01  # a square is not a pole
    assert P.rule_score(0.5, 60.0, 0.6) < 0.01  # leaning 30 degrees


def test_peer_detects_and_triangulates_the_builtin_pair():
    left, right = P.synthetic_pair()
    rig = S.default_rig()
    res = P.OpenCVPeer(rig=rig).detect(left, right, keep_all=True)
    assert len(res.poles) == 1
    pole = res.poles[0]
    # the pair is drawn with a 16 px disparity: Z = f B / d = 800 * 0.12 / 16 = 6 m (position is on the axis,
    # one radius behind the surface)
    assert pole.position[2] == pytest.approx(6.0, abs=0.3)
    assert pole.inclination_deg < 2.0
    assert set(P.stage_names(True)) <= set(res.timing_ms)
    assert all(c.mask.shape == left.shape[:2] for c in res.candidates)
    doc = res.to_json()
    assert doc["poles"][0]["left"]["axis_angle_deg"] == pytest.approx(90.0, abs=2.0)
    with pytest.raises(Exception, match="768x494"):
        P.OpenCVPeer(rig=rig).detect(left[:100, :100].copy(), right[:100, :100].copy())


def test_peer_without_right_image_has_no_3d():
    left, _ = P.synthetic_pair()
    res = P.OpenCVPeer(rig=S.default_rig()).detect(left)
    assert len(res.poles) == 1 and res.poles[0].position is None
    assert "rectify" not in res.timing_ms


def test_speed_worker_in_process():
    doc = S.worker("opencv-peer", None, limit=1, repeats=4, warmup=1, cores=None)
    assert doc["image_size"] == [768, 494]
    assert 0 < doc["end_to_end_ms"]["min"] <= doc["end_to_end_ms"]["median"] <= doc["end_to_end_ms"]["p90"]
    assert doc["pairs_per_s"] == pytest.approx(1e3 / doc["end_to_end_ms"]["median"])
    assert {"hsv", "canny", "hough", "components", "match"} <= set(doc["stages_ms"])
    assert doc["peak_tracemalloc_mb"] > 0.3  # at least the HSV image of one 768x494 frame (1.1 MB) passes through
    assert doc["peak_rss_mb"] > 10
    assert doc["poles_per_pair"] == 1.0


def test_learned_model_finds_the_builtin_pole_within_the_spec():
    """The speed benchmark's default pair must exercise the whole pipeline: the shipped model reports
    its pole with a diameter inside the default spec."""
    from polenet.runtime.detector import Detector

    left, right = P.synthetic_pair()
    res = Detector.load("stereo", rig=S.default_rig()).detect(left, right)
    assert len(res.poles) == 1 and res.poles[0].diameter is not None
    assert 0.18 <= res.poles[0].diameter <= 0.40 and res.poles[0].position[2] == pytest.approx(6.0, abs=0.5)


def test_bench_speed_command_writes_json(tmp_path, capsys):
    out = tmp_path / "speed.json"
    rc = main(["bench", "speed", "--model", "opencv-peer", "--repeats", "3", "--warmup", "1", "--json", str(out)])
    assert rc == 0
    doc = json.loads(out.read_text())
    (row,) = doc["contenders"]
    assert row["contender"] == "opencv-peer" and math.isfinite(row["end_to_end_ms"]["median"])
    text = capsys.readouterr().out
    assert "opencv-peer" in text and "ms/pair" in text


def test_compare_to_peer_by_hand():
    rows = [{"contender": "stereo", "end_to_end_ms": {"median": 30.0}, "pairs_per_s": 1e3 / 30},
            {"contender": "fast", "end_to_end_ms": {"median": 12.0}, "pairs_per_s": 1e3 / 12},
            {"contender": "broken", "error": "no model"},
            {"contender": "opencv-peer", "end_to_end_ms": {"median": 10.0}, "pairs_per_s": 100.0}]
    v = S.compare_to_peer(rows)
    assert set(v) == {"stereo", "fast"}
    assert v["stereo"]["ratio_to_peer"] == pytest.approx(3.0)
    assert v["stereo"]["within_ratio"] is False and v["stereo"]["meets_rate"] is True  # 33.3 pairs/s
    assert v["fast"]["ratio_to_peer"] == pytest.approx(1.2) and v["fast"]["within_ratio"] is True
    no_peer = S.compare_to_peer(rows[:1])
    assert no_peer["stereo"]["ratio_to_peer"] is None and no_peer["stereo"]["within_ratio"] is None
    full = [r if "error" in r else {"pairs": "p", "image_size": [768, 494], "cores": 2, "repeats": 5, "warmup": 1,
                                    "peak_tracemalloc_mb": 1.0, "peak_rss_mb": 50.0, "stages_ms": {}, "poles_per_pair": 1.0,
                                    **r, "end_to_end_ms": {**r["end_to_end_ms"], "p90": r["end_to_end_ms"]["median"]}}
            for r in rows]
    text = S.format_table({"contenders": full, "verdicts": v, "machine": {}})
    assert "3.00x the peer" in text and "NOT met" in text and "failed: no model" in text


def test_bounds_from_metadata():
    flat = {k: float(i) for i, k in enumerate(P.BOUND_KEYS)}
    assert P.peer_bounds_from(flat) == flat
    assert P.peer_bounds_from({"learned_bounds": flat, "decision_threshold": 0.5}) == flat
    assert P.peer_bounds_from({"learned_bounds": json.dumps(flat)}) == flat
    assert P.peer_bounds_from({"learned_bounds": {"hue_low": 1.0}}) is None
    assert P.peer_bounds_from(None) is None
