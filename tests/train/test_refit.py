"""The second stage: PixelNet threshold chosen on validation, the MLP refit (with the pixel_score feature)."""
from __future__ import annotations

from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("lightning")

from polenet.cli.main import main  # noqa: E402
from polenet.train.refit_classifier import choose_pixel_threshold, refit_classifier  # noqa: E402

from toydata import make_toy_dataset  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
QUIET = ["--trainer.enable_progress_bar", "false"]


def test_choose_pixel_threshold_smooths_and_prefers_the_lowest_tie():
    recall = {0.0: (5, 10), 0.5: (6, 10), 1.0: (9, 10), 1.5: (6, 10), 2.0: (8, 10), 2.5: (8, 10), 3.0: (8, 10)}
    # 1.0 has the single best count, but 2.0..3.0 are a steadier plateau (smoothed 8.0 vs 7.0)
    assert choose_pixel_threshold(recall) == 2.5
    assert choose_pixel_threshold({0.0: (3, 4), 1.0: (3, 4)}) == 0.0
    assert choose_pixel_threshold({}) == 0.0


def test_refit_with_pixel_score_exports_and_runs(tmp_path):
    toy = make_toy_dataset(tmp_path / "toy", n_pairs=8)
    run = tmp_path / "run"
    rc = main(["train", "--data", str(toy), "--config", str(REPO / "configs/stereo.yaml"), "--out", str(run),
               "--trainer.max_epochs", "2", "--model.pretrain_steps", "60", "--data.crop_width", "64",
               "--model.net.init_args.config.classifier", "{hidden: 10, pixel_score: false}", *QUIET])
    assert rc == 0
    out = tmp_path / "refit.ckpt"
    figures = refit_classifier(str(run / "checkpoints" / "last.ckpt"), str(toy), str(out), steps=200,
                               pixel_score=True)
    assert out.is_file() and figures["train_segments"] > 0
    assert figures["pixel_threshold"] in [x / 4 for x in range(-4, 17)]
    ck = torch.load(out, weights_only=True)
    assert ck["polenet"]["net_config"]["classifier"]["pixel_score"] is True
    assert ck["polenet"]["net_config"]["pixelnet"]["threshold"] == figures["pixel_threshold"]
    # a fixed threshold instead of the choice, and a fold of the pairs left out (an out-of-fold network's refit)
    whole, fixed = (refit_classifier(str(run / "checkpoints" / "last.ckpt"), str(toy), str(tmp_path / "fixed.ckpt"),
                                     steps=20, pixel_score=True, pixel_threshold=1.3, fold=f) for f in (None, "0/2"))
    assert fixed["pixel_threshold"] == 1.3 and "val_poles_one_segment" not in fixed
    assert torch.load(tmp_path / "fixed.ckpt", weights_only=True)["polenet"]["net_config"]["pixelnet"]["threshold"] == 1.3
    assert 0 < fixed["train_segments"] + fixed["val_segments"] < whole["train_segments"] + whole["val_segments"]
    onnx_path = tmp_path / "m.onnx"
    assert main(["export", str(out), "--out", str(onnx_path)]) == 0
    from polenet.runtime.model import OnnxModel

    model = OnnxModel.load(onnx_path)
    assert "pole_prob" in model.output_names() and len(model.metadata["feature_names"]) == 11
