"""``polenet data synth | stats | show`` end to end, and their one-line errors."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import pytest

from polenet.cli.main import main

FIX = Path(__file__).parent / "fixtures"


@pytest.fixture(scope="module")
def synth_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "ds"
    rc = main(["data", "synth", str(out), "--count", "2", "--seed", "3", "--size", "256x160", "--workers", "1",
               "--spec", "japanese-concrete", "--no-progress"])
    assert rc == 0
    return out


def test_synth_writes_the_layout(synth_dir):
    for rel in ("calib.yaml", "pole-spec.yaml", "annotations.json", "scene_0001/left.png", "scene_0001/right.png",
                "scene_0001/truth.json", "scene_0002/truth.json"):
        assert (synth_dir / rel).is_file(), rel
    img = cv2.imread(str(synth_dir / "scene_0002" / "left.png"))
    assert img.shape == (160, 256, 3)
    truth = json.loads((synth_dir / "scene_0001" / "truth.json").read_text())
    assert truth["image_size"] == [256, 160] and truth["scene"] == "scene_0001"


def test_stats_reads_synth(synth_dir, capsys):
    assert main(["data", "stats", str(synth_dir), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["layout"] == "coco" and s["images"] == 2 and s["pairs"] == 2 and s["views"] == 4
    assert s["image_sizes"] == {"256x160": 2}
    assert set(s["classes"]) >= {"pole", "crossarm", "hole", "nut", "distractor"}


def test_stats_text_on_yolo_fixture(capsys):
    assert main(["data", "stats", str(FIX / "yolo")]) == 0
    out = capsys.readouterr().out
    assert "4 images" in out and "labelled: 3 of 4" in out
    assert "pole" in out and "electric wire" in out


def test_show_writes_overlays(synth_dir, tmp_path, capsys):
    out = tmp_path / "show"
    assert main(["data", "show", str(synth_dir), "--out", str(out)]) == 0
    files = sorted(out.glob("*.png"))
    assert [f.name for f in files] == ["scene_0001.png", "scene_0002.png"]
    img = cv2.imread(str(files[0]))
    assert img.shape == (160, 2 * 256 + 4, 3)


def test_show_on_labelme_fixture(tmp_path):
    out = tmp_path / "lm"
    assert main(["data", "show", str(FIX / "labelme"), "--out", str(out)]) == 0
    assert (out / "pole_a.png").is_file()


def test_bad_dataset_is_one_line_exit_2(tmp_path, capsys):
    assert main(["data", "stats", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing" in err[0] and "does not exist" in err[0]


def test_synth_bad_calib_is_exit_2(tmp_path, capsys):
    bad = tmp_path / "calib.yaml"
    bad.write_text("%YAML:1.0\n---\nimage_width: 10\n")
    assert main(["data", "synth", str(tmp_path / "o"), "--count", "1", "--calib", str(bad), "--no-progress"]) == 2
    assert "calib.yaml" in capsys.readouterr().err


def test_stats_values_on_yolo_fixture(capsys):
    assert main(["data", "stats", str(FIX / "yolo"), "--values", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    q = s["classes"]["pole"]["value_percentiles"]
    # the fixture images are uniform noise in 100..160 (of 255) in every channel: V is its maximum
    assert 0.39 <= q[0] <= q[1] <= q[2] <= 160 / 255 + 1e-6


def test_synth_with_given_calib_and_16_bit(tmp_path):
    import numpy as np

    from polenet.stereo.rig import StereoRig

    K = np.array([[200.0, 0, 95.5], [0, 200.0, 63.5], [0, 0, 1]])
    rig = StereoRig(K1=K, D1=np.array([0.05, 0, 0, 0, 0]), K2=K, D2=np.zeros(5), R=np.eye(3),
                    T=np.array([-0.15, 0, 0]), image_size=(192, 128))
    rig.save(tmp_path / "rig.yaml")
    out = tmp_path / "ds16"
    assert main(["data", "synth", str(out), "--count", "1", "--calib", str(tmp_path / "rig.yaml"),
                 "--bit-depth", "16", "--workers", "1", "--no-progress"]) == 0
    written = StereoRig.load(out / "calib.yaml")
    np.testing.assert_allclose(written.K1, K)
    np.testing.assert_allclose(written.D1, rig.D1)
    img = cv2.imread(str(out / "scene_0001" / "right.png"), cv2.IMREAD_UNCHANGED)
    assert img.dtype.name == "uint16" and img.shape == (128, 192, 3) and img.max() <= 1023


def test_synth_distance_range(tmp_path):
    """--distance LO-HI: every target pole's base lies at that horizontal distance from the camera."""
    out = tmp_path / "close"
    assert main(["data", "synth", str(out), "--count", "3", "--seed", "5", "--size", "256x160", "--workers", "1",
                 "--distance", "2-3", "--no-progress"]) == 0
    found = 0
    for truth_file in sorted(out.glob("scene_*/truth.json")):
        truth = json.loads(truth_file.read_text())
        for pole in truth["poles"]:
            if pole.get("target"):
                # the base is on the ground, the camera height_m above it: |base|^2 = horizontal^2 + height^2
                r2 = sum(v * v for v in pole["base"])
                horizontal = max(0.0, r2 - truth["camera"]["height_m"] ** 2) ** 0.5
                assert 1.9 <= horizontal <= 3.1, (truth_file, horizontal)
                found += 1
    assert found >= 1


@pytest.mark.parametrize("value", ["5-2", "two-five", "0-3"])
def test_synth_bad_distance_is_one_line_error(tmp_path, capsys, value):
    assert main(["data", "synth", str(tmp_path / "o"), "--count", "1", "--distance", value, "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--distance" in err[0]
