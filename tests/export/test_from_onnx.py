"""A shipped ONNX file back into a training checkpoint (polenet.export.from_onnx), checked against the file."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")

from polenet.export.from_onnx import main  # noqa: E402
from polenet.runtime.features import run_perception  # noqa: E402
from polenet.runtime.model import OnnxModel  # noqa: E402

DEMO = Path(__file__).resolve().parents[2] / "polenet" / "models" / "demo" / "left.png"


@pytest.mark.parametrize("name", ["stereo", "photos"])
def test_a_shipped_file_round_trips_through_a_checkpoint(name, tmp_path, capsys):
    from polenet.export.checkpoint import load_perception
    from polenet.export.onnx_export import export_model

    ckpt = tmp_path / f"{name}.ckpt"
    assert main([name, "--out", str(ckpt), "--check-image", str(DEMO)]) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert printed["parity"]["segment_mask"] == 0
    # the photos file's proposal ranker is a branch the checkpoint cannot hold: said, not dropped silently
    assert ("not_carried" in printed) == ("ranker" in OnnxModel.load(name).metadata) == (name == "photos")
    net, meta = load_perception(ckpt)  # what polenet export reads
    src = OnnxModel.load(name)
    assert net.config() == src.metadata["perception_config"]
    assert meta["max_side"] == src.metadata.get("max_side") and meta["data_hash"] == src.metadata["data_hash"]
    # the exposure rule rides along (the shipped stereo model has one, photos none), so an export applies it again
    expected = src.metadata.get("exposure")
    assert (json.loads(meta["exposure"]) if "exposure" in meta else None) == expected
    assert (expected is not None) == (name == "stereo")
    # exported again, the network is the file's: the same masks and scores on a real image
    again = tmp_path / "again.onnx"
    export_model(net, again, metadata={"model_name": name, "max_side": meta["max_side"]})
    img = cv2.imread(str(DEMO))
    a, b = run_perception(src, [img], 255.0)[0], run_perception(OnnxModel.load(str(again)), [img], 255.0)[0]
    assert np.array_equal(a["segment_mask"], b["segment_mask"])
    np.testing.assert_allclose(a["scores"], b["scores"], atol=1e-5)


def test_the_checkpoint_starts_a_fine_tune(tmp_path):
    """``polenet train --model.init_weights`` takes it: the module's network is the file's afterwards."""
    pytest.importorskip("lightning")
    from polenet.perception.model import PolePerception
    from polenet.train.module import PoleLitModule

    ckpt = tmp_path / "stereo.ckpt"
    assert main(["stereo", "--out", str(ckpt)]) == 0
    cfg = OnnxModel.load("stereo").metadata["perception_config"]
    module = PoleLitModule(net=PolePerception.from_config(cfg), init_weights=str(ckpt))
    before = {k: v.clone() for k, v in module.net.state_dict().items()}
    module._load_init_weights(str(ckpt))
    loaded = torch.load(ckpt, weights_only=True)["state_dict"]
    after = module.net.state_dict()
    assert all(torch.equal(after[k], loaded[f"net.{k}"]) for k in after)
    assert any(not torch.equal(before[k], after[k]) for k in after)  # it did load something (the test can fail)


def test_a_file_without_its_config_is_one_line_error(tmp_path, capsys):
    from polenet.export.metadata import rewrite_metadata

    bad = tmp_path / "bare.onnx"
    rewrite_metadata(OnnxModel.load("stereo").path, bad, {"perception_config": None})
    out = tmp_path / "x.ckpt"
    assert main([str(bad), "--out", str(out)]) == 2
    msg = capsys.readouterr().out
    assert "bare.onnx" in msg and "perception_config" in msg and len(msg.strip().splitlines()) == 1
    assert not out.exists()
    assert main([str(tmp_path / "missing.onnx"), "--out", str(out)]) == 2
    assert "missing.onnx" in capsys.readouterr().out and not out.exists()


def test_a_network_with_folded_batch_norms_comes_back(tmp_path):
    """The exporter folds each batch norm into the bias-free convolution before it (``<conv>.weight_bias``,
    no norm tensors in the file): the rebuilt network gives the file's outputs (an ``effnet`` PixelNet,
    with batch norms after every convolution, and trained-looking norm statistics)."""
    from polenet.export.from_onnx import perception_from_onnx
    from polenet.export.onnx_export import export_model
    from polenet.export.parity import parity_report
    from polenet.perception.model import PolePerception

    torch.manual_seed(0)
    net = PolePerception.from_config({"pixelnet": {"arch": "effnet", "widths": [8], "stride": 1}})
    with torch.no_grad():  # norms far from identity, so that a dropped norm would show
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5), m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5), m.bias.uniform_(-0.2, 0.2)
    path = export_model(net.eval(), tmp_path / "bn.onnx")
    back, _ = perception_from_onnx(OnnxModel.load(str(path)))
    img = cv2.imread(str(DEMO))[:96, :128]
    report = parity_report(back, path, images=[img])
    assert report["segment_mask"] == 0 and report["scores_max_abs_diff"] < 1e-4
    x = torch.rand(1, 3, 40, 52, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        torch.testing.assert_close(back.pixelnet(x), net.pixelnet(x), atol=1e-4, rtol=1e-4)
