import cv2
import kornia
import numpy as np
import pytest
import torch

from polenet.perception.hsv import RgbToHsvDamped, rgb_to_hsv_damped, scale_raw

from perception_images import to_tensor


def test_equals_kornia_and_opencv(real_images):
    img = to_tensor(real_images[0])
    hsv = rgb_to_hsv_damped(img, chroma_floor=0.02)
    torch.testing.assert_close(hsv, kornia.color.rgb_to_hsv(img))
    ref = cv2.cvtColor(real_images[0].astype(np.float32) / 255, cv2.COLOR_BGR2HSV)  # H in degrees
    h_deg = np.degrees(hsv[0, 0].numpy())
    dh = np.abs((h_deg - ref[..., 0] + 180) % 360 - 180)
    sat = ref[..., 1] > 0.01
    assert np.median(dh[sat]) < 1e-2 and np.percentile(dh[sat], 99) < 0.1
    np.testing.assert_allclose(hsv[0, 2].numpy(), ref[..., 2], atol=1e-6)


def test_scale_raw_10_and_16_bit():
    raw = torch.tensor([0.0, 511.5, 1023.0, 2000.0]).view(1, 1, 1, 4).expand(1, 3, 1, 4)
    np.testing.assert_allclose(scale_raw(raw, 1023.0)[0, 0, 0].numpy(), [0, 0.5, 1, 1])
    two = torch.cat([raw, raw]) * torch.tensor([1.0, 64.0]).view(2, 1, 1, 1)
    out = scale_raw(two, torch.tensor([1023.0, 65472.0]))
    torch.testing.assert_close(out[0], out[1])


def test_damping_keeps_value_and_bounds_gradient():
    grey = torch.tensor([0.50, 0.501, 0.502], dtype=torch.float64).view(1, 3, 1, 1).requires_grad_()
    plain = rgb_to_hsv_damped(grey, 0.0)[:, 0].sum()
    (g_plain,) = torch.autograd.grad(plain, grey)
    damped = rgb_to_hsv_damped(grey, 0.02)
    torch.testing.assert_close(damped.detach(), kornia.color.rgb_to_hsv(grey.detach()))
    (g_damped,) = torch.autograd.grad(damped[:, 0].sum(), grey)
    assert g_plain.abs().max() > 300  # (2π/6) / chroma, chroma = 0.002
    assert g_damped.abs().max() < 1.01 * (2 * np.pi / 6) / 0.02  # bounded by the floor


def test_module_equals_function(real_images):
    img = to_tensor(real_images[1])
    torch.testing.assert_close(RgbToHsvDamped(0.05)(img), rgb_to_hsv_damped(img, 0.05))


@pytest.mark.parametrize("bad", [torch.rand(3, 8, 8), torch.rand(1, 4, 8, 8), torch.randint(0, 255, (1, 3, 8, 8))])
def test_bad_input(bad):
    with pytest.raises(ValueError, match="image must"):
        rgb_to_hsv_damped(bad)


def test_gradcheck():
    img = (torch.rand(1, 3, 5, 6, dtype=torch.float64) * 0.8 + 0.1).requires_grad_()
    assert torch.autograd.gradcheck(lambda x: rgb_to_hsv_damped(x, 0.0), (img,))


def test_planes_bit_identical_to_kornia(real_images):
    from polenet.perception.hsv import hsv_planes

    ties = torch.randint(0, 4, (1, 3, 96, 128), generator=torch.Generator().manual_seed(0)) / 3.0
    img = torch.cat([to_tensor(real_images[0]), torch.rand(1, 3, 96, 128), torch.zeros(1, 3, 96, 128), ties])
    img[2, :, :10] = 0.5  # grey; ties: every order of equal channels (the hue's branch selection)
    ref = kornia.color.rgb_to_hsv(img)
    h, s, v = hsv_planes(img)
    assert torch.equal(torch.cat([h, s, v], 1), ref)
