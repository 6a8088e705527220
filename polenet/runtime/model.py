"""Loading an exported polenet ONNX model into onnxruntime, with the checks an untrusted file needs.

NumPy and onnxruntime only. A model is accepted when onnxruntime can load it, its metadata says it
is a polenet model of a format this runtime reads, and its inputs and outputs are the expected ones.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from polenet.errors import InputError
from polenet.runtime.features import FORMAT_MAPS, N_FEATURES

log = logging.getLogger(__name__)

SHIPPED_MODELS = ("stereo", "stereo-fast", "photos", "hand-tuned")
DEFAULT_MODEL = "stereo"
#: model formats this runtime reads (metadata key ``polenet_format``): "1", the five uint8 maps
#: (``polenet export --maps all``); "2", ``segment_mask`` only (what ``polenet export`` writes by default)
SUPPORTED_FORMATS = ("1", "2")
REQUIRED_INPUTS = {"image", "white_level", "features"}
#: outputs a file of each format must have (``pole_prob`` besides, for models with the pixel_score feature)
REQUIRED_OUTPUTS = {fmt: {*maps, "scores"} for fmt, maps in FORMAT_MAPS.items()}


def shipped_model_path(name: str) -> Path:
    """Path of a model shipped inside the package."""
    if name not in SHIPPED_MODELS:
        raise InputError(None, f"unknown model {name!r}: give an ONNX file or one of {', '.join(SHIPPED_MODELS)}")
    ref = resources.files("polenet.models") / f"{name}.onnx"
    with resources.as_file(ref) as p:
        path = Path(p)
    if not path.is_file():
        raise InputError(path, f"shipped model {name!r} is missing from this installation")
    return path


def resolve_model(model: str | os.PathLike | None) -> tuple[str, Path]:
    """(display name, path) for a model argument: ``None``, a shipped name, or a file."""
    if model is None:
        model = DEFAULT_MODEL
    if isinstance(model, str) and model in SHIPPED_MODELS and not Path(model).exists():
        return model, shipped_model_path(model)
    path = Path(model)
    return path.stem, path


def session_options(threads: int = 0):
    """The onnxruntime session options the runtime runs every model with: extended graph optimisations
    (``ORT_ENABLE_ALL`` measured no faster, docs/perception.md), ``threads`` intra-op threads (0: one per
    core), intra-op threads that do not spin between runs (measured faster on 2 cores: the shared
    NOTES-kornia-onnx.md)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    opts.log_severity_level = 3
    return opts


@dataclass
class OnnxModel:
    """An onnxruntime session over a validated polenet model.

    Attributes:
        name: display name (shipped name or file stem).
        path: the ONNX file.
        sha256: hex digest of the file.
        metadata: the model's ``metadata_props``; JSON values decoded.
        session: the ``onnxruntime.InferenceSession``.
        format: the graph layout (``polenet_format``), one of :data:`SUPPORTED_FORMATS`.
    """

    name: str
    path: Path
    sha256: str
    metadata: dict
    session: object
    format: str = "1"

    @classmethod
    def load(cls, model: str | os.PathLike | None = None, threads: int = 2) -> "OnnxModel":
        import onnxruntime as ort

        name, path = resolve_model(model)
        if not path.exists():
            raise InputError(path, "model file does not exist")
        if path.is_dir():
            raise InputError(path, "is a folder, not an ONNX model file")
        data = path.read_bytes()
        if not data:
            raise InputError(path, "model file is empty")
        try:
            session = ort.InferenceSession(data, sess_options=session_options(threads),
                                           providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types for corrupt/foreign files
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise InputError(path, f"not a loadable ONNX model (corrupt, truncated or foreign): {first[:200]}") from None
        meta = session.get_modelmeta()
        raw = meta.custom_metadata_map
        if meta.producer_name != "polenet" or "polenet_version" not in raw:
            raise InputError(path, "ONNX model was not exported by polenet (producer/metadata missing)")
        fmt = raw.get("polenet_format", "1")
        if fmt not in SUPPORTED_FORMATS:
            raise InputError(path, f"model format {fmt!r} is not supported by this runtime (reads {', '.join(SUPPORTED_FORMATS)})")
        inputs = {i.name for i in session.get_inputs()}
        outputs = {o.name for o in session.get_outputs()}
        if not REQUIRED_INPUTS <= inputs or not REQUIRED_OUTPUTS[fmt] <= outputs:
            raise InputError(path, f"model inputs/outputs {sorted(inputs)} -> {sorted(outputs)} are not those of a "
                                   "polenet perception model")
        metadata = {}
        for key, value in raw.items():
            try:
                metadata[key] = json.loads(value)
            except (ValueError, TypeError):
                metadata[key] = value
        width = next(i.shape[1] for i in session.get_inputs() if i.name == "features")
        names = metadata.get("feature_names")
        if width not in (N_FEATURES, N_FEATURES + 1) or (isinstance(names, list) and len(names) != width):
            raise InputError(path, f"model takes {width} features per segment, its metadata names "
                                   f"{len(names) if isinstance(names, list) else 'none'}: not a polenet model this runtime reads")
        if width == N_FEATURES + 1 and "pole_prob" not in outputs:
            raise InputError(path, "model takes the pixel_score feature but has no pole_prob output")
        return cls(name=name, path=path, sha256=hashlib.sha256(data).hexdigest(), metadata=metadata, session=session,
                   format=fmt)

    def input_names(self) -> list[str]:
        return [i.name for i in self.session.get_inputs()]

    def output_names(self) -> list[str]:
        return [o.name for o in self.session.get_outputs()]

    def map_names(self) -> list[str]:
        """The uint8 pixel maps this file outputs (all five in format 1, ``segment_mask`` in format 2)."""
        return list(FORMAT_MAPS[self.format])

    def run(self, feeds: dict[str, np.ndarray], outputs: list[str] | None = None) -> dict[str, np.ndarray]:
        names = outputs or self.output_names()
        return dict(zip(names, self.session.run(names, feeds)))
