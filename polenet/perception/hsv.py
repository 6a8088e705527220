"""RGB to HSV for the colour stage, with raw-sensor scaling and damped hue gradients.

Hue scale, once for the whole package: **radians in [0, 2π)** (kornia's convention). OpenCV's 8-bit
HSV uses H in 0..179 (degrees halved); :func:`polenet.perception.colour.bounds_to_opencv` converts.
S and V are in [0, 1].
"""
from __future__ import annotations

import math

import kornia
import torch
from torch import nn

__all__ = ["scale_raw", "rgb_to_hsv", "rgb_to_hsv_damped", "hsv_planes", "RgbToHsvDamped"]


def scale_raw(raw: torch.Tensor, white_level: torch.Tensor | float) -> torch.Tensor:
    """Bring raw camera values to [0, 1]: ``clamp(raw / white_level, 0, 1)``.

    Args:
        raw: ``(B, 3, H, W)`` float, raw values (0..255 for 8-bit, 0..1023 for 10-bit, ...).
        white_level: full-scale value, a float, a 0-d tensor or a ``(B,)`` tensor (one per image).

    Returns:
        ``(B, 3, H, W)`` float in [0, 1].
    """
    if not isinstance(raw, torch.Tensor) or raw.dim() != 4 or raw.shape[1] != 3:
        raise ValueError(f"raw image must be a (B, 3, H, W) tensor, got {getattr(raw, 'shape', type(raw))}")
    wl = torch.as_tensor(white_level, dtype=raw.dtype, device=raw.device)
    if wl.dim() == 1:
        wl = wl.view(-1, 1, 1, 1)
    return (raw / wl).clamp(0.0, 1.0)


def _check_image(image: torch.Tensor) -> None:
    if not isinstance(image, torch.Tensor):
        raise ValueError(f"image must be a torch.Tensor, got {type(image).__name__}")
    if image.dim() != 4 or image.shape[1] != 3:
        raise ValueError(f"image must be (B, 3, H, W) RGB, got shape {tuple(image.shape)}")
    if not image.is_floating_point():
        raise ValueError(f"image must be float in [0, 1], got dtype {image.dtype}")


def rgb_to_hsv(image: torch.Tensor) -> torch.Tensor:
    """``kornia.color.rgb_to_hsv`` with this package's input check: ``(B, 3, H, W)`` RGB in [0, 1] ->
    H (radians [0, 2π)), S, V."""
    _check_image(image)
    return kornia.color.rgb_to_hsv(image)


def rgb_to_hsv_damped(image: torch.Tensor, chroma_floor: float = 0.0) -> torch.Tensor:
    """kornia's RGB to HSV, with the hue gradient of near-grey pixels scaled down.

    The hue of a pixel with chroma ``c = max(R,G,B) - min(R,G,B)`` has a gradient of order ``1 / c``:
    near-grey pixels (and concrete is near grey) would dominate any loss through hue. With
    ``chroma_floor > 0`` the *value* is unchanged and the hue's gradient is multiplied by
    ``min(1, c / chroma_floor)``, so it stays bounded by about ``1 / chroma_floor``. With 0 this is
    exactly ``kornia.color.rgb_to_hsv`` (what ``gradcheck`` checks).

    Args:
        image: ``(B, 3, H, W)`` RGB float in [0, 1].
        chroma_floor: chroma below which hue gradients are damped, in [0, 1].

    Returns:
        ``(B, 3, H, W)``: H in radians [0, 2π), S and V in [0, 1].
    """
    _check_image(image)
    hsv = kornia.color.rgb_to_hsv(image)
    if chroma_floor <= 0.0 or not torch.is_grad_enabled() or not image.requires_grad:
        return hsv
    hue = hsv[:, 0:1]
    chroma = (image.amax(1, keepdim=True) - image.amin(1, keepdim=True)).detach()
    weight = (chroma / chroma_floor).clamp(max=1.0)  # (B, 1, H, W)
    hue = hue.detach() + (hue - hue.detach()) * weight
    return torch.cat([hue, hsv[:, 1:]], dim=1)


def hsv_planes(image: torch.Tensor, eps: float = 1e-8) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """H, S, V as three ``(B, 1, H, W)`` planes, with kornia's formulas (bit-identical values on
    non-negative input), without kornia's channel stack and with ``x - floor(x)`` in place of the float
    modulo: in the exported graph this saves a Concat, a Split and an fmod per pixel (the inference path).

    The branches of kornia's hue (which channel is the maximum) are selected by multiplying with 0/1
    masks, ``m * a + (1 - m) * b``, instead of ``torch.where``: exact (one term is a product with 0, the
    other with 1) and about a third faster in onnxruntime, whose ``Where`` is not vectorised
    (``benchmarks/perception_speed.py``: 28.7 -> 18.0 ms for a 494x768 pair, 2 threads). For the same
    reason ``S = delta / (max + eps)``: where ``max`` is 0 so is ``delta`` (input >= 0), 0 either way.

    Args:
        image: ``(B, 3, H, W)`` RGB float in [0, 1].
        eps: as kornia's ``rgb_to_hsv``.
    """
    _check_image(image)
    r, g, b = image[:, 0:1], image[:, 1:2], image[:, 2:3]
    max_rgb = torch.maximum(torch.maximum(r, g), b)
    min_rgb = torch.minimum(torch.minimum(r, g), b)
    deltac = max_rgb - min_rgb
    s = deltac / (max_rgb + eps)
    deltac = deltac + (deltac == 0).to(deltac.dtype)  # 1 where grey (the hue numerator is 0 there)
    rc, gc, bc = max_rgb - r, max_rgb - g, max_rgb - b
    is_r = ((r >= g) & (r >= b)).to(r.dtype)
    is_g = (g >= b).to(r.dtype)
    not_r = (gc - rc) + 4.0 * deltac  # blue is the maximum
    not_r = is_g * ((rc - bc) + 2.0 * deltac) + (1.0 - is_g) * not_r
    h = is_r * (bc - gc) + (1.0 - is_r) * not_r
    h = h / deltac / 6.0
    h = 2.0 * math.pi * (h - torch.floor(h))
    h = h * (h < 2.0 * math.pi).to(h.dtype)  # 2π (rounding) -> 0, as kornia
    return h, s, max_rgb


class RgbToHsvDamped(nn.Module):
    """Module form of :func:`rgb_to_hsv_damped`; ``chroma_floor`` is a fixed setting (config)."""

    def __init__(self, chroma_floor: float = 0.02) -> None:
        super().__init__()
        self.chroma_floor = float(chroma_floor)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return rgb_to_hsv_damped(image, self.chroma_floor)
