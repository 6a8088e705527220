"""Training on exposure-normalised images (``--data.exposure``): the runtime's rule, in the checkpoint, in the export."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("lightning")

from polenet.errors import InputError  # noqa: E402
from polenet.runtime.exposure import Exposure  # noqa: E402
from polenet.train.datamodule import PoleDataModule, PoleImages, apply_exposure, exposure_rule  # noqa: E402

from toydata import make_toy_dataset  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
RULE = Exposure(target=0.5, power=1.0)


def _item(level: float, width: int = 64) -> dict:
    rng = np.random.default_rng(0)
    img = torch.from_numpy((level * rng.uniform(0.5, 1.5, (3, 24, width))).clip(0, 1).astype(np.float32))
    mask = torch.zeros(1, 24, width)
    mask[:, :, 30:34] = 1.0
    return {"image": img, "pole_mask": mask, "instances": mask.long(), "path": "x.png"}


def test_the_gain_is_the_runtimes_on_the_same_image():
    item = _item(0.2)
    bgr8 = np.round(item["image"].permute(1, 2, 0).numpy()[:, :, ::-1] * 255.0).astype(np.uint8)
    item["image"] = torch.from_numpy(bgr8[:, :, ::-1].transpose(2, 0, 1).astype(np.float32) / 255.0)
    gain = RULE.gain(bgr8, 255.0)  # what the Detector computes on the 8-bit left image
    assert gain > 1.5  # a dim image is brightened (the test can fail)
    out = apply_exposure(item, RULE)
    expected = np.minimum(bgr8.astype(np.float32) * np.float32(gain), 255.0) / 255.0
    np.testing.assert_allclose(out["image"].permute(1, 2, 0).numpy()[:, :, ::-1], expected, atol=1e-6)
    assert torch.equal(out["pole_mask"], item["pole_mask"])


def test_dim_and_bright_copies_come_out_alike():
    dim, bright = apply_exposure(_item(0.15), RULE), apply_exposure(_item(0.6), RULE)
    med = [float(np.median(x["image"].numpy())) for x in (dim, bright)]
    assert abs(med[0] - med[1]) < 0.03, med
    assert float(np.median(_item(0.15)["image"].numpy())) < 0.2  # they were not alike before


def test_the_strip_is_cut_after_the_whole_image_is_normalised():
    """The gain is the whole image's (as at run time), not the strip's."""
    item = _item(0.2, width=96)
    item["image"][:, :, :48] *= 0.2  # a dark left half: the strip's median differs from the image's
    ds = PoleImages([], crop_width=32, exposure=RULE)
    ds._cache[0] = item
    ds.items = [(Path("x.png"), ())]
    strip = ds[0]["image"]
    whole = apply_exposure(item, RULE)["image"]
    x0 = next(x for x in range(96 - 31) if torch.allclose(whole[..., x:x + 32], strip, atol=1e-6))
    assert 0 <= x0  # found: the strip is a piece of the normalised whole image


def test_a_bad_rule_is_a_clear_error():
    with pytest.raises(InputError, match="bad exposure rule"):
        exposure_rule({"target": 1.5})
    with pytest.raises(InputError, match="bad exposure rule"):
        PoleDataModule(data="x", exposure={"target": 0.5, "gamma": 2})
    assert exposure_rule(None) is None


def test_the_rule_goes_into_the_checkpoint_and_the_exported_model(tmp_path):
    from polenet.cli.main import main
    from polenet.runtime.detector import Detector

    toy = make_toy_dataset(tmp_path / "toy", n_pairs=4)
    run = tmp_path / "run"
    rc = main(["train", "--data", str(toy), "--config", str(REPO / "configs/joint.yaml"), "--out", str(run),
               "--trainer.max_epochs", "1", "--trainer.enable_progress_bar", "false",
               "--data.exposure", json.dumps({"target": 0.45, "power": 0.5})])
    assert rc == 0
    ckpt = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)
    assert ckpt["polenet"]["exposure"] == {"target": 0.45, "power": 0.5, "min_gain": 0.25, "max_gain": 4.0}
    out = tmp_path / "m.onnx"
    assert main(["export", str(run / "checkpoints" / "last.ckpt"), "--out", str(out)]) == 0
    det = Detector.load(str(out))
    assert det.exposure == Exposure(target=0.45, power=0.5)
    # without the option nothing is stored, and the export has no rule
    run2 = tmp_path / "run2"
    assert main(["train", "--data", str(toy), "--config", str(REPO / "configs/joint.yaml"), "--out", str(run2),
                 "--trainer.max_epochs", "1", "--trainer.enable_progress_bar", "false"]) == 0
    assert torch.load(run2 / "checkpoints" / "last.ckpt", weights_only=True)["polenet"]["exposure"] is None
    out2 = tmp_path / "m2.onnx"
    assert main(["export", str(run2 / "checkpoints" / "last.ckpt"), "--out", str(out2)]) == 0
    assert Detector.load(str(out2)).exposure is None
