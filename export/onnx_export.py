"""Export a :class:`~polenet.perception.model.PolePerception` to one ONNX file.

Graph split (docs/perception.md): ONE graph with two independent paths.

- inputs ``image`` ``(B, H, W, 3)`` float32, **BGR raw values** as OpenCV reads them (``img.astype(np.float32)``,
  uint8 or uint16 alike) and ``white_level`` ``(1,)`` float32 (255, 1023, 4095 or 65535:
  :func:`polenet.imageio.white_level`); outputs the hard map ``segment_mask`` ``(B, H, W)`` uint8 0/1
  (graph format "2", ``maps="runtime"``, the default: nothing else is computed, the line stage is not
  in the graph), or the five maps ``segment_mask``, ``colour_mask``, ``edges``, ``vlines``, ``hlines``
  (format "1", ``maps="all"``, for debugging and parity checks).
- input ``features`` ``(N, 10)`` float32 (:func:`polenet.runtime.features.segment_features`), output
  ``scores`` ``(N,)`` float32 probabilities (learned normalisation + MLP inside the graph).
- models whose classifier takes the ``pixel_score`` feature: ``features`` is ``(N, 11)`` and the pixel
  path also outputs ``pole_prob`` ``(B, H, W)`` float32, the PixelNet probability the runtime averages
  over each segment.

Connected components, top-K and Hu moments run between the two paths in OpenCV/NumPy
(:mod:`polenet.runtime.features`); the runtime calls ``run(pixel_outputs, {image, white_level, features:
empty})`` then ``run(["scores"], {..., features})`` (with a 8x8 dummy image: its cost is negligible).
onnxruntime runs every node of the graph whatever outputs are asked for, which is why the robot's graph
(format 2) holds only what the runtime reads. B, H, W and N are dynamic.
"""
from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import torch
from torch import nn

from polenet._version import __version__
from polenet.atomic import atomic_path
from polenet.perception.model import PolePerception
from polenet.runtime.features import FEATURE_NAMES, FORMAT_MAPS, HU_SCALES, MAP_OUTPUTS, N_FEATURES, PIXEL_SCORE

__all__ = ["InferenceGraph", "export_model", "graph_outputs", "PIXEL_OUTPUTS", "INPUT_ENCODING", "MAPS"]

log = logging.getLogger(__name__)

PIXEL_OUTPUTS = MAP_OUTPUTS  # the five uint8 maps of format 1, in output order
INPUT_ENCODING = ("image: (B, H, W, 3) float32 BGR raw sensor values (uint8 or uint16 cast to float); "
                  "white_level: (1,) float32 full-scale value; features: (N, F) float32, F = len(feature_names)")
OPSET = 18
#: ``maps`` choice -> graph layout version (metadata ``polenet_format``, checked by
#: polenet.runtime.model.SUPPORTED_FORMATS): "runtime" computes only what the detector reads
MAPS = {"runtime": "2", "all": "1"}


def graph_outputs(perception: PolePerception, maps: str = "runtime") -> list[str]:
    """The output names of the graph :func:`export_model` writes for ``maps`` ("runtime" or "all")."""
    if maps not in MAPS:
        raise ValueError(f"maps must be one of {', '.join(MAPS)}, got {maps!r}")
    return [*FORMAT_MAPS[MAPS[maps]], *(["pole_prob"] if perception.pixel_score else []), "scores"]


class InferenceGraph(nn.Module):
    """The exported computation: hard pixel stage + MLP on runtime-computed features.

    Args:
        perception: the model.
        maps: ``"runtime"`` (format 2): outputs ``segment_mask`` (+ ``pole_prob``) and ``scores``, no
            line stage; ``"all"`` (format 1): the five maps of :data:`PIXEL_OUTPUTS` first.
    """

    def __init__(self, perception: PolePerception, maps: str = "runtime") -> None:
        super().__init__()
        if maps not in MAPS:
            raise ValueError(f"maps must be one of {', '.join(MAPS)}, got {maps!r}")
        self.perception = perception
        self.maps = maps
        self.map_names = FORMAT_MAPS[MAPS[maps]]

    def forward(self, image: torch.Tensor, white_level: torch.Tensor, features: torch.Tensor):
        # transpose first, then reverse the 3 contiguous channel planes (reversing the interleaved last
        # axis is a strided Slice over every pixel)
        rgb = image.permute(0, 3, 1, 2).flip(1) / white_level.reshape(1, 1, 1, 1)  # (B, 3, H, W)
        px = self.perception.pixel_forward(rgb.clamp(0.0, 1.0), hard=True, lines=self.maps == "all")
        maps = tuple(px[k if k != "colour_mask" else "colour"][:, 0].to(torch.uint8) for k in self.map_names)
        scores = self.perception.classify(features)  # (N,)
        if self.perception.pixel_score:
            return (*maps, px["pole_prob"][:, 0].to(torch.float32), scores)
        return (*maps, scores)


