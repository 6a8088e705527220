"""A small per-pixel colour/texture network: the learned front end for real photos.

An HSV box cannot tell a grey pole from a grey sky or road in real street photos (the poles-real set:
dash-cam, phone and drone shots). This network looks at a pixel's colour *and* its neighbourhood
(dilated 3x3 convolutions, receptive field 61 px at the default dilations) and gives a per-pixel
pole probability that replaces the colour box's mask before the components and moments; the rest of
the pipeline (segments, Hu features, MLP) is unchanged. Plain Conv/ReLU: exports to ONNX exactly.
"""
from __future__ import annotations

import torch
from torch import nn

__all__ = ["pixel_features", "PixelNet"]


def pixel_features(image: torch.Tensor) -> torch.Tensor:
    """Input channels of :class:`PixelNet`: RGB centred, and the grey image's x/y gradients.

    Args:
        image: ``(B, 3, H, W)`` RGB float in [0, 1].

    Returns:
        ``(B, 5, H, W)`` float.
    """
    if not isinstance(image, torch.Tensor) or image.dim() != 4 or image.shape[1] != 3:
        raise ValueError(f"image must be (B, 3, H, W) RGB, got {getattr(image, 'shape', type(image))}")
    grey = image.mean(1, keepdim=True)
    pad = nn.functional.pad
    gx = pad(0.5 * (grey[..., :, 2:] - grey[..., :, :-2]), (1, 1, 0, 0))  # (B, 1, H, W), 0 on the border
    gy = pad(0.5 * (grey[..., 2:, :] - grey[..., :-2, :]), (0, 0, 1, 1))
    return torch.cat([image - 0.5, 4.0 * gx, 4.0 * gy], dim=1)


class PixelNet(nn.Module):
    """Dilated fully-convolutional per-pixel classifier.

    Args:
        channels: feature channels of the hidden layers.
        dilations: dilation of each 3x3 layer (receptive field ``1 + 2 * sum(dilations)``).
        stride: the network runs on an image downscaled by this factor (average pooling) and its
            logits are upsampled back (bilinear): 2 cuts the cost by 4 for thin-but-long poles.
        threshold: the logit above which a pixel is "pole" in the hard form (the soft form is
            ``sigmoid(logit - threshold)``). Training with class-balanced BCE biases the logits towards
            "pole"; the second stage (:mod:`polenet.train.refit_classifier`) picks this threshold on the
            validation split, for the most poles that come out as one segment of their own.
    """

    def __init__(self, channels: int = 12, dilations: tuple[int, ...] = (1, 2, 4, 8, 16), stride: int = 2,
                 threshold: float = 0.0):
        super().__init__()
        if stride < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        self.stride = int(stride)
        self.dilations = tuple(int(d) for d in dilations)
        self.channels = int(channels)
        self.threshold = float(threshold)
        layers: list[nn.Module] = []
        cin = 5
        for d in self.dilations:
            layers += [nn.Conv2d(cin, channels, 3, padding=d, dilation=d), nn.ReLU(inplace=False)]
            cin = channels
        layers.append(nn.Conv2d(cin, 1, 1))
        self.body = nn.Sequential(*layers)
        with torch.no_grad():  # start unsure everywhere, slightly below 0.5
            self.body[-1].bias.fill_(-1.0)

    def config(self) -> dict:
        return {"channels": self.channels, "dilations": list(self.dilations), "stride": self.stride,
                "threshold": self.threshold}

    def probability(self, logit: torch.Tensor, hard: bool = False) -> torch.Tensor:
        """Pole probability from :meth:`forward`'s logits: ``logit > threshold`` (hard, 0/1) or
        ``sigmoid(logit - threshold)`` (soft)."""
        if hard:
            return (logit > self.threshold).to(logit.dtype)
        return torch.sigmoid(logit - self.threshold)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """Per-pixel pole logits.

        Args:
            image: ``(B, 3, H, W)`` RGB float in [0, 1].

        Returns:
            ``(B, 1, H, W)`` logits (sigmoid gives the pole probability).
        """
        x = pixel_features(image)
        h, w = x.shape[-2:]
        if self.stride > 1:
            # pad by stride - 1 then floor-mode pooling: ceil(H / stride) cells without the size guards
            # that ceil_mode leaves (torch.export refuses those for dynamic odd sizes)
            s = self.stride - 1
            x = nn.functional.avg_pool2d(nn.functional.pad(x, (0, s, 0, s), mode="replicate"), self.stride, self.stride)
        y = self.body(x)
        if self.stride > 1:
            y = nn.functional.interpolate(y, size=(h, w), mode="bilinear", align_corners=False)
        return y
