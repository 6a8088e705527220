"""Exposure normalisation of the network's input: one gain per image (or stereo pair) towards a target.

Another camera, another auto-exposure or another renderer brings the same scene in brighter or darker
than the training images; the per-pixel network and the colour bounds see that as another colour. A
model whose metadata holds ``exposure`` has its input scaled, before the graph, by

    gain = clip((target / median luminance) ** power, min_gain, max_gain)

with the median luminance (OpenCV's BGR to grey weights, every 4th pixel of every 4th row) of the left
image, in fractions of the full scale; both images of a pair get that one gain (the left segments' scores
do not depend on the right image, and the two views stay alike), and the scaled values are clipped to
the full scale. ``power`` 1 brings every image's median to ``target``; 0.5 (the shipped ``stereo`` and
``stereo-fast``) goes half the way in log, so that a scene dim by nature stays dimmer than a sunny
one. Only the network's input is scaled: the geometry (matching, edges, holes) reads the images as they
are. The parameters are chosen on validation data (docs/evaluation.md, session 9) and written into a
model by :mod:`polenet.train.set_exposure`.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields

import cv2
import numpy as np

__all__ = ["Exposure", "median_luminance"]

_STEP = 4  # luminance sampled on every 4th pixel of every 4th row


def median_luminance(images: list[np.ndarray], white_level: float) -> float:
    """Median grey level of ``images`` (BGR, any one dtype) together, as a fraction of ``white_level``."""
    samples = []
    for im in images:
        # in float: 8- and 16-bit data of one scene give one median (no rounding to either's grey levels)
        sub = np.ascontiguousarray(im[::_STEP, ::_STEP], dtype=np.float32)
        grey = cv2.cvtColor(sub, cv2.COLOR_BGR2GRAY) if sub.ndim == 3 else sub
        samples.append(grey.ravel())
    return float(np.median(np.concatenate(samples))) / float(white_level)


@dataclass(frozen=True)
class Exposure:
    """The gain rule (module doc).

    Attributes:
        target: median luminance aimed at, a fraction of full scale, in (0, 1).
        power: the fraction of the correction applied in log (0 = none, 1 = all the way).
        min_gain, max_gain: bounds of the gain.
    """

    target: float
    power: float = 1.0
    min_gain: float = 0.25
    max_gain: float = 4.0

    def __post_init__(self):
        vals = (self.target, self.power, self.min_gain, self.max_gain)
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in vals):
            raise ValueError(f"exposure parameters must be finite numbers, got {vals}")
        if not (0.0 < self.target < 1.0 and 0.0 <= self.power <= 1.0 and 0.0 < self.min_gain <= 1.0 <= self.max_gain):
            raise ValueError("exposure needs 0 < target < 1, 0 <= power <= 1, 0 < min_gain <= 1 <= max_gain, got "
                             f"target {self.target}, power {self.power}, gains {self.min_gain}..{self.max_gain}")

    def gain(self, image: np.ndarray, white_level: float) -> float:
        """The gain for ``image`` (the left image of a pair: its gain serves both)."""
        med = median_luminance([image], white_level)
        if not med > 0.0:
            return float(self.max_gain)
        return float(np.clip((self.target / med) ** self.power, self.min_gain, self.max_gain))

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_metadata(cls, value) -> "Exposure":
        """From a model's ``exposure`` metadata (decoded JSON or its string); ``ValueError`` when unreadable."""
        if isinstance(value, str):
            value = json.loads(value)
        if not isinstance(value, dict) or "target" not in value:
            raise ValueError("exposure metadata must be an object with a target")
        unknown = set(value) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"exposure metadata has unknown keys {sorted(unknown)}")
        return cls(**{k: float(v) for k, v in value.items()})