def _metadata(perception: PolePerception, metadata: dict, maps: str) -> dict[str, str]:
    clf = perception.classifier
    meta = {
        "polenet_version": __version__,
        "polenet_format": MAPS[maps],
        "learned_bounds": json.dumps(perception.colour.bounds()),
        "hue_scale": "radians [0, 2pi)",
        "feature_names": json.dumps(list(FEATURE_NAMES) + ([PIXEL_SCORE] if perception.pixel_score else [])),
        "feature_hu_scales": json.dumps([float(s) for s in HU_SCALES]),
        "feature_normalisation": json.dumps({"mean": clf.feature_mean.tolist(), "std": clf.feature_std.tolist()}),
        "decision_threshold": repr(float(perception.decision_threshold)),
        "input_encoding": INPUT_ENCODING,
        "perception_config": json.dumps(perception.config()),
        "top_k": str(perception.top_k),
        "min_area": str(perception.min_area),
        "training_config": "{}",
        "data_hash": "",
    }
    for key, value in metadata.items():
        meta[str(key)] = value if isinstance(value, str) else json.dumps(value)
    return meta


def _name_dims(model) -> None:
    """Give the exporter's symbolic sizes (``s40``, ...) readable names throughout the graph."""
    g = model.graph
    dims = g.input[0].type.tensor_type.shape.dim
    names = {dims[0].dim_param: "batch", dims[1].dim_param: "height", dims[2].dim_param: "width",
             g.input[2].type.tensor_type.shape.dim[0].dim_param: "n_segments"}
    for vi in (*g.input, *g.output, *g.value_info):
        for d in vi.type.tensor_type.shape.dim:
            if d.dim_param in names:
                d.dim_param = names[d.dim_param]


def export_model(perception: PolePerception, out_path: str | os.PathLike, metadata: dict | None = None,
                 maps: str = "runtime") -> Path:
    """Write ``perception`` as one ONNX file (dynamo exporter, opset 18), atomically.

    Args:
        perception: the model (its current parameters are baked in).
        out_path: target ``.onnx`` path; written via a temporary file and a rename.
        metadata: extra ``metadata_props`` (e.g. ``training_config``, ``data_hash``, ``model_name``);
            non-string values are stored as JSON.
        maps: ``"runtime"`` (default): graph format 2, the pixel outputs the detector reads
            (``segment_mask``, ``pole_prob`` for pixel_score models) and nothing else computed;
            ``"all"``: format 1, also ``colour_mask``, ``edges``, ``vlines``, ``hlines`` (debugging, parity).

    Returns:
        the path written.
    """
    import onnx

    out_path = Path(out_path)
    outputs = graph_outputs(perception, maps)
    graph = InferenceGraph(perception, maps).eval()
    # batch 2 in the example: torch.export specialises sizes 0 and 1
    example = (torch.rand(2, 64, 96, 3) * 255, torch.tensor([255.0]),
               torch.zeros(4, N_FEATURES + perception.pixel_score))
    side = perception.pixelnet.min_side() if perception.pixelnet is not None else 8
    dynamic = {
        "image": {0: torch.export.Dim("batch", min=1, max=64), 1: torch.export.Dim("height", min=side, max=8192),
                  2: torch.export.Dim("width", min=side, max=8192)},
        "white_level": None,
        "features": {0: torch.export.Dim("n_segments", min=0, max=1 << 20)},
    }
    with torch.no_grad():
        # strict torch.export first: a stage that specialises a dynamic size fails here, loudly,
        # instead of exporting a graph that silently works for one image size only
        program = torch.export.export(graph, example, dynamic_shapes=dynamic)
        onnx_program = torch.onnx.export(
            program, dynamo=True, opset_version=OPSET,
            input_names=["image", "white_level", "features"],
            output_names=outputs,
            report=False, verbose=False,
        )
    model = onnx_program.model_proto
    _name_dims(model)
    for key, value in _metadata(perception, metadata or {}, maps).items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    model.producer_name = "polenet"
    model.producer_version = __version__
    onnx.checker.check_model(model, full_check=True)
    with atomic_path(out_path) as tmp:
        onnx.save_model(model, os.fspath(tmp))
    log.info("wrote %s (format %s, %d nodes, %d bytes)", out_path, MAPS[maps], len(model.graph.node),
             out_path.stat().st_size)
    return out_path
