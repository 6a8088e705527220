"""``polenet.export.prune``: a format-1 file cut down to format 2 in onnxruntime, and the runtime on both formats."""
from __future__ import annotations

import cv2
import numpy as np
import onnx
import pytest

from perception_images import pole_scene, real_photos
from polenet.cli.main import main
from polenet.errors import InputError
from polenet.export.prune import line_stage_nodes, prune_maps
from polenet.runtime.detector import Detector
from polenet.runtime.features import MAP_OUTPUTS, run_perception
from polenet.runtime.model import OnnxModel


@pytest.fixture(scope="module")
def pruned(onnx_file_all, tmp_path_factory):
    out = tmp_path_factory.mktemp("pruned") / "pruned.onnx"
    return out, prune_maps(onnx_file_all, out)


def _feed(images, n_features=10, seed=0):
    return {"image": np.stack(images).astype(np.float32), "white_level": np.array([255.0], np.float32),
            "features": np.random.default_rng(seed).normal(size=(30, n_features)).astype(np.float32)}


def test_pruned_outputs_equal_the_format_1_file(onnx_file_all, pruned):
    """segment_mask and scores bit for bit, on real photos and the synthetic pole scene (odd size, batch 2)."""
    path, report = pruned
    f1, f2 = OnnxModel.load(onnx_file_all), OnnxModel.load(path)
    assert (f1.format, f2.format) == ("1", "2")
    assert f2.output_names() == ["segment_mask", "scores"] == report["outputs"]
    images = [*real_photos((385, 247)), cv2.resize(pole_scene(), (385, 247))]
    for a, b in zip(images, images[1:]):
        feed = _feed([a, b])
        m1, s1 = f1.session.run(["segment_mask", "scores"], feed)
        m2, s2 = f2.session.run(["segment_mask", "scores"], feed)
        assert m1.any() and np.array_equal(m1, m2) and np.array_equal(s1, s2)


def test_pruned_graph_lacks_the_line_stage_and_keeps_the_metadata(onnx_file_all, pruned):
    path, report = pruned
    src, dst = onnx.load(str(onnx_file_all)), onnx.load(str(path))
    onnx.checker.check_model(dst, full_check=True)
    names1, names2 = {n.name for n in src.graph.node}, {n.name for n in dst.graph.node}
    lines = line_stage_nodes(src)
    assert report["nodes_before"] == len(names1) and report["nodes_after"] == len(names2)
    assert report["line_stage_nodes"] == len(lines) >= 10
    assert names2 < names1 and not names2 & lines  # the file's own nodes, none of the line stage
    assert len(names2) <= len(names1) - len(lines)
    meta1 = {p.key: p.value for p in src.metadata_props}
    meta2 = {p.key: p.value for p in dst.metadata_props}
    assert meta2.pop("polenet_format") == "2" and meta1.pop("polenet_format") == "1"
    assert meta2.pop("pruned_from").startswith("sha256:")
    assert meta2 == meta1
    assert dst.producer_name == "polenet" and dst.producer_version == src.producer_version
    dims = [d.dim_param for d in dst.graph.input[0].type.tensor_type.shape.dim[:3]]
    assert dims == ["batch", "height", "width"]
    assert sorted(p.name for p in path.parent.iterdir()) == ["pruned.onnx"]  # written atomically, no temporary left


def test_runtime_reads_both_formats(onnx_file_all, pruned, trained_net):
    """Same segments and scores from either file; format 2 names itself when asked for a map it lacks."""
    path, _ = pruned
    f1, f2 = OnnxModel.load(onnx_file_all), OnnxModel.load(path)
    assert f1.map_names() == list(MAP_OUTPUTS) and f2.map_names() == ["segment_mask"]
    img = cv2.resize(pole_scene(), (385, 247))
    r1 = run_perception(f1, [img], 255.0, trained_net.top_k, trained_net.min_area)[0]
    r2 = run_perception(f2, [img], 255.0, trained_net.top_k, trained_net.min_area)[0]
    assert set(MAP_OUTPUTS) <= set(r1) and not (set(MAP_OUTPUTS) - {"segment_mask"}) & set(r2)
    assert len(r2["scores"]) > 0
    for key in ("segment_mask", "labels", "stats", "features", "scores"):
        assert np.array_equal(r1[key], r2[key]), key
    with pytest.raises(InputError) as err:
        run_perception(f2, [img], 255.0, maps=("segment_mask", "colour_mask", "edges"))
    msg = str(err.value)
    assert str(path) in msg and "colour_mask, edges" in msg and "--maps all" in msg and "\n" not in msg
    with pytest.raises(ValueError, match="unknown map outputs"):
        run_perception(f2, [img], 255.0, maps=("nonsense",))
    # the detector end to end: the same candidates from both files
    c1 = Detector(f1).detect(img, keep_all=True).candidates
    c2 = Detector(f2).detect(img, keep_all=True).candidates
    assert c1 and [(c.score, c.bbox) for c in c1] == [(c.score, c.bbox) for c in c2]


def test_prune_refuses_what_it_cannot_convert(pruned, tmp_path):
    path, _ = pruned
    with pytest.raises(InputError, match="only format-1 files"):
        prune_maps(path, tmp_path / "again.onnx")
    with pytest.raises(InputError, match="does not exist"):
        prune_maps(tmp_path / "missing.onnx", tmp_path / "m.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"\x08\x01garbage" * 10)
    with pytest.raises(InputError, match="junk.onnx"):
        prune_maps(tmp_path / "junk.onnx", tmp_path / "m.onnx")
    foreign = onnx.load(str(path))
    foreign.producer_name = "pytorch"
    onnx.save(foreign, str(tmp_path / "foreign.onnx"))
    with pytest.raises(InputError, match="not exported by polenet"):
        prune_maps(tmp_path / "foreign.onnx", tmp_path / "m.onnx")
    assert not (tmp_path / "m.onnx").exists() and not (tmp_path / "again.onnx").exists()


def test_cli_prune_maps(onnx_file_all, tmp_path, capsys):
    out = tmp_path / "cli.onnx"
    assert main(["export", "--prune-maps", str(onnx_file_all), "--out", str(out)]) == 0
    assert "of the line stage" in capsys.readouterr().out
    assert OnnxModel.load(out).format == "2"
    assert main(["export", "--prune-maps", str(out), "--out", str(tmp_path / "x.onnx")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cli.onnx" in err[0] and "format" in err[0]
    assert main(["export", "hand-tuned", "--prune-maps", str(onnx_file_all), "--out", str(tmp_path / "y.onnx")]) == 2
    assert "drop SOURCE" in capsys.readouterr().err
    assert main(["export", "--out", str(tmp_path / "z.onnx")]) == 2
    assert "--prune-maps" in capsys.readouterr().err


def test_module_runs_without_torch(onnx_file_all, tmp_path):
    """``python -m polenet.export.prune`` needs onnx, not torch: no checkpoint, no training stack."""
    import subprocess
    import sys

    code = f"""
import runpy, sys
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in ('torch', 'kornia', 'lightning'):
            raise ImportError('blocked ' + name)
sys.meta_path.insert(0, Block())
sys.argv = ['prune', {str(onnx_file_all)!r}, '--out', {str(tmp_path / 'nt.onnx')!r}]
runpy.run_module('polenet.export.prune', run_name='__main__')
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert OnnxModel.load(tmp_path / "nt.onnx").format == "2"
