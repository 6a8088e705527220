"""polenet.export: ONNX export of the trained perception (installed as polenet.export).

The names below import lazily, so that :mod:`polenet.export.prune` (format-1 -> format-2 graph surgery)
runs with ``onnx`` alone, without torch.
"""
from __future__ import annotations

__all__ = ["INPUT_ENCODING", "MAPS", "PIXEL_OUTPUTS", "InferenceGraph", "export_model", "graph_outputs", "prune_maps"]


def __getattr__(name: str):
    if name == "prune_maps":
        from polenet.export.prune import prune_maps

        return prune_maps
    if name in __all__:
        from polenet.export import onnx_export

        return getattr(onnx_export, name)
    raise AttributeError(f"module 'polenet.export' has no attribute {name!r}")
