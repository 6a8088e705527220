"""``polenet export`` on a real checkpoint file in the training module's layout, a config, and bad input."""
from __future__ import annotations

import json

import onnx
import pytest
import torch
import yaml

from polenet.cli.main import main
from polenet.perception.model import PolePerception


def _checkpoint(path, net: PolePerception, threshold=0.7):
    torch.save({
        "state_dict": {f"net.{k}": v for k, v in net.state_dict().items()},
        "hyper_parameters": {"init": "hand-tuned", "lr": 0.01, "top_k": 16},
        "polenet": {"net_config": net.config(), "threshold": threshold, "data_hash": "sha256:abc", "init": "hand-tuned"},
        "epoch": 3,
    }, path)


@pytest.mark.slow
def test_export_checkpoint(tmp_path):
    net = PolePerception.hand_tuned(colour={"hue_low": 3.0})
    with torch.no_grad():
        net.colour.hue_high.fill_(4.1)
        net.classifier.out.bias.fill_(0.25)
    ckpt = tmp_path / "run" / "last.ckpt"
    ckpt.parent.mkdir()
    _checkpoint(ckpt, net)
    out = tmp_path / "model.onnx"
    assert main(["export", str(ckpt), "--out", str(out)]) == 0
    meta = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    assert json.loads(meta["learned_bounds"])["hue_high"] == pytest.approx(4.1)
    assert float(meta["decision_threshold"]) == pytest.approx(0.7)
    assert meta["data_hash"] == "sha256:abc" and meta["model_name"] == "run"
    assert json.loads(meta["training_config"])["lr"] == 0.01


@pytest.mark.slow
def test_export_config_and_hand_tuned(tmp_path, capsys):
    cfg = tmp_path / "baseline.yaml"
    cfg.write_text(yaml.safe_dump({"net_config": {"colour": {"hue_low": 5.9, "hue_high": 0.3}}}))
    # the config in the default layout (format 2), hand-tuned with the debugging maps (format 1)
    for source, maps, fmt in ((str(cfg), [], "2"), ("hand-tuned", ["--maps", "all"], "1")):
        out = tmp_path / f"{source[-5:]}.onnx"
        assert main(["export", source, "--out", str(out), "--check", *maps]) == 0
        parity = capsys.readouterr().out
        model = onnx.load(str(out))
        onnx.checker.check_model(model)
        assert {p.key: p.value for p in model.metadata_props}["polenet_format"] == fmt
        assert ("'vlines': 0" in parity) == (fmt == "1") and "'segment_mask': 0" in parity, parity
    meta = {p.key: p.value for p in onnx.load(str(tmp_path / ".yaml.onnx")).metadata_props}
    assert json.loads(meta["learned_bounds"])["hue_low"] == pytest.approx(5.9)


def test_bad_sources(tmp_path, capsys):
    assert main(["export", str(tmp_path / "missing.ckpt"), "--out", str(tmp_path / "m.onnx")]) == 2
    assert "missing.ckpt" in capsys.readouterr().err
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"not a checkpoint")
    assert main(["export", str(bad), "--out", str(tmp_path / "m.onnx")]) == 2
    err = capsys.readouterr().err.strip()
    assert "bad.ckpt" in err and len(err.splitlines()) == 1
    torch.save({"state_dict": {"net.x": torch.zeros(1)}, "polenet": {"net_config": {"segments": {"top_k": 4}}}},
               tmp_path / "wrong.ckpt")
    assert main(["export", str(tmp_path / "wrong.ckpt"), "--out", str(tmp_path / "m.onnx")]) == 2
    assert "does not fit" in capsys.readouterr().err
    assert not (tmp_path / "m.onnx").exists()
