"""The detection result and its JSON form (``detections.json`` of INTERFACE.md).

All 3D values are metres in the left camera frame (x right, y down, z forward); pixels are
``[u, v]`` of the unrectified image. A value that could not be measured is ``None`` (JSON ``null``),
never NaN: :func:`jsonable` enforces it for every number that leaves the runtime.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from polenet._version import __version__


def jsonable(value: Any, whole_vectors: bool = True) -> Any:
    """Convert NumPy values to plain JSON values; non-finite numbers become ``None``.

    Args:
        value: dicts, lists, tuples, arrays and scalars, nested.
        whole_vectors: a float array with any non-finite element becomes ``None`` as a whole (a 3D
            vector with one unmeasured component is not a measurement); ``False`` converts arrays
            element by element, as lists are.
    """
    if value is None:
        return None
    if isinstance(value, dict):
        return {str(k): jsonable(v, whole_vectors) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        if whole_vectors and value.size and value.dtype.kind == "f" and not np.all(np.isfinite(value)):
            return None
        return jsonable(value.tolist(), whole_vectors)
    if isinstance(value, (list, tuple)):
        return [jsonable(v, whole_vectors) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        f = float(value)
        return f if math.isfinite(f) else None
    return value


@dataclass
class View2D:
    """A segment in one image: ``bbox`` [x0, y0, x1, y1] (inclusive-exclusive), ``centroid`` [u, v],
    ``axis_angle_deg`` in [0, 180) from the image's horizontal."""

    bbox: Sequence[int]
    centroid: Sequence[float] | None = None
    axis_angle_deg: float | None = None

    def to_json(self, with_axis: bool = True) -> dict:
        out: dict[str, Any] = {"bbox": jsonable(list(self.bbox))}
        if with_axis:
            out["centroid"] = jsonable(None if self.centroid is None else list(self.centroid))
            out["axis_angle_deg"] = jsonable(self.axis_angle_deg)
        return out


@dataclass
class PoleDetection:
    """One detected pole. 3D fields are ``None`` when not measured (single photo, no match, ...)."""

    score: float
    left: View2D
    right: View2D | None = None
    position: np.ndarray | None = None          # (3,) m, point of the axis at the centroid's height
    position_cov: np.ndarray | None = None      # (3, 3) m^2
    axis: np.ndarray | None = None              # (3,) unit, pointing up (negative y)
    inclination_deg: float | None = None
    diameter: float | None = None               # m
    extra: dict = field(default_factory=dict)   # additional documented fields (e.g. diameter_seeds)
    mask: np.ndarray | None = field(default=None, repr=False)        # (H, W) bool, left image
    right_mask: np.ndarray | None = field(default=None, repr=False)  # (H, W) bool, right image

    def to_json(self) -> dict:
        out = {
            "score": jsonable(self.score),
            "left": self.left.to_json(),
            "right": None if self.right is None else self.right.to_json(),
            "position": jsonable(self.position),
            "position_cov": jsonable(self.position_cov),
            "axis": jsonable(self.axis),
            "inclination_deg": jsonable(self.inclination_deg),
            "diameter": jsonable(self.diameter),
        }
        out.update(jsonable(self.extra))
        return out


@dataclass
class HoleDetection:
    left: Sequence[float]
    right: Sequence[float] | None = None
    position: np.ndarray | None = None

    def to_json(self) -> dict:
        return {"left": jsonable(list(self.left)),
                "right": jsonable(None if self.right is None else list(self.right)),
                "position": jsonable(self.position)}


@dataclass
class CrossarmDetection:
    pole: int
    left_bbox: Sequence[int]
    right_bbox: Sequence[int] | None = None
    holes: list[HoleDetection] = field(default_factory=list)
    axis: np.ndarray | None = None
    nuts: list[np.ndarray | None] = field(default_factory=list)
    screw_direction: np.ndarray | None = None
    extra: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        out = {
            "pole": int(self.pole),
            "left": {"bbox": jsonable(list(self.left_bbox))},
            "right": None if self.right_bbox is None else {"bbox": jsonable(list(self.right_bbox))},
            "holes": [h.to_json() for h in self.holes],
            "axis": jsonable(self.axis),
            "nuts": [{"position": jsonable(n)} for n in self.nuts],
            "screw_direction": jsonable(self.screw_direction),
        }
        out.update(jsonable(self.extra))
        return out


@dataclass
class Candidate:
    """A classified segment of the left image, kept for evaluation (PR curves below the threshold)."""

    score: float
    bbox: Sequence[int]
    mask: np.ndarray = field(repr=False)
    #: the stereo score's features (polenet.runtime.fusion.FEATURES) where the detector measured them
    features: np.ndarray | None = field(default=None, repr=False)


@dataclass
class DetectionResult:
    """What :meth:`polenet.Detector.detect` returns; :meth:`to_json` gives ``detections.json``."""

    image_size: tuple[int, int]
    model_name: str
    model_sha256: str
    poles: list[PoleDetection] = field(default_factory=list)
    crossarms: list[CrossarmDetection] = field(default_factory=list)
    candidates: list[Candidate] | None = None
    timing_ms: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {
            "polenet_version": __version__,
            "model": {"name": self.model_name, "sha256": self.model_sha256},
            "image_size": [int(self.image_size[0]), int(self.image_size[1])],
            "poles": [p.to_json() for p in self.poles],
            "crossarms": [c.to_json() for c in self.crossarms],
        }
