"""Per-segment soft image moments: seven Hu invariants, area and orientation, as MLP features.

Moments are mask-weighted (the soft mask inside each labelled segment, so gradients reach the colour
bounds) and computed in float64 in two passes (centroid first, then central moments about it: no
cancellation of large raw moments). On a hard 0/1 mask they equal ``cv2.moments(mask, binaryImage=True)``
and the Hu invariants ``cv2.HuMoments`` (test). Feature layout and scales: see
:mod:`polenet.runtime.features` (the NumPy twin the robot runs); ``F = 10``:
7 x ``asinh(hu / scale)``, ``log(area / (H W))``, ``cos 2θ``, ``sin 2θ``.
"""
from __future__ import annotations

import torch
from torch import nn

from polenet.runtime.features import HU_SCALES, N_FEATURES, ORIENTATION_EPS

__all__ = ["segment_moments", "hu_invariants", "segment_features", "SegmentFeatures"]

_ORDERS = ((2, 0), (1, 1), (0, 2), (3, 0), (2, 1), (1, 2), (0, 3))


def segment_moments(mask: torch.Tensor, labels: torch.Tensor, k: int) -> dict[str, torch.Tensor]:
    """Weighted moments of segments ``1..k``.

    Args:
        mask: ``(B, 1, H, W)`` or ``(B, H, W)`` float weights in [0, 1] (soft or hard mask).
        labels: ``(B, H, W)`` int64, 0 = background, ``1..k`` segments.
        k: number of segment slots.

    Returns:
        dict of ``(B, k)`` float64 tensors: ``m00``, ``cx``, ``cy`` (centroid, pixels; x = column,
        y = row) and the central moments ``mu20, mu11, mu02, mu30, mu21, mu12, mu03``.
    """
    if mask.dim() == 4:
        if mask.shape[1] != 1:
            raise ValueError(f"mask must be (B, 1, H, W) or (B, H, W), got {tuple(mask.shape)}")
        mask = mask[:, 0]
    if mask.dim() != 3 or labels.shape != mask.shape:
        raise ValueError(f"mask is {tuple(mask.shape)} and labels {tuple(labels.shape)}: need the same (B, H, W)")
    if labels.dtype != torch.int64:
        raise ValueError(f"labels must be int64, got {labels.dtype}")
    b, h, w = mask.shape
    wt = mask.to(torch.float64).reshape(b, h * w)
    lab = labels.reshape(b, h * w).clamp(0, k)
    ys = torch.arange(h, dtype=torch.float64, device=mask.device).view(h, 1).expand(h, w).reshape(1, h * w)
    xs = torch.arange(w, dtype=torch.float64, device=mask.device).view(1, w).expand(h, w).reshape(1, h * w)

    def per_segment(values: torch.Tensor) -> torch.Tensor:  # (B, HW) -> (B, k)
        out = torch.zeros(b, k + 1, dtype=torch.float64, device=mask.device)
        return out.scatter_add(1, lab, values)[:, 1:]

    m00 = per_segment(wt)  # (B, k)
    safe = m00.clamp_min(1e-12)
    cx = per_segment(wt * xs) / safe
    cy = per_segment(wt * ys) / safe
    pad = torch.zeros(b, 1, dtype=torch.float64, device=mask.device)
    dx = xs - torch.cat([pad, cx], 1).gather(1, lab)  # (B, HW), x - centroid of the pixel's segment
    dy = ys - torch.cat([pad, cy], 1).gather(1, lab)
    out = {"m00": m00, "cx": cx, "cy": cy}
    for p, q in _ORDERS:
        out[f"mu{p}{q}"] = per_segment(wt * dx**p * dy**q)
    return out


