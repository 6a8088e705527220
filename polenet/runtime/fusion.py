"""The stereo score: one pole probability from both cameras' classifiers and the pole's 3D.

In a single photo a pole's ``score`` is the segment classifier's probability. In a calibrated stereo
pair the detector knows more about a left segment than its shape and colour: whether the right image
has a partner segment, how sure the classifier is of that one, and whether their 3D is a pole's (the
diameter inside the pole spec, the two cameras' radii alike, as a round pole's are). A model whose
metadata holds ``stereo_fusion`` scores a stereo candidate by a logistic model of those (fitted on
labelled pairs by :mod:`polenet.train.fit_fusion`, stored in the ONNX file beside the network); the
pole's ``score`` is that probability, and the model's one decision threshold applies to it, as
INTERFACE.md asks: no listed pole scores under it.

Features of a left candidate (``FEATURES``):

- ``left_logit``: the logit of the left segment's classifier probability (clipped to 1e-4 .. 1 - 1e-4);
- ``partner``: 1 when a right segment was paired with it (the epipolar pairing of the detector);
- ``partner_logit``: that partner's logit, 0 without one;
- ``verified``: 1 when the pair was measured in 3D with the diameter inside the spec and the radii
  within ``VERIFY_RADIUS_AGREEMENT`` of each other;
- ``radius_disagreement``: ``|r_l - r_r| / max(r_l, r_r)`` of the two cameras' radii, clipped to
  [0, 1]; 1 when either is missing;
- ``depth_step_min``, ``depth_step_max``: the smaller and the larger of the relative depth steps beside
  the segment's two silhouette edges (:mod:`polenet.runtime.depth_step`: ``1 - Z_pole / Z_side``, a
  free-standing pole has the scene behind it on both sides), 0 where unmeasured;
- ``depth_sides``: the fraction of the two sides measured (0, 0.5, 1).

A fusion names the features it uses (``features``, stored with its weights): files fitted before the
depth step (the first five features) are read and run as they were fitted, without measuring it.
"""
from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

__all__ = ["FEATURES", "BASE_FEATURES", "DEPTH_FEATURES", "StereoFusion", "candidate_features", "verified"]

FEATURES = ("left_logit", "partner", "partner_logit", "verified", "radius_disagreement",
            "depth_step_min", "depth_step_max", "depth_sides")
#: the features of the first stereo score (session 8's files)
BASE_FEATURES = FEATURES[:5]
DEPTH_FEATURES = ("depth_step_min", "depth_step_max", "depth_sides")
#: radii of the two cameras within this fraction of each other: a round pole (the verified feature)
VERIFY_RADIUS_AGREEMENT = 0.10


def _logit(p: float) -> float:
    p = min(max(float(p), 1e-4), 1.0 - 1e-4)
    return float(np.log(p / (1.0 - p)))


def verified(m) -> bool:
    """Whether a pole measurement (:class:`~polenet.runtime.pole.PoleMeasurement` or ``None``) confirms a
    pole: measured, diameter inside the spec, the two cameras' radii within ``VERIFY_RADIUS_AGREEMENT``."""
    return bool(m is not None and m.measured and m.diameter_ok is True and m.radii_agree(VERIFY_RADIUS_AGREEMENT))


def candidate_features(left_score: float, partner_score: float | None, measurement, depth=None) -> np.ndarray:
    """The ``FEATURES`` vector of one left candidate (``measurement``: its
    :class:`~polenet.runtime.pole.PoleMeasurement` or ``None``; ``depth``: its
    :class:`~polenet.runtime.depth_step.DepthStep` or ``None``, unmeasured)."""
    m = measurement
    has = partner_score is not None
    r_l = m.extra.get("radius_left_m") if m is not None else None
    r_r = m.extra.get("radius_right_m") if m is not None else None
    dis = 1.0
    if r_l is not None and r_r is not None and max(r_l, r_r) > 0:
        dis = min(1.0, abs(r_l - r_r) / max(r_l, r_r))
    sides = [v for v in ((depth.left, depth.right) if depth is not None else ()) if v is not None]
    return np.array([_logit(left_score), float(has), _logit(partner_score) if has else 0.0, float(verified(m)), dis,
                     min(sides) if sides else 0.0, max(sides) if sides else 0.0, 0.5 * len(sides)])


@dataclass(frozen=True)
class StereoFusion:
    """A logistic model over some of ``FEATURES``.

    Attributes:
        weights: one weight per used feature.
        bias: the intercept.
        floor: left segments scoring under this are not candidates (not measured, not listed).
        features: the names of the features used, in the order of ``weights``; ``None``: all of
            ``FEATURES`` for as many weights, or ``BASE_FEATURES`` for five.
    """

    weights: tuple[float, ...]
    bias: float
    floor: float
    features: tuple[str, ...] | None = None

    def __post_init__(self):
        names = self.features
        if names is None:
            by_count = {len(FEATURES): FEATURES, len(BASE_FEATURES): BASE_FEATURES}
            if len(self.weights) not in by_count:
                raise ValueError(f"stereo_fusion needs {len(FEATURES)} weights ({', '.join(FEATURES)}) or "
                                 f"{len(BASE_FEATURES)}, got {len(self.weights)}")
            names = by_count[len(self.weights)]
        names = tuple(str(n) for n in names)
        unknown = [n for n in names if n not in FEATURES]
        if unknown or len(set(names)) != len(names) or not names:
            raise ValueError(f"stereo_fusion features must be distinct names of {list(FEATURES)}, got {list(names)}")
        if len(self.weights) != len(names):
            raise ValueError(f"stereo_fusion has {len(self.weights)} weights for {len(names)} features")
        object.__setattr__(self, "features", names)
        if not (np.all(np.isfinite(self.weights)) and np.isfinite(self.bias) and 0.0 <= self.floor < 1.0):
            raise ValueError("stereo_fusion weights and bias must be finite, floor in [0, 1)")

    @property
    def uses_depth(self) -> bool:
        """Whether the fusion reads the depth step (the detector measures it only then)."""
        return any(n in DEPTH_FEATURES for n in self.features)

    def probability(self, features: np.ndarray) -> float:
        """The fused probability of a full ``FEATURES`` vector (:func:`candidate_features`)."""
        x = np.asarray(features, np.float64)
        if len(x) != len(FEATURES):
            raise ValueError(f"expected the {len(FEATURES)} FEATURES, got {len(x)} values")
        z = float(np.dot(self.weights, x[[FEATURES.index(n) for n in self.features]]) + self.bias)
        return float(1.0 / (1.0 + np.exp(-np.clip(z, -60.0, 60.0))))

    def to_json(self) -> str:
        return json.dumps({"features": list(self.features), "weights": [float(w) for w in self.weights],
                           "bias": float(self.bias), "floor": float(self.floor)})

    @classmethod
    def from_metadata(cls, value) -> "StereoFusion":
        """From a model's ``stereo_fusion`` metadata (decoded JSON or its string); ``ValueError`` when
        it is not one this runtime reads."""
        if isinstance(value, str):
            value = json.loads(value)
        if not isinstance(value, dict) or not isinstance(value.get("features"), list):
            raise ValueError(f"stereo_fusion metadata must name its features (of {list(FEATURES)})")
        return cls(tuple(float(w) for w in value["weights"]), float(value["bias"]), float(value["floor"]),
                   tuple(value["features"]))
