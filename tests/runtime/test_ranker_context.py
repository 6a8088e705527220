"""A context ranker: the network's feature map (``pixel_context``) averaged over each proposal's box and ring."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from polenet import Detector
from polenet.errors import InputError
from polenet.runtime.model import OnnxModel
from polenet.runtime.ranker import (CONTEXT_OUTPUT, CONTEXT_RING, Ranker, context_features, feature_names,
                                    make_proposals)

FIXTURE = Path(__file__).parents[1] / "data" / "fixtures" / "yolo"


def _brute(fmap, box, size):
    """One box's box and ring means, cell by cell: a cell belongs to a box whose pixel extent overlaps it."""
    c, h, w = fmap.shape
    sx, sy = w / size[0], h / size[1]

    def cells(x0, y0, x1, y1):
        m = np.zeros((h, w), bool)
        a0, b0 = min(max(int(np.floor(x0 * sx)), 0), w - 1), min(max(int(np.floor(y0 * sy)), 0), h - 1)
        a1, b1 = max(min(int(np.ceil(x1 * sx)), w), a0 + 1), max(min(int(np.ceil(y1 * sy)), h), b0 + 1)
        m[b0:b1, a0:a1] = True
        return m

    x0, y0, x1, y1 = box
    gw, gh = (x1 - x0) * CONTEXT_RING, (y1 - y0) * CONTEXT_RING
    inner, outer = cells(x0, y0, x1, y1), cells(x0 - gw, y0 - gh, x1 + gw, y1 + gh)
    ring = outer & ~inner
    box_mean = fmap[:, inner].mean(1)
    return np.concatenate([box_mean, fmap[:, ring].mean(1) if ring.any() else box_mean])