def hu_invariants(mom: dict[str, torch.Tensor]) -> torch.Tensor:
    """The seven Hu invariants (OpenCV's formulas) from :func:`segment_moments`.

    Returns:
        ``(B, k, 7)`` float64.
    """
    m00 = mom["m00"].clamp_min(1e-12)
    n = {f"{p}{q}": mom[f"mu{p}{q}"] / m00 ** (1 + (p + q) / 2) for p, q in _ORDERS}
    n20, n11, n02, n30, n21, n12, n03 = (n[x] for x in ("20", "11", "02", "30", "21", "12", "03"))
    t0, t1 = n30 + n12, n21 + n03
    q0, q1 = t0 * t0, t1 * t1
    a, b_ = n30 - 3 * n12, 3 * n21 - n03
    h1 = n20 + n02
    h2 = (n20 - n02) ** 2 + 4 * n11**2
    h3 = a * a + b_ * b_
    h4 = q0 + q1
    h5 = a * t0 * (q0 - 3 * q1) + b_ * t1 * (3 * q0 - q1)
    h6 = (n20 - n02) * (q0 - q1) + 4 * n11 * t0 * t1
    h7 = b_ * t0 * (q0 - 3 * q1) - a * t1 * (3 * q0 - q1)
    return torch.stack([h1, h2, h3, h4, h5, h6, h7], dim=-1)


def segment_features(mask: torch.Tensor, labels: torch.Tensor, k: int, pole_prob: torch.Tensor | None = None
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """MLP input features of segments ``1..k`` (layout in :mod:`polenet.runtime.features`).

    Args:
        mask: ``(B, 1, H, W)`` float in [0, 1], the (soft) segment mask.
        labels: ``(B, H, W)`` int64 from :func:`polenet.perception.segments.label_segments`.
        k: number of segment slots.
        pole_prob: ``(B, 1, H, W)`` per-pixel pole probability (PixelNet): adds the 11th feature, its
            mean over each labelled segment's pixels (differentiable in ``pole_prob``).

    Returns:
        ``features`` ``(B, k, 10)`` (``(B, k, 11)`` with ``pole_prob``) in ``mask``'s dtype (zeros in
        empty slots) and ``valid`` ``(B, k)`` bool (the slot holds a labelled segment).
    """
    h, w = labels.shape[-2], labels.shape[-1]
    mom = segment_moments(mask, labels, k)
    hu = hu_invariants(mom)  # (B, k, 7)
    scales = torch.as_tensor(HU_SCALES, dtype=torch.float64, device=hu.device)
    m00 = mom["m00"]
    log_area = torch.log(m00.clamp_min(1.0) / float(h * w))
    safe = m00.clamp_min(1e-12)
    a = (mom["mu20"] - mom["mu02"]) / safe**2
    b = 2.0 * mom["mu11"] / safe**2
    r = torch.sqrt(a * a + b * b).clamp_min(ORIENTATION_EPS)
    feats = torch.cat([torch.asinh(hu / scales), log_area[..., None], (a / r)[..., None], (b / r)[..., None]], -1)
    b_, hw = labels.shape[0], h * w
    counts = torch.zeros(b_, k + 1, dtype=torch.int64, device=labels.device)
    counts = counts.scatter_add(1, labels.reshape(b_, hw).clamp(0, k), torch.ones_like(labels.reshape(b_, hw)))
    valid = counts[:, 1:] > 0  # (B, k)
    if pole_prob is not None:
        if pole_prob.shape != mask.shape:
            raise ValueError(f"pole_prob is {tuple(pole_prob.shape)}, mask is {tuple(mask.shape)}")
        sums = torch.zeros(b_, k + 1, dtype=pole_prob.dtype, device=labels.device)
        sums = sums.scatter_add(1, labels.reshape(b_, hw).clamp(0, k), pole_prob.reshape(b_, hw))
        score = sums[:, 1:] / counts[:, 1:].clamp_min(1).to(pole_prob.dtype)
        feats = torch.cat([feats, score.to(feats.dtype)[..., None]], -1)
    feats = torch.where(valid[..., None], feats, torch.zeros_like(feats))
    assert feats.shape[-1] == N_FEATURES + (pole_prob is not None)
    return feats.to(mask.dtype), valid


class SegmentFeatures(nn.Module):
    """Module form of :func:`segment_features` (no parameters)."""

    def forward(self, mask: torch.Tensor, labels: torch.Tensor, k: int, pole_prob: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        return segment_features(mask, labels, k, pole_prob)
