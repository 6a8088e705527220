"""``polenet evaluate`` end to end on rendered stereo scenes with exact truth, scored with the OpenCV peer.

The scenes (conftest.py) hold one pole each, at Z = 4 m and Z = 7 m, and one square pole-coloured
block; so the right answer is known: 2 poles found, the block rejected.
"""
from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest

from polenet.cli.main import main
from polenet.evaluate import run as R


def _evaluate(ds, out, *extra) -> dict:
    rc = main(["evaluate", str(ds), "--model", "opencv-peer", "--out-dir", str(out), "--no-progress", *extra])
    assert rc == 0
    return json.loads((out / "report.json").read_text())


@pytest.fixture(scope="module")
def report(stereo_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    return out, _evaluate(stereo_dataset, out)


def test_detection_figures(report):
    _, doc = report
    (m,) = doc["models"]
    assert m["model"] == "opencv-peer"
    assert m["labelled_poles"] == 2
    assert (m["detection"]["tp"], m["detection"]["fp"], m["detection"]["fn"]) == (2, 0, 0)
    assert m["ap50_coco"] == pytest.approx(1.0) and m["ap50_voc"] == pytest.approx(1.0)
    c = m["confusion"]["counts"]
    assert c == {"pole": {"detected": 2, "rejected": 0}, "not_pole": {"detected": 0, "rejected": 1}}
    assert set(m["by_light"]) == {"normal", "harsh"}
    assert m["by_light"]["harsh"]["recall"] == 1.0
    assert m["by_distance"]["2-5 m"] == {"labelled": 1, "detected": 1, "recall": 1.0, "false_positives": 0}
    assert m["by_distance"]["5-10 m"]["labelled"] == 1
    assert m["by_distance"]["10-15 m"]["labelled"] == 0
    assert doc["dataset"]["with_truth"] == 2 and doc["dataset"]["pairs"] is True


def test_3d_errors_against_truth(report):
    _, doc = report
    e = doc["models"][0]["errors_3d"]
    # the stereo bound at 4 m with f = 400 px, B = 0.12 m is 16 * 0.25 / 48 = 8.3 cm
    near = e["depth"]["2-5 m"]
    assert near["n"] == 1 and near["median"] < 0.05
    assert e["depth_ratio"]["2-5 m"]["median"] == pytest.approx(near["median"] / (16 * 0.25 / 48), rel=1e-6)
    assert e["position"]["5-10 m"]["n"] == 1 and e["position"]["5-10 m"]["median"] < 0.3
    assert e["inclination"]["all"]["median"] < 3.0  # true poles are vertical
    assert e["diameter"]["all"]["n"] == 2


def test_report_files(report):
    out, doc = report
    for f in ("report.md", "report.json", "pr_curves.png", "hsv_bounds.png", "error_vs_distance.png"):
        assert (out / f).is_file() and (out / f).stat().st_size > 0, f
    md = (out / "report.md").read_text()
    assert "Table 3" in md and "AP 0.79" in md and "AP 0.722" in md and "40, pole rejected 0" in md
    assert "| `opencv-peer` |" in md
    assert [r["value"] for r in doc["reference"]] == [1.0, 0.9, 0.79, 0.722]
    assert doc["figures"]["worst_cases"] == {"opencv-peer": None}  # no error: no grid


def test_deterministic(stereo_dataset, report, tmp_path):
    _, first = report
    second = _evaluate(stereo_dataset, tmp_path)

    def strip(d):
        if isinstance(d, dict):
            return {k: strip(v) for k, v in d.items() if k not in ("seconds_per_image", "seconds", "command")}
        if isinstance(d, list):
            return [strip(v) for v in d]
        return d

    assert strip(first) == strip(second)


def test_axis_rule_rescues_a_badly_cut_label(stereo_dataset, tmp_path):
    """Labels four times too wide: box IoU < 0.5, so only the projected-axis rule matches them."""
    ds = tmp_path / "ds"
    shutil.copytree(stereo_dataset, ds)
    coco = json.loads((ds / "annotations.json").read_text())
    for a in coco["annotations"]:
        x, y, w, h = a["bbox"]
        nx0, nx1 = max(0.0, x - 1.5 * w), min(384.0, x + 2.5 * w)
        a["bbox"] = [nx0, y, nx1 - nx0, h]
        a["segmentation"] = [[nx0, y, nx1, y, nx1, y + h, nx0, y + h]]
    (ds / "annotations.json").write_text(json.dumps(coco))
    with_axis = _evaluate(ds, tmp_path / "a")["models"][0]
    without = _evaluate(ds, tmp_path / "b", "--no-axis-rule")["models"][0]
    assert (without["detection"]["tp"], without["detection"]["fp"], without["detection"]["fn"]) == (0, 2, 2)
    assert (with_axis["detection"]["tp"], with_axis["detection"]["fn"]) == (2, 0)
    assert with_axis["matched_by_axis_rule"] == 2


def test_limit_and_bins(stereo_dataset, tmp_path):
    doc = _evaluate(stereo_dataset, tmp_path, "--limit", "1", "--bins", "0-6,6-20")
    m = doc["models"][0]
    assert doc["dataset"]["images"] == 1 and m["labelled_poles"] == 1
    assert set(m["by_distance"]) == {"0-6 m", "6-20 m", "unknown"}


@pytest.mark.parametrize("argv, needle", [
    (["--limit", "0"], "--limit must be positive"),
    (["--bins", "5-2"], "low < high"),
    (["--threshold", "1.5"], "--threshold must be in [0, 1]"),
])
def test_usage_errors(stereo_dataset, tmp_path, capsys, argv, needle):
    rc = main(["evaluate", str(stereo_dataset), "--model", "opencv-peer", "--out-dir", str(tmp_path), *argv])
    assert rc == 2
    assert needle in capsys.readouterr().err


def test_threshold_overrides_the_models_own(stereo_dataset, tmp_path):
    """--threshold replaces each polenet model's decision threshold: recorded in the report, and at 1.0
    nothing is accepted where the model's own threshold finds both poles (the peer keeps its rule)."""
    out = tmp_path / "own"
    assert main(["evaluate", str(stereo_dataset), "--model", "stereo", "--out-dir", str(out), "--no-progress"]) == 0
    own = json.loads((out / "report.json").read_text())["models"][0]
    out = tmp_path / "strict"
    assert main(["evaluate", str(stereo_dataset), "--model", "stereo", "--model", "opencv-peer", "--out-dir", str(out),
                 "--no-progress", "--threshold", "1.0", "--verify-threshold", "1.0"]) == 0
    doc = json.loads((out / "report.json").read_text())
    strict, peer = doc["models"]
    assert own["detection"]["tp"] >= 1 and own["model_info"]["threshold"] < 1.0
    assert own["model_info"]["verify_threshold"] == pytest.approx(own["model_info"]["threshold"])  # off
    assert strict["model_info"]["threshold"] == 1.0 and strict["model_info"]["verify_threshold"] == 1.0
    assert strict["detection"]["tp"] == 0 and strict["detection"]["fn"] == strict["labelled_poles"]
    assert peer["detection"]["tp"] == 2
    assert "--threshold 1 --verify-threshold 1" in doc["command"]


def test_missing_dataset_is_one_line_error(tmp_path, capsys):
    rc = main(["evaluate", str(tmp_path / "nothing"), "--model", "opencv-peer", "--out-dir", str(tmp_path / "o")])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nothing" in err[0] and "does not exist" in err[0]


def test_bad_truth_json_names_the_file(stereo_dataset, tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(stereo_dataset, ds)
    (ds / "scene_0000" / "truth.json").write_text("{not json")
    with pytest.raises(R.InputError, match="truth.json: not valid JSON"):
        R.read_truth(ds / "scene_0000" / "truth.json")


def test_pole_errors_by_hand(rig):
    truth = {"base": [0.0, 1.0, 4.0], "top": [0.0, -3.0, 4.0], "radius_bottom_m": 0.13, "radius_top_m": 0.09,
             "inclination_deg": 0.0}
    # reported 5 cm too far, at the height y = -1 (middle of the pole: true diameter 0.22)
    pred = {"position": [0.0, -1.0, 4.05], "diameter": 0.25, "inclination_deg": 1.5, "axis": [0.0, -1.0, 0.0]}
    ray = np.array([0.0, -1.0, 4.0])  # the centroid's ray hits the axis at y = -1
    e = R.pole_errors(pred, truth, rig, ray)
    assert e["position"] == pytest.approx(0.05)
    assert e["depth_signed"] == pytest.approx(0.05)
    assert e["depth_ratio"] == pytest.approx(0.05 / (16 * 0.25 / (400 * 0.12)))
    assert e["diameter"] == pytest.approx(0.03)
    assert e["inclination"] == pytest.approx(1.5)
    assert e["axis"] == pytest.approx(0.0, abs=1e-6)
    none = R.pole_errors({"position": None, "diameter": None}, truth, rig, None)
    assert none["position"] is None and none["diameter"] is None


def test_crossarm_errors_by_hand():
    truth = {"center": [0.0, -2.0, 4.0], "normal": [0.0, 0.0, 1.0],  # points away: flipped to face the cameras
             "holes": [[-0.4, -2.0, 4.0], [0.0, -2.0, 4.0], [0.4, -2.0, 4.0]],
             "nuts": [[-0.75, -2.0, 4.0], [0.75, -2.0, 4.0]], "in_view_left": True, "in_view_right": True}
    pred = [{"holes": [{"position": [0.01, -2.0, 4.0]}, {"position": [0.4, -2.02, 4.0]}, {"position": None}],
             "nuts": [{"position": [0.75, -2.0, 4.03]}, {"position": [-0.6, -2.0, 4.0]}],
             "screw_direction": [0.0, math.sin(math.radians(2)), -math.cos(math.radians(2))]}]
    e = R.crossarm_errors(pred, truth)
    assert e["found"] and e["holes_true"] == 3 and e["holes_found"] == 2
    assert sorted(e["hole_errors"]) == pytest.approx([0.01, 0.02])
    assert e["nuts_found"] == 1 and e["nut_errors"] == pytest.approx([0.03])  # -0.6 is 15 cm off: beyond the gate
    assert e["screw_direction"] == pytest.approx(2.0)
    assert R.crossarm_errors([], {**truth, "in_view_right": False}) is None
    missed = R.crossarm_errors([], truth)
    assert missed["found"] is False and missed["holes_found"] == 0


def test_holes_outside_an_image_are_not_in_view(rig):
    """An arm cut by the image border: its holes outside either image are counted apart (in-view recall)."""
    w, h = rig.image_size
    holes = [[-0.4, -0.2, 4.0], [0.0, -0.2, 4.0], [0.4, -0.2, 4.0], [2.5, -0.2, 4.0],  # the last: off the right
             [0.0, -0.2, -1.0]]  # behind the cameras
    assert R.holes_in_view(np.array(holes), rig, (w, h)).tolist() == [True, True, True, False, False]
    # a hole just inside the left image but outside the right one (the right camera sits 0.12 m to the right)
    u_left = 2.0  # px
    x = (u_left - rig.K1[0, 2]) * 4.0 / rig.K1[0, 0]
    assert R.holes_in_view(np.array([[x, -0.2, 4.0]]), rig, (w, h)).tolist() == [False]
    truth = {"center": [0.0, -0.2, 4.0], "normal": [0.0, 0.0, -1.0], "holes": holes[:4], "nuts": [],
             "in_view_left": True, "in_view_right": True}
    pred = [{"holes": [{"position": [0.0, -0.2, 4.01]}, {"position": [0.4, -0.2, 4.0]}], "nuts": []}]
    e = R.crossarm_errors(pred, truth, rig, (w, h))
    assert (e["holes_true"], e["holes_found"], e["holes_in_view"], e["holes_found_in_view"]) == (4, 2, 3, 2)
    # without the rig every hole counts as in view (the old figure)
    e = R.crossarm_errors(pred, truth)
    assert (e["holes_in_view"], e["holes_found_in_view"]) == (4, 2)


def test_prediction_records_tie_poles_to_candidates():
    from polenet.runtime.result import Candidate

    m1 = np.zeros((50, 50), bool)
    m1[5:45, 10:14] = True
    m2 = np.zeros((50, 50), bool)
    m2[20:30, 30:40] = True
    cands = [Candidate(0.9, [10, 5, 14, 45], m1), Candidate(0.3, [30, 20, 40, 30], m2)]
    poles_json = [
        # the runtime refined the box a little: tied by equal score
        {"score": 0.9, "left": {"bbox": [9, 5, 14, 45], "centroid": [11.5, 25.0], "axis_angle_deg": 90.0}},
        # no candidate overlaps: scored as its own record
        {"score": 0.8, "left": {"bbox": [0, 0, 3, 3], "centroid": [1.5, 1.5], "axis_angle_deg": 45.0}},
    ]
    recs = R.prediction_records(poles_json, [], cands)
    assert [r["pole"] for r in recs] == [0, None, 1]
    assert recs[0]["bbox"] == [9.0, 5.0, 14.0, 45.0] and recs[0]["mask"] is m1
    assert recs[1]["centroid"] == pytest.approx([34.5, 24.5]) and recs[1]["angle"] == pytest.approx(0.0)
    assert recs[2]["bbox"] == [0.0, 0.0, 3.0, 3.0]
    # without candidates the poles are the records
    assert [r["pole"] for r in R.prediction_records(poles_json, [], None)] == [0, 1]


def test_truth_distance_of_a_pole_seen_from_above(rig):
    """A bucket camera looking down a slanted pole whose base lies behind it: binned by the part in view.

    The axis runs from (0, 8, -4) (behind the camera) to (0, -0.5, 4); the box's middle row, v = 128 (the
    principal row, y = 0), sees the axis where Y = 0: t = 8 / 8.5, Z = -4 + 8 t = 3.53 m.
    """
    pole = {"base": [0.0, 8.0, -4.0], "top": [0.0, -0.5, 4.0], "target": True}
    box = [180.0, 0.0, 204.0, 256.0]
    assert R.truth_axis_2d(pole, rig) is None  # the projected axis does not exist
    assert R.truth_pole_distance(pole, None, box, rig) == pytest.approx(-4.0 + 8.0 * 8.0 / 8.5)
    # without the rig: the mean Z of the axis's ends in front of the camera, never a negative depth
    assert R.truth_pole_distance(pole, None, box) == pytest.approx(4.0)
    # an upright pole: the same Z from the 3D solve as from the projected axis
    upright = {"base": [0.0, 1.0, 4.0], "top": [0.0, -3.0, 6.0]}
    ax = R.truth_axis_2d(upright, rig)
    z3 = R.truth_pole_distance(upright, ax, [150.0, 40.0, 230.0, 200.0], rig)
    assert 4.0 < z3 < 6.0
    # row 120 is y_n = -0.02: Y(t) = 1 - 4t = -0.02 (4 + 2t) -> t = 1.08 / 3.96
    assert z3 == pytest.approx(4.0 + 2.0 * 1.08 / 3.96)


def test_the_datasets_pole_spec_is_the_one_evaluated_with(stereo_dataset, tmp_path, capsys):
    """A dataset made for another pole (its ``pole-spec.yaml``) is measured with that pole's gate, arm and nuts."""
    from polenet.spec import PoleSpec

    ds = tmp_path / "ds"
    shutil.copytree(stereo_dataset, ds)
    assert R.dataset_spec(ds) is None  # no file: the default
    PoleSpec.shipped("mexican-concrete").save(ds / "pole-spec.yaml")
    assert R.dataset_spec(ds).name == "mexican-concrete"
    doc = _evaluate(ds, tmp_path / "a", "--model", "stereo")
    infos = {m["model"]: m["model_info"] for m in doc["models"]}
    assert infos["stereo"]["pole_spec"] == "mexican-concrete"
    assert "`mexican-concrete`" in (tmp_path / "a" / "report.md").read_text()
    # --pole-spec sets another; a spec whose gate no pole passes loses the poles (the spec is used, not just named)
    wide = PoleSpec.shipped("japanese-concrete")
    doc = _evaluate(ds, tmp_path / "b", "--model", "stereo", "--pole-spec", "japanese-concrete")
    assert {m["model"]: m["model_info"] for m in doc["models"]}["stereo"]["pole_spec"] == "japanese-concrete"
    tp_default = {m["model"]: m["detection"]["tp"] for m in doc["models"]}["stereo"]
    assert tp_default >= 1
    giant = tmp_path / "giant.yaml"
    PoleSpec.from_dict({"name": "giant", "pole": {"diameter_min_m": 0.6, "diameter_max_m": 0.8},
                        "crossarm": dict(vars(wide.crossarm))}).save(giant)
    doc = _evaluate(ds, tmp_path / "c", "--model", "stereo", "--pole-spec", str(giant))
    assert {m["model"]: m["detection"]["tp"] for m in doc["models"]}["stereo"] < tp_default
    # an unreadable spec file in the dataset is one line naming it
    (ds / "pole-spec.yaml").write_text("pole: [1, 2\n")
    assert main(["evaluate", str(ds), "--model", "stereo", "--out-dir", str(tmp_path / "d"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pole-spec.yaml" in err[0]


def test_pooled_counts_sum_the_sets(stereo_dataset):
    """pooled_counts: the counts are the sets' sums (the same set twice: twice its counts, the same F1),
    precision / recall / F1 come from the sums, and describe_pooled names every set."""
    from polenet.data.dataset import load_dataset

    ds = load_dataset(stereo_dataset)
    one, _ = R.pooled_counts("opencv-peer", [("a", ds)])
    two, per_set = R.pooled_counts("opencv-peer", [("a", ds), ("b", ds)])
    assert (one["tp"], one["fp"], one["fn"]) == (2, 0, 0)
    assert (two["tp"], two["fp"], two["fn"]) == (4, 0, 0)
    assert two["precision"] == two["recall"] == two["f1"] == 1.0
    assert [name for name, _ in per_set] == ["a", "b"]
    strict, _ = R.pooled_counts("stereo", [("a", ds)], threshold=1.0, verify_threshold=1.0)
    assert strict["tp"] == 0 and strict["fn"] == 2 and math.isnan(strict["f1"])
    line = R.describe_pooled(two, per_set)
    assert line.startswith("pooled F1 1.000 (tp 4, fp 0, fn 0)") and "a 1.000/" in line and "b 1.000/" in line
