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


def test_distillation_fits_the_pruned_student_to_the_teacher(trained, tmp_path, capsys):
    """distill_pixelnet: the loss falls, only the student's PixelNet changes, the result loads at the
    student's width and records how it was made."""
    import json

    from polenet.train import distill_pixelnet as DP

    toy, ckpt = trained
    pruned = tmp_path / "pruned.ckpt"
    P.prune_pixelnet(str(ckpt), str(toy), 4, str(pruned), images=3)
    out = tmp_path / "distilled.ckpt"
    assert DP.main([str(pruned), "--teacher", str(ckpt), "--data", str(toy), "--steps", "40", "--crop-width", "64",
                    "--lr", "0.01", "--out", str(out)]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(report["mask_iou_with_teacher"]) == {"before", "after"}
    start = torch.load(pruned, weights_only=True)
    end = torch.load(out, weights_only=True)
    assert set(start["state_dict"]) == set(end["state_dict"])
    changed = [k for k in start["state_dict"] if not torch.equal(start["state_dict"][k], end["state_dict"][k])]
    assert changed and all(k.startswith("net.pixelnet.") for k in changed)
    (run,) = end["polenet"]["distilled"]
    assert run["teacher"] == str(ckpt) and run["steps"] == 40
    assert end["polenet"]["pruned_from"]["channels"] == 12  # pruning's record is kept
    net, _ = load_perception(str(out))
    assert net.pixelnet.channels == 4


def test_distil_loss_falls_and_is_zero_for_the_teacher_itself(trained):
    import copy

    from polenet.train import distill_pixelnet as DP

    toy, ckpt = trained
    teacher, _ = load_perception(str(ckpt))
    torch.manual_seed(0)
    batch = {"image": torch.rand(2, 3, 48, 64), "valid": torch.ones(2, 1, 48, 64),
             "pole_mask": torch.zeros(2, 1, 48, 64)}
    same = copy.deepcopy(teacher)
    losses = DP.distil(teacher, same, lambda: [batch], steps=2, lr=0.0, log_every=1)
    assert losses == [0.0, 0.0]
    student = copy.deepcopy(teacher)
    with torch.no_grad():
        for p in student.pixelnet.parameters():
            p.add_(0.2 * torch.randn_like(p))
    losses = DP.distil(teacher, student, lambda: [batch], steps=60, lr=0.01, log_every=20)
    assert losses[-1] < 0.5 * losses[0]


def test_distillation_refuses_a_student_of_other_dilations(trained, tmp_path, capsys):
    from polenet.train import distill_pixelnet as DP

    import json

    toy, ckpt = trained
    cfg = load_perception(str(ckpt))[0].config()
    cfg["pixelnet"]["stride"] = 4
    teacher = tmp_path / "stride4.json"
    teacher.write_text(json.dumps(cfg))
    rc = DP.main([str(ckpt), "--teacher", str(teacher), "--data", str(toy), "--out", str(tmp_path / "x.ckpt")])
    out = capsys.readouterr().out.strip().splitlines()
    assert rc == 2 and out and out[-1].startswith("polenet: error:") and "last.ckpt" in out[-1]
    assert "differ in dilations or stride" in out[-1]
    assert not (tmp_path / "x.ckpt").exists()
