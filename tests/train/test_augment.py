"""The training images' augmentation (train/datamodule.py): what each part does, and what it leaves alone."""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from polenet.errors import InputError  # noqa: E402
from polenet.train.datamodule import AUGMENT_DEFAULTS, PoleImages, augment_image  # noqa: E402

OFF = {k: 0.0 for k in AUGMENT_DEFAULTS}


def _item(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    img = torch.from_numpy(rng.uniform(0.1, 0.9, (3, 24, 32)).astype(np.float32))
    mask = torch.zeros(1, 24, 32)
    mask[:, :, 3:7] = 1.0  # a pole near the left border
    return {"image": img, "pole_mask": mask, "instances": mask.long(), "path": "x.png"}


def test_all_parts_off_is_the_identity():
    item = _item()
    out = augment_image(item, OFF, np.random.default_rng(0))
    assert torch.allclose(out["image"], item["image"], atol=1e-6)
    assert torch.equal(out["pole_mask"], item["pole_mask"])


def test_flip_mirrors_image_and_labels_together():
    item = _item()
    out = augment_image(item, {**OFF, "flip": 1.0}, np.random.default_rng(0))
    assert torch.allclose(out["image"], item["image"].flip(-1), atol=1e-6)
    assert torch.equal(out["pole_mask"], item["pole_mask"].flip(-1))
    assert torch.equal(out["instances"], item["instances"].flip(-1))
    assert out["pole_mask"][0, :, 25:29].all() and not out["pole_mask"][0, :, 3:7].any()


def test_hue_and_saturation_leave_grey_grey():
    item = _item()
    grey = item["image"].mean(0, keepdim=True).expand(3, -1, -1).contiguous()
    item["image"] = grey
    out = augment_image(item, {**OFF, "hue_deg": 30.0, "saturation": 1.0}, np.random.default_rng(1))
    assert torch.allclose(out["image"], grey, atol=1e-6)


def test_hue_rotation_keeps_brightness_and_changes_colour():
    item = _item()
    out = augment_image(item, {**OFF, "hue_deg": 30.0}, np.random.default_rng(3))
    assert torch.allclose(out["image"].mean(0), item["image"].mean(0), atol=1e-5)
    assert not torch.allclose(out["image"], item["image"], atol=1e-3)


def test_defaults_stay_in_range_and_repeat_with_the_seed():
    item = _item()
    a = augment_image(item, AUGMENT_DEFAULTS, np.random.default_rng(7))
    b = augment_image(item, AUGMENT_DEFAULTS, np.random.default_rng(7))
    c = augment_image(item, AUGMENT_DEFAULTS, np.random.default_rng(8))
    assert a["image"].shape == item["image"].shape and a["image"].dtype == torch.float32
    assert float(a["image"].min()) >= 0.0 and float(a["image"].max()) <= 1.0
    assert torch.equal(a["image"], b["image"])
    assert not torch.equal(a["image"], c["image"])


def test_unknown_key_is_a_clear_error():
    with pytest.raises(InputError, match="unknown augmentation keys"):
        PoleImages([], augment={"brightnes": 0.2})


def test_jpeg_round_trip_is_a_small_blocky_change():
    item = _item()
    rng = np.random.default_rng(0)
    smooth = torch.from_numpy(np.tile(np.linspace(0.2, 0.8, 32, dtype=np.float32), (3, 24, 1)))
    item["image"] = smooth + torch.from_numpy(rng.normal(0, 0.05, (3, 24, 32)).astype(np.float32))
    item["image"] = item["image"].clamp(0, 1)
    out = augment_image(item, {**OFF, "jpeg": 1.0}, np.random.default_rng(0))
    diff = (out["image"] - item["image"]).abs()
    assert out["image"].shape == item["image"].shape and out["image"].dtype == torch.float32
    assert 0.003 < float(diff.mean()) < 0.1  # changed, but the picture survives
    assert torch.equal(out["pole_mask"], item["pole_mask"])
    # the same draw repeats; probability 0 (the default) leaves the image alone
    again = augment_image(item, {**OFF, "jpeg": 1.0}, np.random.default_rng(0))
    assert torch.equal(out["image"], again["image"])
    assert AUGMENT_DEFAULTS["jpeg"] == 0.0
