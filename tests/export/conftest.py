"""One trained network and its two exports (graph formats 2 and 1), shared by the export tests.

Session scope: exporting the format-1 graph (the line stage included) takes the ONNX exporter about
a minute on the loaded 2-core machine, so each file is written once.
"""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

from perception_images import pole_scene, real_photos, to_tensor
from polenet.perception.model import PolePerception


@pytest.fixture(scope="session")
def trained_net() -> PolePerception:
    """A network with non-trivial MLP weights and a normaliser fitted on real features."""
    torch.manual_seed(0)
    net = PolePerception.hand_tuned(colour={"hue_low": 2.6, "hue_high": 4.6, "sat_low": 0.05},
                                    segments={"min_area": 10})
    feats = []
    for bgr in [pole_scene(), *real_photos((192, 144))]:
        hard = net.pixel_forward(to_tensor(bgr), hard=True)["segment_mask"]
        labels, k = net.label_segments(hard)
        f, v = net.segment_features(hard, labels, k)
        feats.append(f[v])
    net.classifier.fit_normaliser(torch.cat(feats))
    with torch.no_grad():
        for p in net.classifier.parameters():
            p.normal_(0, 0.8)
    return net.eval()


@pytest.fixture(scope="session")
def onnx_file(trained_net, tmp_path_factory) -> Path:
    """The default export: graph format 2 (segment_mask and scores only)."""
    from polenet.export import export_model

    out = tmp_path_factory.mktemp("onnx") / "model.onnx"
    export_model(trained_net, out, {"data_hash": "sha256:test", "training_config": {"lr": 0.01}})
    return out


@pytest.fixture(scope="session")
def onnx_file_all(trained_net, tmp_path_factory) -> Path:
    """``maps="all"``: graph format 1, the five maps."""
    from polenet.export import export_model

    out = tmp_path_factory.mktemp("onnx_all") / "model-all.onnx"
    export_model(trained_net, out, {"data_hash": "sha256:test", "training_config": {"lr": 0.01}}, maps="all")
    return out
