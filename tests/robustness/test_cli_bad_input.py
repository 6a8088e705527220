"""Every entry point answers bad input with one line naming the file and the problem, exit status 2
(issue 7). Cases already covered elsewhere are not repeated here; docs/robustness.md lists them all.

The error line is read from the process's file descriptors (``capfd``), so that anything OpenCV or
onnxruntime prints from C++ counts as an extra line; a few cases also run as a real subprocess.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from polenet.cli.main import main
from polenet.runtime.demo import write_demo_pair
from polenet.runtime.model import shipped_model_path

FIXTURES = Path(__file__).resolve().parents[1] / "data" / "fixtures"


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> Path:
    return write_demo_pair(tmp_path_factory.mktemp("demo") / "pair")


@pytest.fixture
def pair(demo, tmp_path) -> Path:
    p = tmp_path / "pair"
    shutil.copytree(demo, p)
    return p


def one_error_line(capfd, rc: int, *needles: str) -> str:
    """Assert exit status 2 and exactly one stderr line, ``polenet: error: ...`` holding each needle."""
    out, err = capfd.readouterr()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, (rc, err)
    assert "Traceback" not in err
    assert len(lines) == 1, err
    assert lines[0].startswith("polenet: error: "), lines[0]
    for n in needles:
        assert n in lines[0], (n, lines[0])
    if os.environ.get("POLENET_ERROR_LOG"):  # docs/robustness.md's messages are collected this way
        with open(os.environ["POLENET_ERROR_LOG"], "a", encoding="utf-8") as fh:
            fh.write(os.environ.get("PYTEST_CURRENT_TEST", "?").split(" ")[0] + "\t" + lines[0] + "\n")
    return lines[0]


def detect(pair: Path, *extra: str) -> int:
    return main(["detect", str(pair), "--model", "hand-tuned", *extra])


# ------------------------------------------------------------------------------------------ images
def _edit_image(pair: Path, case: str) -> tuple[str, str]:
    """Damage the pair folder; return (file named in the error, words of the problem)."""
    left = pair / "left.png"
    if case == "missing-folder":
        shutil.rmtree(pair)
        return "pair", "pair folder does not exist"
    if case == "no-left":
        left.unlink()
        return "pair", "no left image"
    if case == "empty-left":
        left.write_bytes(b"")
        return "left.png", "file is empty"
    if case == "truncated-left":
        left.write_bytes(left.read_bytes()[: left.stat().st_size // 2])
        return "left.png", "truncated PNG"
    if case == "truncated-header":
        left.write_bytes(left.read_bytes()[:20])
        return "left.png", "truncated PNG"
    if case == "damaged-left":
        data = bytearray(left.read_bytes())
        data[len(data) // 2] ^= 0x55
        left.write_bytes(bytes(data))
        return "left.png", "fails its CRC check"
    if case == "text-right":
        (pair / "right.png").write_text("P6 this is not an image\n")
        return "right.png", "not an image OpenCV can decode"
    if case == "jpeg-cut-right":
        img = cv2.imread(str(pair / "right.png"))
        (pair / "right.png").unlink()
        data = cv2.imencode(".jpg", img)[1].tobytes()
        (pair / "right.jpg").write_bytes(data[:200])
        return "right.jpg", "not an image OpenCV can decode"
    if case == "tiny-left":
        cv2.imwrite(str(left), np.zeros((4, 4, 3), np.uint8))
        return "left.png", "too small"
    if case == "float-left":
        left.unlink()
        cv2.imwrite(str(pair / "left.tiff"), np.zeros((494, 768), np.float32))
        return "left.tiff", "pixel type float32 is not supported"
    raise AssertionError(case)


@pytest.mark.parametrize("case", ["missing-folder", "no-left", "empty-left", "truncated-left", "truncated-header", "damaged-left",
                                  "text-right", "jpeg-cut-right", "tiny-left", "float-left"])
def test_detect_bad_image(pair, capfd, case):
    name, words = _edit_image(pair, case)
    line = one_error_line(capfd, detect(pair), name, words)
    assert str(pair) in line
    assert not (pair / "detections.json").exists()


def test_detect_left_option_missing_file(tmp_path, capfd):
    rc = main(["detect", "--left", str(tmp_path / "nope.png"), "--model", "hand-tuned"])
    one_error_line(capfd, rc, "nope.png", "file does not exist")


@pytest.mark.parametrize("kind", ["grey", "16-bit", "bgra", "grey-16-bit"])
def test_detect_accepts_grey_16bit_and_4_channel(pair, tmp_path, capfd, kind):
    for side in ("left", "right"):
        img = cv2.imread(str(pair / f"{side}.png"))
        if kind == "grey":
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        elif kind == "16-bit":
            img = img.astype(np.uint16) * 4  # 10-bit raw values, as the robot's camera gives
        elif kind == "bgra":
            img = cv2.cvtColor(img, cv2.COLOR_BGR2BGRA)
        else:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.uint16) * 16  # 12-bit grey
        cv2.imwrite(str(pair / f"{side}.png"), img)
    assert cv2.imread(str(pair / "left.png"), cv2.IMREAD_UNCHANGED).ndim == (2 if "grey" in kind else 3)
    rc = detect(pair, "--out-dir", str(tmp_path / "out"))
    out, err = capfd.readouterr()
    assert rc == 0, err
    assert "error" not in err
    doc = json.loads((tmp_path / "out" / "pair.json").read_text())
    assert doc["image_size"] == [768, 494]
    assert isinstance(doc["poles"], list)


# ------------------------------------------------------------------------------------ calibration
def _block(text: str, key: str) -> str:
    """The ``key: !!opencv-matrix`` block of a FileStorage YAML text."""
    m = re.search(rf"^{key}: !!opencv-matrix\n(?:^   .*\n)+", text, re.M)
    assert m, key
    return m.group(0)


def _edit_calib(text: str, case: str) -> tuple[str, str]:
    if case == "missing-K2":
        return text.replace(_block(text, "K2"), ""), "calibration has no key 'K2'"
    if case == "missing-width":
        return re.sub(r"^image_width: .*\n", "", text, flags=re.M), "no key 'image_width'"
    if case == "nan-T":
        return text.replace("-0.19280143666019378", ".nan"), "T has non-finite values"
    if case == "inf-K1":
        return text.replace("866.22698113955346", ".inf"), "K1 has non-finite values"
    if case == "R-not-rotation":
        return text.replace("0.99999976246375644", "1.5"), "R is not a rotation"
    if case == "R-reflection":
        b = _block(text, "R")
        return text.replace(b, b.replace("0.99999953194110425", "-0.99999953194110425")), "R is not a rotation"
    if case == "T-millimetres":
        return text.replace("-0.19280143666019378", "-192.80143666019378"), "millimetres"
    if case == "K1-2x2":
        b = _block(text, "K1")
        return text.replace(b, "K1: !!opencv-matrix\n   rows: 2\n   cols: 2\n   dt: d\n   data: [ 866., 0., 0., 865. ]\n"), \
            "K1 has shape (2, 2)"
    if case == "matrix-no-cols":  # crashed OpenCV 5.1's FileNode.mat() (heap corruption) before the fix
        b = _block(text, "T")
        return text.replace(b, b.replace("   cols: 1\n", "   colsdt: x 1\n")), "'T' is not an OpenCV matrix (no cols)"
    if case == "data-not-numbers":
        return text.replace("-0.19280143666019378", "abc"), "'T'"
    if case == "width-text":
        return text.replace("image_width: 768", "image_width: wide"), "'image_width' must be an integer"
    if case == "not-filestorage":
        return "this is: [not, an, opencv\n", "not an OpenCV FileStorage file"
    if case == "empty":
        return "", "calibration file is empty"
    if case == "stale-E":
        b = _block(text, "E")
        return text.replace(b, b.replace("0.19280046164850867", "0.9")), "E in the file does not agree"
    raise AssertionError(case)


CALIB_CASES = ["missing-K2", "missing-width", "nan-T", "inf-K1", "R-not-rotation", "R-reflection", "T-millimetres",
               "K1-2x2", "matrix-no-cols", "data-not-numbers", "width-text", "not-filestorage", "empty", "stale-E"]


@pytest.mark.parametrize("case", CALIB_CASES)
def test_detect_bad_calibration(pair, capfd, case):
    calib = pair / "calib.yaml"
    text, words = _edit_calib(calib.read_text(), case)
    calib.write_text(text)
    one_error_line(capfd, detect(pair), str(calib), words)
    assert not (pair / "detections.json").exists()


def test_detect_calib_option_missing_file(pair, tmp_path, capfd):
    rc = detect(pair, "--calib", str(tmp_path / "nope.yaml"))
    one_error_line(capfd, rc, "nope.yaml", "calibration file does not exist")


def test_data_synth_bad_calibration(tmp_path, capfd, demo):
    bad = tmp_path / "calib.yaml"
    bad.write_text(_edit_calib((demo / "calib.yaml").read_text(), "R-not-rotation")[0])
    rc = main(["data", "synth", str(tmp_path / "o"), "--count", "1", "--calib", str(bad), "--no-progress"])
    one_error_line(capfd, rc, "calib.yaml", "R is not a rotation")


# -------------------------------------------------------------------------------------- pole spec
SPEC_CASES = {
    "missing": (None, "pole spec file does not exist"),
    "not-yaml": ("pole: [1, 2\n", "not valid YAML"),
    "a-list": ("- pole\n- crossarm\n", "must be a YAML mapping"),
    "no-pole": ("crossarm: {length_m: 1.8}\n", "has no 'pole' mapping"),
    "negative": ("pole: {diameter_min_m: -0.1, diameter_max_m: 0.3}\n", "pole.diameter_min_m must be positive"),
    "text": ("pole: {diameter_min_m: thin, diameter_max_m: 0.3}\n", "must be a finite number, got 'thin'"),
    "nan": ("pole: {diameter_min_m: .nan, diameter_max_m: 0.3}\n", "must be a finite number, got nan"),
    "huge-int": ("pole: {diameter_min_m: 0.1, diameter_max_m: 1" + "0" * 400 + "}\n", "must be a finite number"),
    "5000-digit-int": ("pole: {diameter_min_m: 0.1, diameter_max_m: 1" + "0" * 5000 + "}\n", "not valid YAML"),
    "not-a-pole": ("pole: {diameter_min_m: 0.1, diameter_max_m: 30}\n", "is not a utility pole"),
    "nuts-off-arm": ("pole: {diameter_min_m: 0.1, diameter_max_m: 0.3}\ncrossarm: {length_m: 1.0, nut_offsets_m: [0.9]}\n",
                     "fall outside an arm of 1.0 m"),
    "offsets-text": ("pole: {diameter_min_m: 0.1, diameter_max_m: 0.3}\ncrossarm: {nut_offsets_m: left}\n",
                     "nut_offsets_m must be a list of finite numbers"),
    "crossarm-scalar": ("pole: {diameter_min_m: 0.1, diameter_max_m: 0.3}\ncrossarm: 5\n", "'crossarm' must be a mapping"),
    "binary": (b"\xff\xfe\x00pole", "not valid YAML"),
}


@pytest.mark.parametrize("case", sorted(SPEC_CASES))
def test_detect_bad_pole_spec(pair, tmp_path, capfd, case):
    content, words = SPEC_CASES[case]
    spec = tmp_path / "spec.yaml"
    if isinstance(content, bytes):
        spec.write_bytes(content)
    elif content is not None:
        spec.write_text(content)
    one_error_line(capfd, detect(pair, "--pole-spec", str(spec)), "spec.yaml", words)


# ------------------------------------------------------------------------------------------ models
def _onnx_model(path: Path, producer: str, metadata: dict, inputs=("image",), outputs=("y",)) -> Path:
    """A valid ONNX file (Identity ops) with the given producer, metadata and tensor names."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper

    ins = [helper.make_tensor_value_info(n, TensorProto.FLOAT, [1]) for n in inputs]
    outs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, [1]) for n in outputs]
    nodes = [helper.make_node("Identity", [inputs[0]], [o]) for o in outputs]
    graph = helper.make_graph(nodes, "foreign", ins, outs)
    model = helper.make_model(graph, producer_name=producer, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    helper.set_model_props(model, metadata)
    onnx.checker.check_model(model)
    path.write_bytes(model.SerializeToString())
    return path


def _model_file(tmp_path: Path, case: str) -> tuple[Path, str]:
    p = tmp_path / "model.onnx"
    real = shipped_model_path("hand-tuned").read_bytes()
    if case == "missing":
        return p, "model file does not exist"
    if case == "empty":
        p.write_bytes(b"")
        return p, "model file is empty"
    if case == "truncated":
        p.write_bytes(real[: len(real) // 2])
        return p, "not a loadable ONNX model"
    if case == "header-only":
        p.write_bytes(real[:64])
        return p, "not a loadable ONNX model"
    if case == "flipped-bytes":
        data = bytearray(real)
        for i in range(0, len(data), 97):
            data[i] ^= 0xFF
        p.write_bytes(bytes(data))
        return p, "not a loadable ONNX model"
    if case == "folder":
        p.mkdir()
        return p, "is a folder"
    if case == "foreign":
        return _onnx_model(p, "pytorch", {}), "was not exported by polenet"
    if case == "future-format":
        return _onnx_model(p, "polenet", {"polenet_version": "9.0", "polenet_format": "99"}), \
            "model format '99' is not supported by this runtime"
    if case == "wrong-io":
        return _onnx_model(p, "polenet", {"polenet_version": "0.1.0", "polenet_format": "1"}), \
            "are not those of a polenet perception model"
    raise AssertionError(case)


MODEL_CASES = ["missing", "empty", "truncated", "header-only", "flipped-bytes", "folder", "foreign", "future-format",
               "wrong-io"]


@pytest.mark.parametrize("case", MODEL_CASES)
def test_detect_bad_model(pair, tmp_path, capfd, case):
    model, words = _model_file(tmp_path, case)
    rc = main(["detect", str(pair), "--model", str(model)])
    one_error_line(capfd, rc, "model.onnx", words)
    assert not (pair / "detections.json").exists()


def test_detect_unknown_model_name(pair, capfd):
    one_error_line(capfd, main(["detect", str(pair), "--model", "no-such-model"]), "no-such-model",
                   "model file does not exist")


@pytest.mark.parametrize("case", ["truncated", "foreign"])
def test_evaluate_bad_model(tmp_path, capfd, case):
    model, words = _model_file(tmp_path, case)
    rc = main(["evaluate", str(FIXTURES / "labelme"), "--model", str(model), "--out-dir", str(tmp_path / "rep"),
               "--no-progress"])
    one_error_line(capfd, rc, "model.onnx", words)


# ---------------------------------------------------------------------------------------- datasets
def _bad_dataset(tmp_path: Path, case: str) -> tuple[Path, str, str]:
    """A small dataset whose labels are wrong; (dataset, file named, problem words)."""
    root = tmp_path / "ds"
    shutil.copytree(FIXTURES / case.split("-")[0], root)  # the case's layout: coco, labelme or yolo
    if case in ("coco-climbs-out", "coco-absolute", "coco-missing-image", "coco-nul"):
        ann = root / "annotations.json"
        doc = json.loads(ann.read_text())
        name, words = {"coco-climbs-out": ("../outside/left.png", "climbs out of the dataset folder"),
                       "coco-absolute": ("/etc/passwd", "is absolute"),
                       "coco-missing-image": ("photos/gone.png", "does not exist"),
                       "coco-nul": ("photos/a\x00.png", "NUL character")}[case]
        doc["images"][0]["file_name"] = name
        ann.write_text(json.dumps(doc))
        return root, "annotations.json", words
    if case in ("labelme-climbs-out", "labelme-missing-image"):
        f = root / "pole_a.json"
        doc = json.loads(f.read_text())
        doc["imagePath"] = "../../pole_a.png" if case == "labelme-climbs-out" else "gone.png"
        f.write_text(json.dumps(doc))
        return root, "pole_a.json", "climbs out" if case == "labelme-climbs-out" else "image does not exist"
    if case == "coco-5000-digits":
        ann = root / "annotations.json"
        ann.write_text(ann.read_text().replace('"id": 1', '"id": 1' + "0" * 5000, 1))
        return root, "annotations.json", "malformed JSON"
    if case == "yolo-label-without-image":
        (root / "labels" / "ghost.txt").write_text("0 0.5 0.5 0.1 0.1\n")
        return root, "ghost.txt", "has no image"
    if case == "yolo-off-image":
        (root / "labels" / "street_02.txt").write_text("0 0.5 0.5 0.1 1.9\n")
        return root, "street_02.txt", "leaves the image"
    if case == "yolo-nan-class":
        (root / "labels" / "street_02.txt").write_text("nan 0.5 0.5 0.1 0.1\n")
        return root, "street_02.txt", "is not a non-negative integer"
    raise AssertionError(case)


DATASET_CASES = ["coco-climbs-out", "coco-absolute", "coco-missing-image", "coco-nul", "coco-5000-digits", "labelme-climbs-out",
                 "labelme-missing-image", "yolo-label-without-image", "yolo-off-image", "yolo-nan-class"]


@pytest.mark.parametrize("case", DATASET_CASES)
def test_data_stats_bad_dataset(tmp_path, capfd, case):
    root, name, words = _bad_dataset(tmp_path, case)
    one_error_line(capfd, main(["data", "stats", str(root)]), name, words)


@pytest.mark.parametrize("case", ["coco-climbs-out", "coco-missing-image", "yolo-label-without-image"])
def test_evaluate_bad_dataset(tmp_path, capfd, case):
    root, name, words = _bad_dataset(tmp_path, case)
    rc = main(["evaluate", str(root), "--model", "hand-tuned", "--out-dir", str(tmp_path / "rep"), "--no-progress"])
    one_error_line(capfd, rc, name, words)


@pytest.mark.parametrize("case", ["coco-climbs-out", "labelme-missing-image", "yolo-off-image"])
def test_train_bad_dataset(tmp_path, capfd, case):
    root, name, words = _bad_dataset(tmp_path, case)
    rc = main(["train", "--data", str(root), "--out", str(tmp_path / "run")])
    one_error_line(capfd, rc, name, words)
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_train_bad_val_dataset(tmp_path, capfd):
    root, name, words = _bad_dataset(tmp_path, "coco-missing-image")
    rc = main(["train", "--data", str(FIXTURES / "labelme"), "--val", str(root), "--out", str(tmp_path / "run")])
    one_error_line(capfd, rc, name, words)


@pytest.mark.parametrize("content, words", [
    (None, "config file does not exist"),
    ("trainer: [1,\n", "not valid YAML"),
    ("- just\n- a list\n", "must be a YAML mapping"),
], ids=["missing", "not-yaml", "a-list"])
def test_train_bad_config(tmp_path, capfd, content, words):
    cfg = tmp_path / "cfg.yaml"
    if content is not None:
        cfg.write_text(content)
    rc = main(["train", "--data", str(FIXTURES / "labelme"), "--config", str(cfg), "--out", str(tmp_path / "run")])
    one_error_line(capfd, rc, "cfg.yaml", words)


@pytest.mark.parametrize("content, words", [
    ("net_config: [1, 2\n", "not a readable YAML/JSON perception config"),
    ("- a\n- b\n", "must be a mapping"),
    ('{"net_config": ', "not a readable YAML/JSON perception config"),
], ids=["not-yaml", "a-list", "cut-json"])
def test_export_bad_config(tmp_path, capfd, content, words):
    pytest.importorskip("torch")
    src = tmp_path / ("cfg.json" if content.startswith("{") else "cfg.yaml")
    src.write_text(content)
    rc = main(["export", str(src), "--out", str(tmp_path / "m.onnx")])
    one_error_line(capfd, rc, src.name, words)
    assert not (tmp_path / "m.onnx").exists()


def test_export_truncated_checkpoint(tmp_path, capfd):
    torch = pytest.importorskip("torch")
    ckpt = tmp_path / "last.ckpt"
    torch.save({"state_dict": {"net.x": torch.zeros(1000)}, "polenet": {}}, ckpt)
    ckpt.write_bytes(ckpt.read_bytes()[:300])
    rc = main(["export", str(ckpt), "--out", str(tmp_path / "m.onnx")])
    one_error_line(capfd, rc, "last.ckpt", "not a readable checkpoint")
    assert not (tmp_path / "m.onnx").exists()


# --------------------------------------------------------------------------------------- calibrate
@pytest.mark.parametrize("case, name, words", [
    ("empty-folder", "shots", "no left*/right* image pairs found"),
    ("truncated-image", "left01.png", "truncated PNG"),
    ("empty-image", "right01.png", "file is empty"),
], ids=["empty-folder", "truncated-image", "empty-image"])
def test_calibrate_bad_images(demo, tmp_path, capfd, case, name, words):
    shots = tmp_path / "shots"
    shots.mkdir()
    if case != "empty-folder":
        data = (demo / "left.png").read_bytes()
        (shots / "left01.png").write_bytes(data[: len(data) // 3] if case == "truncated-image" else data)
        (shots / "right01.png").write_bytes(b"" if case == "empty-image" else (demo / "right.png").read_bytes())
    rc = main(["calibrate", str(shots), "--out", str(tmp_path / "calib.yaml")])
    one_error_line(capfd, rc, name, words)
    assert not (tmp_path / "calib.yaml").exists()


# ----------------------------------------------------------------------------- in a real process
@pytest.mark.parametrize("case", ["image", "model", "calib"])
def test_subprocess_one_line_and_debug_traceback(pair, tmp_path, case):
    """The console script itself: one stderr line without --debug, a traceback with it."""
    if case == "image":
        _edit_image(pair, "truncated-left")
        args, needle = [str(pair), "--model", "hand-tuned"], "left.png"
    elif case == "model":
        model, _ = _model_file(tmp_path, "truncated")
        args, needle = [str(pair), "--model", str(model)], "model.onnx"
    else:
        calib = pair / "calib.yaml"
        calib.write_text(_edit_calib(calib.read_text(), "matrix-no-cols")[0])
        args, needle = [str(pair), "--model", "hand-tuned"], "calib.yaml"
    cmd = [sys.executable, "-m", "polenet.cli.main"]
    proc = subprocess.run(cmd + ["detect", *args], capture_output=True, text=True, timeout=120)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, proc.stderr
    assert len(lines) == 1 and lines[0].startswith("polenet: error: ") and needle in lines[0], proc.stderr
    if case == "model":
        proc = subprocess.run(cmd + ["--debug", "detect", *args], capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2 and "Traceback" in proc.stderr


@pytest.mark.parametrize("argv, needle", [
    (["detect", "--right", "r.png"], "polenet detect: error: --right needs --left"),
    (["data", "synth", "out", "--count", "0"], "polenet data: error: --count must be at least 1"),
], ids=["detect-right-without-left", "synth-count-0"])
def test_subprocess_usage_error_is_one_line(tmp_path, argv, needle):
    """A usage error from ``python -m polenet.cli.main`` is one line, exit 2 (it was a traceback: the
    subcommands raised polenet.cli.main.UsageError, the __main__ copy of the module caught its own)."""
    proc = subprocess.run([sys.executable, "-m", "polenet.cli.main", *argv], capture_output=True, text=True,
                          timeout=120, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines() == [needle], proc.stderr


def test_input_error_is_one_line():
    """A problem quoted from a parser over several lines is printed on one."""
    from polenet.errors import InputError

    exc = InputError("cfg.yaml", 'while parsing a flow sequence\n  in "<unicode string>", line 1\n\n   ^\n')
    assert exc.problem == 'while parsing a flow sequence in "<unicode string>", line 1 ^'
    assert str(exc) == "cfg.yaml: " + exc.problem


@pytest.mark.parametrize("flag", ["--threshold", "--verify-threshold", "--partner-threshold"])
@pytest.mark.parametrize("value", ["0", "1.5", "-0.2"])
def test_detect_threshold_out_of_range(tmp_path, capfd, flag, value):
    """A decision threshold outside (0, 1): one usage line naming the flag, nothing written."""
    rc = main(["detect", "--demo", str(tmp_path / "demo"), flag, value])
    out, err = capfd.readouterr()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and "Traceback" not in err and len(lines) == 1, err
    assert f"{flag} must be in (0, 1)" in lines[0]
    assert not (tmp_path / "demo").exists()


def test_detect_threshold_is_applied(tmp_path, capfd):
    """--threshold moves the decision: the demo pole (stereo score about 0.9987, its left segment's
    about 0.96) is gone at 0.9995, and at 0.99 with the segment score alone."""
    assert main(["detect", "--demo", str(tmp_path / "a")]) == 0
    assert len(json.loads((tmp_path / "a" / "detections.json").read_text())["poles"]) == 1
    assert main(["detect", "--demo", str(tmp_path / "b"), "--threshold", "0.9995"]) == 0
    assert json.loads((tmp_path / "b" / "detections.json").read_text())["poles"] == []
    assert main(["detect", "--demo", str(tmp_path / "c"), "--threshold", "0.99"]) == 0
    assert len(json.loads((tmp_path / "c" / "detections.json").read_text())["poles"]) == 1
    assert main(["detect", "--demo", str(tmp_path / "d"), "--threshold", "0.99", "--no-stereo-score"]) == 0
    assert json.loads((tmp_path / "d" / "detections.json").read_text())["poles"] == []