def test_context_features_are_the_box_and_ring_means_of_the_map():
    rng = np.random.default_rng(0)
    fmap = rng.normal(size=(3, 30, 40)).astype(np.float32)
    size = (160, 120)  # a quarter-size map
    boxes = np.array([[10, 20, 30, 90], [0, 0, 160, 120], [150, 5, 152, 7], [40.5, 33.2, 77.9, 61.0]])
    got = context_features(fmap, boxes, size)
    assert got.shape == (4, 6) and got.dtype == np.float32
    for g, b in zip(got, boxes):
        np.testing.assert_allclose(g, _brute(fmap, b, size), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(got[1, :3], got[1, 3:])  # the whole image: no ring, the box's own mean
    assert context_features(fmap, np.zeros((0, 4)), size).shape == (0, 6)
    with pytest.raises(ValueError, match="C, h, w"):
        context_features(fmap[0], boxes, size)


def test_a_context_ranker_round_trips_and_needs_its_map():
    r = Ranker((0.6,), (0.5,), 0.5, 0.4, feature_names(4), context=4)
    assert Ranker.from_metadata(r.to_json()) == r
    assert "context" not in json.loads(Ranker((0.6,), (0.5,), 0.5, 0.4, feature_names()).to_json())
    assert feature_names(4)[:len(feature_names())] == feature_names()  # the map's features come last
    assert feature_names(4)[-1] == "context_ring_3"
    with pytest.raises(ValueError, match="features"):
        Ranker((0.6,), (0.5,), 0.5, 0.4, feature_names(), context=4)
    labels = np.zeros((40, 60), np.int32)
    labels[5:35, 20:26] = 1
    stats = np.array([[20, 5, 6, 30, 180]])
    prob = (labels > 0).astype(np.float32) * 0.9
    args = (labels, stats, np.array([0.7]), (labels > 0).astype(np.uint8) * 255, prob, r,
            lambda f: np.full(len(f), 0.5), 16, 10)
    with pytest.raises(ValueError, match="pass it"):
        make_proposals(*args)
    with pytest.raises(ValueError, match="4 context channels"):
        make_proposals(*args, context=np.zeros((3, 10, 15), np.float32))
    fmap = np.random.default_rng(1).normal(size=(4, 10, 15)).astype(np.float32)
    p = make_proposals(*args, context=fmap)
    assert p.features.shape[1] == len(feature_names(4))
    np.testing.assert_allclose(p.features[:, len(feature_names()):], context_features(fmap, p.boxes, (60, 40)))


def test_expose_context_adds_the_heads_input_and_changes_nothing_else(tmp_path, capsys):
    pytest.importorskip("onnx")
    from polenet.export.context import main

    out = tmp_path / "ctx.onnx"
    src = OnnxModel.load("photos")
    assert main([str(src.path), str(out)]) == 0
    ctx = OnnxModel.load(str(out))
    assert CONTEXT_OUTPUT in ctx.output_names() and CONTEXT_OUTPUT not in src.output_names()
    img = np.random.default_rng(0).uniform(0, 255, (1, 96, 128, 3)).astype(np.float32)
    feeds = {"image": img, "white_level": np.array([255.0], np.float32), "features": np.zeros((0, 11), np.float32)}
    a = src.session.run(["segment_mask", "pole_prob"], feeds)
    b = ctx.session.run(["segment_mask", "pole_prob", CONTEXT_OUTPUT], feeds)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert b[2].shape == (1, 48, 24, 32)  # the decoder's map at a quarter of the size
    capsys.readouterr()
    for bad, says in ((OnnxModel.load("hand-tuned").path, "not a PixelNet model"), (out, "already has"),
                      (tmp_path / "none.onnx", "none.onnx")):
        assert main([str(bad), str(tmp_path / "x.onnx")]) == 2
        line = capsys.readouterr().out.strip()
        assert says in line and "\n" not in line
    assert not (tmp_path / "x.onnx").exists()


def test_a_context_ranker_detects_and_joins_a_plain_one(tmp_path, capsys):
    """A context ranker grafted onto the shipped photos network with its feature map exposed: the detector
    feeds it the map's box and ring means (real onnxruntime, the demo photo), ``fit_ranker --join`` joins it
    with a plain member (collected on the real YOLO fixture; each member reads its own columns), and a file
    without the map is one clear error for ``--context`` and for the detector."""
    torch = pytest.importorskip("torch")
    import onnx

    from polenet.export.context import expose_context
    from polenet.runtime.demo import write_demo_pair
    from polenet.runtime.ranker import ranker_scores
    from polenet.train.fit_ranker import add_branch, main, patch_branch_proto, patch_ranker, patch_rankers_of

    data = tmp_path / "yolo"
    shutil.copytree(FIXTURE, data)
    shutil.copy(data / "images" / "street_02.png", data / "images" / "b.png")  # a photo the split holds out
    shutil.copy(data / "labels" / "street_02.txt", data / "labels" / "b.txt")
    photos = OnnxModel.load("photos")
    ctx_src = tmp_path / "photos-ctx.onnx"
    assert expose_context(photos.path, ctx_src) == 48
    ctx_model = OnnxModel.load(str(ctx_src))
    r0, r48 = len(feature_names()), len(feature_names(48))
    rng = np.random.default_rng(5)
    torch.manual_seed(0)
    nets, files = [], []
    for k, r in enumerate((r0, r48)):
        nets.append(patch_ranker(r, rng.normal(size=r), rng.uniform(0.5, 2, r), regress=True).eval())
        files.append(tmp_path / f"member{k}.onnx")
        ctx = 48 if k else 0
        ranker = Ranker((0.6, 0.9), (0.5,), 0.5, 0.4, feature_names(ctx), 16, regress=True, context=ctx)
        add_branch(Path(ctx_src if k else photos.path), files[-1], None, None, ranker,
                   {"source_sha256": (ctx_model if k else photos).sha256, "seed": k},
                   sub=patch_branch_proto(nets[-1], r, 16))
    det = Detector.load(str(files[1]))
    assert det.ranker.context == 48
    from polenet.imageio import read_image

    res = det.detect(read_image(write_demo_pair(tmp_path / "demo") / "left.png"))
    assert isinstance(res.poles, list)

    joined = tmp_path / "joined.onnx"
    assert main([str(ctx_src), "--data", str(data), "--join", str(files[0]), "--join", str(files[1]),
                 "--out", str(joined)]) == 0
    jm = OnnxModel.load(str(joined))
    assert Ranker.from_metadata(jm.metadata["ranker"]).context == 48
    assert [len(n.mean) for n in patch_rankers_of(joined)[0]] == [r0, r48]
    x = rng.normal(size=(5, r48)).astype(np.float32)
    p = rng.integers(0, 256, (5, 5, 16, 16)).astype(np.uint8)
    s, _ = ranker_scores(jm, x, p, boxes=True)
    with torch.no_grad():
        want = (nets[0](torch.from_numpy(x[:, :r0]), torch.from_numpy(p))[0]
                + nets[1](torch.from_numpy(x), torch.from_numpy(p))[0]) / 2
    np.testing.assert_allclose(s, want.numpy(), atol=1e-5)

    capsys.readouterr()
    for argv in (["photos", "--data", str(data), "--patches", "16", "--context", "--out", str(tmp_path / "no.onnx")],
                 ["photos", "--data", str(data), "--join", str(files[0]), "--join", str(files[1]),
                  "--out", str(tmp_path / "no.onnx")]):
        assert main(argv) == 2
        line = capsys.readouterr().out.strip()
        assert "pixel_context" in line and "\n" not in line and not (tmp_path / "no.onnx").exists()
    m = onnx.load(str(files[1]))  # a context file whose map output is gone
    keep = [o for o in m.graph.output if o.name != CONTEXT_OUTPUT]
    del m.graph.output[:]
    m.graph.output.extend(keep)
    onnx.save(m, tmp_path / "lost.onnx")
    with pytest.raises(InputError, match=CONTEXT_OUTPUT):
        Detector.load(str(tmp_path / "lost.onnx"))
