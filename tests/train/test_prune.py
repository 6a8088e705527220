"""Structured channel pruning of a trained PixelNet (polenet.train.prune_pixelnet) as a fine-tune's start."""
from __future__ import annotations

from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("lightning")

from polenet.cli.main import main  # noqa: E402
from polenet.export.checkpoint import load_perception  # noqa: E402
from polenet.train import prune_pixelnet as P  # noqa: E402

from toydata import make_toy_dataset  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
QUIET = ["--trainer.enable_progress_bar", "false"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("prune")
    toy = make_toy_dataset(root / "toy", n_pairs=6)
    run = root / "run"
    assert main(["train", "--data", str(toy), "--config", str(REPO / "configs/stereo.yaml"), "--out", str(run),
                 "--trainer.max_epochs", "1", "--model.pretrain_steps", "30", "--data.crop_width", "64", *QUIET]) == 0
    return toy, run / "checkpoints" / "last.ckpt"


def test_pruned_layers_are_the_kept_slices(trained, tmp_path):
    toy, ckpt = trained
    out = tmp_path / "pruned.ckpt"
    res = P.prune_pixelnet(str(ckpt), str(toy), 5, str(out), images=4)
    before = torch.load(ckpt, weights_only=True)["state_dict"]
    after = torch.load(out, weights_only=True)
    keep = [torch.tensor(k) for k in res["kept"]]
    assert len(keep) == 5 and all(len(k) == 5 for k in keep)
    assert all(0.0 < s <= 1.0 for s in res["importance_share"])
    sd = after["state_dict"]
    for layer, idx in enumerate((0, 2, 4, 6, 8, 10)):
        w = before[f"net.pixelnet.body.{idx}.weight"]
        if layer > 0:
            w = w[:, keep[layer - 1]]
        if layer < 5:
            w = w[keep[layer]]
            assert torch.equal(sd[f"net.pixelnet.body.{idx}.bias"], before[f"net.pixelnet.body.{idx}.bias"][keep[layer]])
        assert torch.equal(sd[f"net.pixelnet.body.{idx}.weight"], w)
    # everything outside the PixelNet is the trained model's
    for k, v in before.items():
        if "pixelnet" not in k:
            assert torch.equal(sd[k], v), k
    assert after["polenet"]["net_config"]["pixelnet"]["channels"] == 5
    assert after["polenet"]["pruned_from"]["channels"] == 12
    net, _ = load_perception(str(out))  # a network of the new width, loadable for export
    assert net.pixelnet.channels == 5
    logit = net.pixelnet(torch.rand(1, 3, 32, 48))
    assert logit.shape == (1, 1, 32, 48) and torch.isfinite(logit).all()


def test_pruned_checkpoint_starts_a_fine_tune(trained, tmp_path):
    toy, ckpt = trained
    out = tmp_path / "pruned.ckpt"
    P.prune_pixelnet(str(ckpt), str(toy), 6, str(out), images=3)
    tuned = tmp_path / "tuned"
    assert main(["train", "--data", str(toy), "--config", str(REPO / "configs/stereo.yaml"), "--out", str(tuned),
                 "--trainer.max_epochs", "1", "--data.crop_width", "64", "--model.lr", "0", "--model.lr_bounds", "0",
                 "--model.pretrain_steps", "0", "--model.init_weights", str(out),
                 "--model.net.init_args.config.pixelnet", "{channels: 6, dilations: [1, 2, 4, 8, 16], stride: 2}",
                 *QUIET]) == 0
    start = torch.load(out, weights_only=True)["state_dict"]
    end = torch.load(tuned / "checkpoints" / "last.ckpt", weights_only=True)["state_dict"]
    for k in start:
        if "pixelnet" in k:
            assert torch.equal(start[k], end[k]), k


def test_bad_channel_count_is_one_line_error(trained, tmp_path, capsys):
    toy, ckpt = trained
    rc = P.main([str(ckpt), "--data", str(toy), "--channels", "40", "--out", str(tmp_path / "x.ckpt")])
    assert rc == 2
    out = capsys.readouterr().out.strip().splitlines()
    assert out and "--channels must be in [1, 12]" in out[-1] and "last.ckpt" in out[-1]
    assert not (tmp_path / "x.ckpt").exists()
