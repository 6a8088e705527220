"""Parity of an exported file with the torch model it came from (onnxruntime vs eager torch)."""
from __future__ import annotations

import os

import numpy as np
import torch

from polenet.export.onnx_export import MAPS, InferenceGraph

__all__ = ["make_session", "parity_report"]


def make_session(path: str | os.PathLike, threads: int = 2):
    """onnxruntime session as the robot runs it: ORT_ENABLE_EXTENDED, no spinning, ``threads`` threads."""
    import onnxruntime as ort

    from polenet.runtime.model import session_options

    return ort.InferenceSession(os.fspath(path), session_options(threads), providers=["CPUExecutionProvider"])


def parity_report(perception, path: str | os.PathLike, images: list[np.ndarray] | None = None,
                  white_level: float = 255.0, features: np.ndarray | None = None) -> dict:
    """Run both on the same inputs; count differing mask pixels and the largest score difference.

    Compares the maps the file has (format 2: ``segment_mask``; format 1: all five) with torch's graph
    of the same layout.

    Args:
        perception: the torch model.
        path: its exported ONNX file.
        images: BGR ``(H, W, 3)`` arrays of one size (default: a synthetic 120x160 scene).
        white_level: full scale of ``images``.
        features: ``(N, F)`` features (default: 32 random rows).
    """
    if images is None:
        rng = np.random.default_rng(0)
        img = np.full((120, 160, 3), (40, 110, 90), np.uint8)
        img[:, 70:90] = (150, 128, 115)
        images = [np.clip(img + rng.normal(0, 3, img.shape), 0, 255).astype(np.uint8)]
    if features is None:
        features = np.random.default_rng(1).normal(size=(32, perception.classifier.n_features)).astype(np.float32)
    batch = np.stack([im.astype(np.float32) for im in images])
    wl = np.array([white_level], np.float32)
    sess = make_session(path)
    fmt = sess.get_modelmeta().custom_metadata_map.get("polenet_format", "1")
    layout = {f: m for m, f in MAPS.items()}.get(fmt)
    if layout is None:
        raise ValueError(f"{path}: graph format {fmt!r} is not one polenet export writes ({', '.join(MAPS.values())})")
    graph = InferenceGraph(perception, layout).eval()
    # the network's outputs (a ranker branch's, polenet.train.fit_ranker, are not the torch model's)
    names = [o.name for o in sess.get_outputs() if o.name not in ("ranker_scores", "ranker_boxes")]
    out = sess.run(names, {"image": batch, "white_level": wl, "features": features.astype(np.float32)})
    with torch.no_grad():
        ref = graph(torch.from_numpy(batch), torch.from_numpy(wl), torch.from_numpy(features))
    report = {name: int((a != b.numpy()).sum()) for name, a, b in zip(graph.map_names, out, ref)}
    report["pixels"] = int(batch.shape[0] * batch.shape[1] * batch.shape[2])
    report["scores_max_abs_diff"] = float(np.abs(out[-1] - ref[-1].numpy()).max()) if len(features) else 0.0
    if getattr(perception, "pixel_score", False):  # the float pole_prob output, just before scores
        report["pole_prob_max_abs_diff"] = float(np.abs(out[-2] - ref[-2].numpy()).max())
    return report
