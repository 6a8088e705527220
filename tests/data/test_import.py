"""Dataset import: COCO (polygons, RLE, pairs), YOLO, LabelMe fixtures; split by source; bad labels."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from polenet.data.coco import rle_decode, rle_encode
from polenet.data.dataset import detect_layout, load_dataset, polygons_to_mask, source_id, split_by_source
from polenet.errors import InputError

FIX = Path(__file__).parent / "fixtures"
REAL = Path("/work/shared/data/poles-real")


def copy_fixture(name: str, tmp_path: Path) -> Path:
    dst = tmp_path / name
    shutil.copytree(FIX / name, dst)
    return dst


# ------------------------------------------------------------------------------------------------ COCO
def test_coco_fixture_polygons_rle_and_pairs():
    ds = load_dataset(FIX / "coco")
    assert ds.layout == "coco"
    assert ds.categories == ("pole", "crossarm", "hole", "nut", "distractor")
    single, pair = ds[0], ds[1]
    assert not single.is_pair and single.path.name == "one.png"
    pole = single.instances[0]
    assert pole.category == "pole" and pole.bbox == (10.0, 2.0, 14.0, 28.0)
    m = pole.mask()
    assert m.shape == (30, 40) and m.sum() == 4 * 26  # the rectangle [10, 14) x [2, 28)
    assert m[2:28, 10:14].all()
    # the pair: left RLE (uncompressed counts) + box-only distractor; right polygon; same instance id
    assert pair.is_pair and pair.pair == "scene_0001" and pair.right_path.name == "right.png"
    left_pole = pair.instances[0]
    assert left_pole.instance == 7 and pair.right_instances[0].instance == 7
    lm = left_pole.mask()
    assert lm.sum() == 84 and lm[2:30, 2:5].all()
    dist = pair.instances[1]
    assert dist.box_only and dist.mask().sum() == 100
    assert pair.category_mask("pole", side="right").sum() == 90


def test_rle_matches_pycocotools():
    mask_util = pytest.importorskip("pycocotools.mask")
    rng = np.random.default_rng(0)
    for k in range(30):
        m = rng.random((23, 31)) < rng.uniform(0.05, 0.95)
        if k == 0:
            m[:] = False
        if k == 1:
            m[:] = True
        ours = rle_encode(m)
        theirs = mask_util.encode(np.asfortranarray(m.astype(np.uint8)))
        assert ours["counts"] == theirs["counts"].decode("ascii")
        np.testing.assert_array_equal(rle_decode(ours), m)
        np.testing.assert_array_equal(rle_decode(theirs), m)


def test_polygon_raster_close_to_pycocotools():
    mask_util = pytest.importorskip("pycocotools.mask")
    rng = np.random.default_rng(3)
    for _ in range(20):
        n = int(rng.integers(3, 10))
        ang = np.linspace(0, 2 * np.pi, n, endpoint=False) + rng.uniform(-0.2, 0.2, n)
        r = rng.uniform(8, 20, n)
        pts = np.stack([27 + r * np.cos(ang), 22 + r * np.sin(ang)], 1)
        ours = polygons_to_mask([pts], (55, 45))
        theirs = mask_util.decode(mask_util.frPyObjects([pts.ravel().tolist()], 45, 55)).any(-1)
        # the two raster rules differ on boundary pixels only
        assert abs(int(ours.sum()) - int(theirs.sum())) <= 0.05 * theirs.sum() + 3
        assert (ours & theirs).sum() >= 0.9 * theirs.sum()


# ------------------------------------------------------------------------------------------------ YOLO
def test_yolo_fixture_boxes_polygons_names():
    ds = load_dataset(FIX / "yolo")
    assert ds.layout == "yolo"
    assert ds.categories == ("pole", "electric wire", "tree")
    by_name = {it.path.name: it for it in ds}
    assert len(by_name) == 4 and by_name["empty.png"].instances == ()
    a = by_name["street_01_jpg.rf.1a2b3c.png"]
    box, wire = a.instances
    assert box.category == "pole" and box.box_only
    assert box.bbox == pytest.approx((28.0, 6.0, 36.0, 42.0))  # 0.5 +- 0.0625 of 64, 0.5 +- 0.375 of 48
    assert box.mask().sum() == 8 * 36
    assert wire.category == "electric wire" and not wire.box_only and wire.polygons[0].shape == (4, 2)
    b = by_name["street_01_jpg.rf.4d5e6f.png"]
    assert b.instances[0].mask().sum() == pytest.approx(0.1 * 64 * 0.8 * 48, abs=30)


def test_split_by_source_keeps_roboflow_copies_together():
    ds = load_dataset(FIX / "yolo")
    assert source_id("street_01_jpg.rf.1a2b3c.png") == "street_01_jpg"
    assert source_id("scene_0001/left.png") == "scene_0001/left"
    for seed in range(6):
        train, val = split_by_source(ds, 0.3, seed)
        assert len(train) + len(val) == len(ds) and len(val) >= 1 and len(train) >= 1
        assert not set(train.sources) & set(val.sources)
        copies = [it for it in list(train) + list(val) if it.source == "street_01_jpg"]
        assert len(copies) == 2
        assert sum(c in list(val) for c in copies) in (0, 2)
    t1, v1 = split_by_source(ds, 0.3, 1)
    t2, v2 = split_by_source(ds, 0.3, 1)
    assert [i.path for i in v1] == [i.path for i in v2]


def test_folds_partition_by_source_and_bad_specs_are_refused():
    from polenet.data.dataset import fold_of, parse_fold, without_fold

    ds = load_dataset(FIX / "yolo")
    assert parse_fold("1/3") == (1, 3) and parse_fold(" 0 / 2 ") == (0, 2)
    for bad in ("2/2", "0/1", "1", "-1/2", "a/b", ""):
        with pytest.raises(ValueError, match="k/K"):
            parse_fold(bad)
    for n in (2, 3):
        kept = [without_fold(ds, f"{k}/{n}") for k in range(n)]
        # each image is left out of exactly one fold's dataset, and a source's copies go together
        for it in ds:
            assert sum(it.path not in [x.path for x in d] for d in kept) == 1
            assert fold_of(it.source, n) == next(k for k, d in enumerate(kept) if it.path not in [x.path for x in d])
    # the rule is the name's MD5, the same on every machine (a fold's network and its proposals agree)
    assert [fold_of(s, 2) for s in ("street_01_jpg", "street_02", "empty")] == [1, 0, 1]


@pytest.mark.skipif(not (REAL / "train").is_dir(), reason="needs /work/shared/data/poles-real")
def test_poles_real_split_has_no_shared_source():
    ds = load_dataset(REAL / "train")
    assert len(ds) == 800
    assert sum(1 for it in ds if any(i.category == "pole" for i in it.instances)) == 700
    train, val = split_by_source(ds, 0.2, 0)
    assert not set(train.sources) & set(val.sources)
    assert 0.18 * len(ds) <= len(val) <= 0.25 * len(ds)


# ---------------------------------------------------------------------------------------------- LabelMe
def test_labelme_fixture():
    ds = load_dataset(FIX / "labelme")
    assert ds.layout == "labelme" and len(ds) == 1
    it = ds[0]
    cats = [i.category for i in it.instances]
    assert cats == ["pole", "crossarm", "wall"]  # the two 'wall' shapes of group 1 are one instance
    pole, arm, wall = it.instances
    assert arm.bbox == (10.5, 8.5, 70.5, 14.5)
    assert arm.mask().sum() == 60 * 6  # corners at pixel centres 10 and 70, 8 and 14: half-open, 60 x 6
    assert len(wall.polygons) == 2
    assert pole.mask()[30, 35] and not pole.mask()[30, 20]


# ----------------------------------------------------------------------------------------- bad labels
def _edit_json(path: Path, fn) -> None:
    doc = json.loads(path.read_text())
    fn(doc)
    path.write_text(json.dumps(doc))


@pytest.mark.parametrize("edit, words", [
    (lambda d: d["annotations"][0].update(segmentation=[[10, 2, 60, 2, 60, 28, 10, 28]]), ["annotations[0]", "leaves"]),
    (lambda d: d["annotations"][0].update(category_id=99), ["annotations[0]", "unknown category_id 99"]),
    (lambda d: d["images"][0].update(file_name="photos/missing.png"), ["images[0]", "does not exist"]),
    (lambda d: d["images"][0].update(file_name="photos/../../outside.png"), ["images[0]", "climbs out"]),
    (lambda d: d["images"][0].update(file_name="/etc/passwd"), ["images[0]", "absolute"]),
    (lambda d: d["annotations"][0].update(image_id=42), ["annotations[0]", "image_id 42"]),
    (lambda d: d["annotations"][1]["segmentation"].update(counts=[62, 28]), ["annotations[1]", "RLE covers"]),
    (lambda d: d["images"][0].update(width=41), ["images[0]", "declares 41x30"]),
])
def test_coco_bad_labels(tmp_path, edit, words):
    root = copy_fixture("coco", tmp_path)
    _edit_json(root / "annotations.json", edit)
    with pytest.raises(InputError) as err:
        load_dataset(root)
    assert err.value.path == str(root / "annotations.json")
    for w in words:
        assert w in str(err.value)


def test_coco_malformed_json(tmp_path):
    root = copy_fixture("coco", tmp_path)
    (root / "annotations.json").write_text('{"images": [}')
    with pytest.raises(InputError, match=r"malformed JSON \(line 1"):
        load_dataset(root)


@pytest.mark.parametrize("line, words", [
    ("0 0.5 0.5 0.125 1.5", ["line 1", "leaves the image"]),
    ("0 0.1 0.1 1.2 0.1 0.5 0.9", ["line 1", "polygon leaves"]),
    ("7 0.5 0.5 0.1 0.1", ["line 1", "unknown class 7"]),
    ("0 0.5 0.5 0.1", ["line 1", "3 coordinates"]),
    ("pole 0.5 0.5 0.1 0.1", ["line 1", "not numbers"]),
])
def test_yolo_bad_labels(tmp_path, line, words):
    root = copy_fixture("yolo", tmp_path)
    lab = root / "labels" / "street_02.txt"
    lab.write_text(line + "\n")
    with pytest.raises(InputError) as err:
        load_dataset(root)
    assert err.value.path == str(lab)
    for w in words:
        assert w in str(err.value)


def test_yolo_label_without_image(tmp_path):
    root = copy_fixture("yolo", tmp_path)
    (root / "labels" / "ghost.txt").write_text("0 0.5 0.5 0.1 0.1\n")
    with pytest.raises(InputError, match="has no image"):
        load_dataset(root)


@pytest.mark.parametrize("edit, words", [
    (lambda d: d["shapes"][0].update(points=[[30, 5], [90, 5], [41, 55]]), ["shapes[0]", "leaves"]),
    (lambda d: d["shapes"][0].update(label="lamp"), ["shapes[0]", "unknown label 'lamp'"]),
    (lambda d: d.update(imagePath="gone.png"), ["imagePath", "does not exist"]),
    (lambda d: d.update(imagePath="../pole_a.png"), ["imagePath", "climbs out"]),
    (lambda d: d["shapes"][1].update(shape_type="circle"), ["shapes[1]", "circle"]),
])
def test_labelme_bad_labels(tmp_path, edit, words):
    root = copy_fixture("labelme", tmp_path)
    _edit_json(root / "pole_a.json", edit)
    with pytest.raises(InputError) as err:
        load_dataset(root)
    assert err.value.path == str(root / "pole_a.json")
    for w in words:
        assert w in str(err.value)


def test_layout_detection_errors(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        detect_layout(tmp_path / "nope")
    with pytest.raises(InputError, match="not a dataset"):
        detect_layout(tmp_path)
    for split in ("train", "valid"):
        (tmp_path / split / "images").mkdir(parents=True)
        (tmp_path / split / "labels").mkdir()
    with pytest.raises(InputError, match="several YOLO splits"):
        detect_layout(tmp_path)


def test_split_single_source_keeps_it_for_training():
    ds = load_dataset(FIX / "labelme")
    train, val = split_by_source(ds, 0.5, 0)
    assert len(train) == 1 and len(val) == 0
    with pytest.raises(ValueError, match="val_fraction"):
        split_by_source(ds, 1.0, 0)
