"""``PolePerception``: the differentiable pole detector, stage by stage.

Pixel stage (torch, exported to ONNX): RGB -> HSV -> colour window; V -> soft edges -> line maps;
segment mask = colour AND NOT edges. Segment stage: connected components of the hard segment mask
(OpenCV, outside the graph), top-K by area; soft moments -> 10 features per segment (7 Hu + log-area
+ cos/sin 2θ); MLP -> pole probability.

Training use (the ``train/`` LightningModule)::

    net = PolePerception.hand_tuned()                 # or PolePerception.from_config(cfg)
    px = net.pixel_forward(image)                     # soft maps, (B, 1, H, W) each
    with torch.no_grad():
        hard = net.pixel_forward(image, hard=True)["segment_mask"]
    labels, k = net.label_segments(hard)              # (B, H, W) int64, K (OpenCV, no gradient)
    feats, valid = net.segment_features(px["segment_mask"], labels, k)   # (B, K, 10), (B, K)
    prob = net.classify(feats)                        # (B, K) in [0, 1]; net.classifier.logits for BCE

Hue is in radians [0, 2π) throughout (kornia's scale).
"""
from __future__ import annotations

import copy
import math

import numpy as np
import torch
from torch import nn

from polenet.perception.classifier import PoleClassifier
from polenet.perception.colour import ColourWindow
from polenet.perception.edges import SoftEdges
from polenet.perception.hough import LineStage
from polenet.perception.hsv import RgbToHsvDamped, _check_image, hsv_planes
from polenet.perception.moments import segment_features as _segment_features
from polenet.perception.pixelnet import PixelNet
from polenet.perception.segments import label_segments as _label_segments
from polenet.perception.segments import segment_mask as _segment_mask
from polenet.runtime.features import N_FEATURES

__all__ = ["PolePerception", "DEFAULT_CONFIG", "circular_mean_std", "SEED_2014_HUE_MEAN", "SEED_2014_HUE_SIGMA"]

# Barranco-Gutierrez et al. 2014: pole hue mean 0.585, sigma 0.045 on a 0..1 hue scale.
SEED_2014_HUE_MEAN = 0.585
SEED_2014_HUE_SIGMA = 0.045

DEFAULT_CONFIG: dict = {
    "colour": {
        "hue_low": 2 * math.pi * (SEED_2014_HUE_MEAN - 3 * SEED_2014_HUE_SIGMA),
        "hue_high": 2 * math.pi * (SEED_2014_HUE_MEAN + 3 * SEED_2014_HUE_SIGMA),
        "sat_low": 0.0, "sat_high": 1.0, "val_low": 0.05, "val_high": 0.95,
        "temperature": 0.02, "learn_bounds": True,
    },
    "chroma_floor": 0.02,
    "edges": {"edge_low": 0.025, "edge_high": 0.075, "temperature": 0.01, "steps": 8, "learn": True},
    "lines": {"n_angles": 5, "length": 31, "line_threshold": 0.6, "temperature": 0.05, "max_tilt_deg": 10.0,
              "stride": 2, "learn": True},
    "segments": {"top_k": 16, "min_area": 50},
    # optional learned per-pixel colour/texture front end (polenet.perception.pixelnet.PixelNet): its
    # pole probability multiplies the colour window; None keeps the seeds' colour box alone
    "pixelnet": None,
    # pixel_score: an 11th classifier feature, the mean PixelNet probability over the segment (needs
    # a pixelnet); the exported graph then also outputs ``pole_prob``
    "classifier": {"hidden": 10, "pixel_score": False},
    "decision_threshold": 0.5,
}


def _merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for key, val in over.items():
        if key not in out:
            raise ValueError(f"unknown perception config key {key!r} (known: {sorted(out)})")
        if isinstance(out[key], dict):
            if not isinstance(val, dict):
                raise ValueError(f"perception config {key!r} must be a mapping, got {val!r}")
            for k2 in val:
                if k2 not in out[key]:
                    raise ValueError(f"unknown perception config key {key}.{k2} (known: {sorted(out[key])})")
            out[key].update(val)
        else:
            out[key] = val
    return out


def circular_mean_std(hue: np.ndarray | torch.Tensor) -> tuple[float, float]:
    """Circular mean (radians, [0, 2π)) and circular standard deviation ``sqrt(-2 ln R)`` of hues."""
    h = np.asarray(hue.detach().cpu() if isinstance(hue, torch.Tensor) else hue, dtype=np.float64).ravel()
    if h.size == 0:
        raise ValueError("no hue values given (0 labelled pole pixels)")
    c, s = np.cos(h).mean(), np.sin(h).mean()
    r = min(max(math.hypot(c, s), 1e-12), 1.0)
    return math.atan2(s, c) % (2 * math.pi), math.sqrt(-2.0 * math.log(r))


