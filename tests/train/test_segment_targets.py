"""Which segments the segment loss calls "pole": the evaluation's box rule against the old majority rule."""
from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("lightning")

from polenet.train.module import segment_targets  # noqa: E402


def _scene():
    """One 60x80 image: a pole (instance 1, columns 20..29, all rows) and three segments: 1 = the pole
    leaking into a wall strip beside it (more wall than pole), 2 = a fragment on the pole's top,
    3 = a segment far from any pole."""
    inst = torch.zeros(1, 1, 60, 80, dtype=torch.int64)
    inst[0, 0, :, 20:30] = 1
    labels = torch.zeros(1, 60, 80, dtype=torch.int64)
    labels[0, 5:60, 20:40] = 1   # leaky: box (20,5)-(40,60): IoU 10*55/(20*55+600-550) = 0.48
    labels[0, 0:5, 20:30] = 2    # fragment above it, entirely on the pole
    labels[0, 20:40, 60:70] = 3
    return labels, inst


def test_box_rule_takes_the_leaking_pole_and_rejects_fragments():
    labels, inst = _scene()
    labels[0, 5:60, 30:40] = 0  # make segment 1 a clean pole but for rows 0..4 (segment 2)
    labels[0, 5:60, 20:35] = 1  # ... leaking 5 px into the wall: box IoU 10*55 / (15*55 + 600 - 550) = 0.63
    target = segment_targets(labels, 3, inst, "box")
    assert target.tolist() == [[1.0, 0.0, 0.0]]
    # the old rule: segment 1 is 10/15 on the pole (a pole), so is the fragment
    assert segment_targets(labels, 3, inst, "majority").tolist() == [[1.0, 1.0, 0.0]]


def test_box_rule_needs_iou_half_and_one_segment_per_pole():
    labels, inst = _scene()  # segment 1's box IoU with the pole is 0.48 < 0.5
    assert segment_targets(labels, 3, inst, "box").tolist() == [[0.0, 0.0, 0.0]]
    two = torch.cat([inst, inst])  # two images, the second with no segment at all
    labs = torch.cat([labels, torch.zeros_like(labels)])
    labs[0, 5:60, 31:40] = 0  # segment 1 now 1 px wider than the pole: box IoU 0.84
    out = segment_targets(labs, 3, two, "box")
    assert out.tolist() == [[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]


def test_no_poles_no_segments_and_a_bad_rule():
    labels, inst = _scene()
    assert segment_targets(labels, 3, torch.zeros_like(inst), "box").sum() == 0
    assert segment_targets(labels[:, :0], 0, inst, "box").shape == (1, 0)
    with pytest.raises(ValueError, match="segment_target"):
        segment_targets(labels, 3, inst, "iou")


def test_pixel_loss_balance_and_dice():
    import torch.nn.functional as F

    from polenet.train.module import pixel_loss

    g = torch.Generator().manual_seed(0)
    target = torch.zeros(2, 1, 20, 30)
    target[:, :, :, 10:14] = 1
    valid = torch.ones_like(target)
    logit = torch.randn(2, 1, 20, 30, generator=g)
    # the old loss of the joint fit: class-balanced BCE with half the weight on the pole pixels
    frac = target.mean()
    w = torch.where(target > 0.5, 0.5 / frac, 0.5 / (1 - frac))
    old = (F.binary_cross_entropy_with_logits(logit, target, reduction="none") * w).mean()
    assert torch.allclose(pixel_loss(logit, target, valid, logits=True), old)
    assert torch.allclose(pixel_loss(torch.sigmoid(logit), target, valid), old, atol=1e-5)
    # a lower pole share penalises false "pole" pixels more: a mask that spills beside the pole loses
    spill = torch.full_like(logit, -4.0)
    spill[:, :, :, 6:18] = 4.0
    exact = torch.where(target > 0.5, 4.0, -4.0)
    for balance in (0.5, 0.2):
        assert pixel_loss(spill, target, valid, balance, logits=True) > pixel_loss(exact, target, valid, balance, logits=True)
    r = lambda b, d: float(pixel_loss(spill, target, valid, b, d, logits=True) - pixel_loss(exact, target, valid, b, d, logits=True))
    assert r(0.2, 0.0) > r(0.5, 0.0)
    assert r(0.2, 1.0) > r(0.2, 0.0)  # the Dice term adds the spill's lost overlap
    # only valid pixels count
    half = valid.clone()
    half[..., 15:] = 0
    moved = logit.clone()
    moved[..., 15:] = 100.0
    assert torch.allclose(pixel_loss(logit, target, half, 0.2, 1.0, logits=True),
                          pixel_loss(moved, target, half, 0.2, 1.0, logits=True))


def test_pixel_loss_boundary_weighs_the_band_beside_the_pole():
    from polenet.train.module import pixel_loss

    target = torch.zeros(1, 1, 20, 40)
    target[:, :, :, 18:22] = 1
    valid = torch.ones_like(target)
    exact = torch.where(target > 0.5, 4.0, -4.0)
    spill = exact.clone()
    spill[:, :, :, 14:18] = 4.0   # a leak into the 4 px beside the pole
    far = exact.clone()
    far[:, :, :, 0:4] = 4.0       # as many wrong pixels, 14 px away
    plain = lambda x: float(pixel_loss(x, target, valid, 0.35, logits=True))
    band = lambda x: float(pixel_loss(x, target, valid, 0.35, logits=True, boundary=3.0, boundary_px=6))
    assert abs(plain(spill) - plain(far)) < 1e-5          # the plain loss does not see where they are
    assert band(spill) > plain(spill) + 0.1               # the band's pixels weigh 1 + 3 times
    # far from the pole the wrong pixels cost what they did; the band adds only its right pixels' small BCE
    assert abs((band(far) - plain(far)) - (band(exact) - plain(exact))) < 1e-5
    assert band(exact) - plain(exact) < 0.02
    assert torch.allclose(pixel_loss(spill, target, valid, 0.35, logits=True, boundary=0.0),
                          pixel_loss(spill, target, valid, 0.35, logits=True))
    with pytest.raises(ValueError, match="boundary"):
        pixel_loss(spill, target, valid, 0.35, logits=True, boundary=-1.0)