class PolePerception(nn.Module):
    """All stages of the pole detector. Build with :meth:`from_config` or :meth:`hand_tuned`."""

    def __init__(self, config: dict | None = None) -> None:
        super().__init__()
        cfg = _merge(DEFAULT_CONFIG, config or {})
        self._config = cfg
        self.hsv = RgbToHsvDamped(cfg["chroma_floor"])
        self.colour = ColourWindow(**cfg["colour"])
        self.edges = SoftEdges(**cfg["edges"])
        self.lines = LineStage(**cfg["lines"])
        if cfg["pixelnet"] is not None and not isinstance(cfg["pixelnet"], dict):
            raise ValueError(f"perception config 'pixelnet' must be a mapping or null, got {cfg['pixelnet']!r}")
        self.pixelnet = PixelNet(**cfg["pixelnet"]) if cfg["pixelnet"] is not None else None
        self.pixel_score = bool(cfg["classifier"]["pixel_score"])
        if self.pixel_score and self.pixelnet is None:
            raise ValueError("perception config classifier.pixel_score needs a pixelnet (the probability it averages)")
        self.classifier = PoleClassifier(n_features=N_FEATURES + self.pixel_score, hidden=cfg["classifier"]["hidden"])
        self.top_k = int(cfg["segments"]["top_k"])
        self.min_area = int(cfg["segments"]["min_area"])
        self.register_buffer("decision_threshold", torch.tensor(float(cfg["decision_threshold"])))

    # -- construction -------------------------------------------------------------------------------
    @classmethod
    def from_config(cls, config: dict) -> "PolePerception":
        """A model from a (partial) config dict; missing keys take :data:`DEFAULT_CONFIG`'s values."""
        return cls(config)

    def config(self) -> dict:
        """The config that rebuilds this architecture, with the *current* learned bounds and thresholds."""
        cfg = copy.deepcopy(self._config)
        cfg["colour"].update(self.colour.bounds())
        cfg["edges"]["edge_low"] = float(self.edges.edge_low.detach())
        cfg["edges"]["edge_high"] = float(self.edges.edge_high.detach())
        cfg["lines"]["line_threshold"] = float(self.lines.line_threshold.detach())
        cfg["decision_threshold"] = float(self.decision_threshold)
        if self.pixelnet is not None:
            cfg["pixelnet"] = self.pixelnet.config()
        return cfg

    @classmethod
    def hand_tuned(cls, **overrides) -> "PolePerception":
        """The seeds' thresholds: hue = 2014 mean ± 3σ (0.585 ± 0.135 of a turn, i.e. 2.83..4.52 rad),
        any saturation, V in [0.05, 0.95]."""
        return cls(overrides)

    @classmethod
    def statistical_fit(cls, h_values: np.ndarray | torch.Tensor, n_sigma: float = 3.0,
                        config: dict | None = None) -> "PolePerception":
        """The 2014 statistical fit: hue window = circular mean ± ``n_sigma`` circular σ of labelled
        pole pixels' hue (radians, as :func:`polenet.perception.hsv.rgb_to_hsv_damped` gives)."""
        cfg = copy.deepcopy(config or {})
        cfg.setdefault("colour", {})
        cfg["colour"].update(cls.statistical_bounds(h_values, n_sigma))
        return cls(cfg)

    @staticmethod
    def statistical_bounds(h_values: np.ndarray | torch.Tensor, n_sigma: float = 3.0) -> dict[str, float]:
        """Hue bounds (radians) of the 2014 statistical fit: circular mean ± ``n_sigma`` σ."""
        mean, sigma = circular_mean_std(h_values)
        half = min(n_sigma * sigma, math.pi - 1e-6)
        return {"hue_low": (mean - half) % (2 * math.pi), "hue_high": (mean + half) % (2 * math.pi)}

    # -- learned values -------------------------------------------------------------------------------
    def colour_bounds(self) -> dict[str, float]:
        """``hue_low, hue_high`` (radians), ``sat_low, sat_high, val_low, val_high`` as floats."""
        return self.colour.bounds()

    @torch.no_grad()
    def set_colour_bounds(self, bounds: dict[str, float]) -> None:
        """Overwrite some or all of the colour bounds (same names and units as :meth:`colour_bounds`)."""
        for name, value in bounds.items():
            if name not in self.colour.bounds():
                raise ValueError(f"unknown colour bound {name!r} (known: {sorted(self.colour.bounds())})")
            getattr(self.colour, name).fill_(float(value))

    def colour_parameters(self) -> list[nn.Parameter]:
        """The six colour-bound Parameters (what the joint fit learns besides the MLP)."""
        return [getattr(self.colour, n) for n in ("hue_low", "hue_high", "sat_low", "sat_high", "val_low", "val_high")]

    def edge_parameters(self) -> list[nn.Parameter]:
        """``edge_low``, ``edge_high`` and ``line_threshold`` (learnable too; off the colour group)."""
        return [self.edges.edge_low, self.edges.edge_high, self.lines.line_threshold]

    # -- stages ---------------------------------------------------------------------------------------
    def pixel_forward(self, image: torch.Tensor, hard: bool = False, lines: bool = True) -> dict[str, torch.Tensor]:
        """Pixel maps of one batch.

        Args:
            image: ``(B, 3, H, W)`` RGB float in [0, 1] (raw / white level: :func:`~polenet.perception.hsv.scale_raw`).
            hard: inference forms (0/1 maps, no gradient through the thresholds).
            lines: run the line stage (``vlines``, ``hlines``); the segment mask does not depend on
                it, and the robot's graph (export format 2) leaves it out.

        Returns:
            dict of ``(B, 1, H, W)`` maps in [0, 1]: ``colour`` (colour window), ``edges``,
            ``vlines`` (80..100°) and ``hlines`` (-10..10°) when ``lines``, ``segment_mask`` (colour
            AND NOT edges); with a PixelNet also ``pole_prob``, its soft probability (in both forms:
            the ``pixel_score`` feature averages it).
        """
        _check_image(image)
        if hard:  # same values, fewer graph ops (no stack/split, no fmod): the exported path
            hsv = hsv_planes(image)
            value = hsv[2]
        else:
            hsv = self.hsv(image)
            value = hsv[:, 2:3]
        colour = self.colour(hsv, hard=hard)
        extra = {}
        if self.pixelnet is not None:  # learned front end: colour box AND per-pixel pole probability
            logit = self.pixelnet(image)
            soft = self.pixelnet.probability(logit) if (self.pixel_score or not hard) else None
            colour = colour * (self.pixelnet.probability(logit, hard=True) if hard else soft)
            if soft is not None:
                extra["pole_prob"] = soft
        edges = self.edges(value, hard=hard)
        if lines:
            extra["vlines"], extra["hlines"] = self.lines(edges, hard=hard)
        return {"colour": colour, "edges": edges, "segment_mask": _segment_mask(colour, edges), **extra}

    def label_segments(self, hard_mask: torch.Tensor, top_k: int | None = None) -> tuple[torch.Tensor, int]:
        """Top-K 8-connected components of the hard segment mask (OpenCV; no gradient).

        Args:
            hard_mask: ``(B, 1, H, W)`` 0/1 (float or bool).
            top_k: segments kept per image; ``None``: the config's ``segments.top_k``.

        Returns ``labels`` ``(B, H, W)`` int64 (0 background, 1..K by decreasing area) and ``K``.
        """
        return _label_segments(hard_mask, self.top_k if top_k is None else int(top_k), self.min_area)

    def segment_features(self, soft_mask: torch.Tensor, labels: torch.Tensor, k: int,
                         pole_prob: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, K, F)`` features from the soft mask inside each label, and ``valid`` ``(B, K)`` bool.

        ``pole_prob`` (``pixel_forward``'s map of that name) is required, and used, when the classifier
        takes the ``pixel_score`` feature (F = 11); otherwise F = 10 and it is ignored.
        """
        if self.pixel_score:
            if pole_prob is None:
                raise ValueError("this model's classifier takes the pixel_score feature: pass pole_prob")
            return _segment_features(soft_mask, labels, k, pole_prob)
        return _segment_features(soft_mask, labels, k)

    def classify(self, features: torch.Tensor) -> torch.Tensor:
        """``(B, K, 10)`` features -> ``(B, K)`` pole probabilities."""
        return self.classifier(features)

    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        """Whole soft pipeline (training convenience): pixel maps + ``labels``, ``features``,
        ``valid`` and ``scores`` ``(B, K)``; labels come from the hard mask of the same image."""
        px = self.pixel_forward(image)
        with torch.no_grad():
            hard = self.pixel_forward(image, hard=True)["segment_mask"]
        labels, k = self.label_segments(hard)
        feats, valid = self.segment_features(px["segment_mask"], labels, k, px.get("pole_prob"))
        return {**px, "labels": labels, "features": feats, "valid": valid, "scores": self.classify(feats)}
