"""COCO instance segmentation: read it into a :class:`LabelledDataset`, write it, and COCO RLE in NumPy.

The RLE functions are byte-compatible with ``pycocotools.mask`` (column-major runs starting with
zeros; the compressed ``counts`` string of ``rleToString``) so that writing and reading need no
pycocotools; the tests check both directions against pycocotools.

polenet's COCO extensions (INTERFACE.md): each image entry may carry ``"pair"`` (the pair folder's name)
and ``"side"`` (``"left"`` / ``"right"``); each annotation may carry ``"instance"``, an id linking the same
object in the left and right image.
"""
from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

import numpy as np

from polenet.data.dataset import (
    Instance, LabelledDataset, LabelledImage, check_polygon, image_size, polygon_bbox, safe_join, source_id, read_json,
)
from polenet.errors import InputError

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------------------------- RLE
def rle_encode(mask: np.ndarray) -> dict:
    """COCO compressed RLE of a binary mask.

    Args:
        mask: ``(H, W)`` bool or 0/1 integer array.

    Returns:
        ``{"size": [H, W], "counts": str}``, as ``pycocotools.mask.encode`` gives (counts decoded to str).
    """
    m = np.asarray(mask).astype(bool)
    if m.ndim != 2:
        raise ValueError(f"mask must be 2-D, got shape {m.shape}")
    h, w = m.shape
    flat = m.reshape(-1, order="F").astype(np.int8)
    change = np.flatnonzero(np.diff(flat)) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    runs = np.diff(bounds).tolist()
    if flat.size and flat[0] == 1:
        runs = [0] + runs
    if not flat.size:
        runs = [0]
    return {"size": [int(h), int(w)], "counts": _counts_to_string(runs)}


def rle_decode(rle: dict) -> np.ndarray:
    """Decode a COCO RLE (compressed string or uncompressed list ``counts``) to ``(H, W)`` bool."""
    h, w = (int(v) for v in rle["size"])
    counts = rle["counts"]
    if isinstance(counts, (bytes, str)):
        runs = _string_to_counts(counts.decode("ascii") if isinstance(counts, bytes) else counts)
    else:
        runs = [int(c) for c in counts]
    total = int(np.sum(runs)) if runs else 0
    if total != h * w or any(r < 0 for r in runs):
        raise ValueError(f"RLE runs sum to {total}, expected {h}x{w} = {h * w}")
    values = np.zeros(len(runs), dtype=bool)
    values[1::2] = True
    flat = np.repeat(values, runs)
    return flat.reshape((h, w), order="F")


def rle_area(rle: dict) -> int:
    counts = rle["counts"]
    runs = _string_to_counts(counts) if isinstance(counts, str) else list(counts)
    return int(sum(runs[1::2]))


def _counts_to_string(runs: list[int]) -> str:
    out = []
    for i, x in enumerate(runs):
        x = int(x)
        if i > 2:
            x -= int(runs[i - 2])
        more = True
        while more:
            c = x & 0x1F
            x >>= 5
            more = (x != -1) if (c & 0x10) else (x != 0)
            if more:
                c |= 0x20
            out.append(chr(c + 48))
    return "".join(out)


def _string_to_counts(s: str) -> list[int]:
    """Decode the compressed ``counts`` string (pycocotools ``rleFrString``), vectorised."""
    if not s:
        return []
    try:
        raw = np.frombuffer(s.encode("ascii"), dtype=np.uint8)
    except UnicodeEncodeError:
        raise ValueError("COCO RLE string is not ASCII") from None
    c = raw.astype(np.int64) - 48
    if c.min() < 0 or c.max() > 63:
        bad = s[int(np.flatnonzero((c < 0) | (c > 63))[0])]
        raise ValueError(f"character {bad!r} is not valid in a COCO RLE string")
    ends = (c & 0x20) == 0
    if not ends[-1]:
        raise ValueError("truncated RLE string")
    starts = np.flatnonzero(np.concatenate([[True], ends[:-1]]))
    group = np.cumsum(np.concatenate([[0], ends[:-1].astype(np.int64)]))
    k = np.arange(len(c)) - starts[group]
    if k.max() > 12:
        raise ValueError("RLE value too long")
    x = np.add.reduceat((c & 0x1F) << (5 * k), starts)
    last = np.flatnonzero(ends)
    glen = k[last] + 1
    neg = (c[last] & 0x10) != 0
    x = np.where(neg, x - (np.int64(1) << (5 * glen)), x)
    # counts[i] = x[i] + counts[i - 2] for i > 2: running sums along the odd and even chains
    out = x.copy()
    if len(out) > 3:
        out[3::2] = out[1] + np.cumsum(x[3::2])
    if len(out) > 4:
        out[4::2] = out[2] + np.cumsum(x[4::2])
    return out.tolist()


def mask_bbox(mask: np.ndarray) -> tuple[float, float, float, float] | None:
    """``(x0, y0, x1, y1)`` inclusive-exclusive box of a mask's pixels, or ``None`` when empty."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    return float(cols[0]), float(rows[0]), float(cols[-1] + 1), float(rows[-1] + 1)


def mask_annotation(mask: np.ndarray, ann_id: int, image_id: int, category_id: int, **extra: Any) -> dict | None:
    """A COCO annotation dict (RLE segmentation, ``bbox`` as ``[x, y, w, h]``, area) or ``None`` when empty."""
    box = mask_bbox(mask)
    if box is None:
        return None
    x0, y0, x1, y1 = box
    ann = {"id": int(ann_id), "image_id": int(image_id), "category_id": int(category_id),
           "segmentation": rle_encode(mask), "area": int(mask.sum()),
           "bbox": [x0, y0, x1 - x0, y1 - y0], "iscrowd": 0}
    ann.update(extra)
    return ann


# ------------------------------------------------------------------------------------------------ read
def _read_json(path: Path) -> Any:
    return read_json(path, "annotation file does not exist")


def _int(value: Any, path: Path, entry: str, positive: bool = False) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (
            isinstance(value, float) and not np.isfinite(value)) or value != int(value):
        raise InputError(path, f"{entry} must be an integer, got {value!r}")
    if positive and value <= 0:
        raise InputError(path, f"{entry} must be positive, got {value!r}")
    return int(value)


def _pair_key(file_name: str, image: dict) -> tuple[str | None, str | None]:
    pair, side = image.get("pair"), image.get("side")
    if pair is not None or side is not None:
        return (str(pair) if pair is not None else None), (str(side) if side is not None else None)
    p = Path(file_name)
    if p.stem in ("left", "right"):
        return str(p.parent).replace(os.sep, "/"), p.stem
    return None, None


def load_coco(path: str | os.PathLike, check_sizes: bool = True) -> LabelledDataset:
    """Read a COCO instance-segmentation file; ``file_name``s are relative to the file's folder.

    Left and right images of a pair (``"pair"``/``"side"`` fields, or ``X/left.*`` beside ``X/right.*``)
    become one :class:`LabelledImage`.

    Args:
        path: the ``annotations.json``.
        check_sizes: compare each image's declared ``width``/``height`` with the file's header.

    Raises:
        InputError: malformed JSON, missing or unsafe image paths, unknown image or category ids,
            malformed or off-image segmentations, each naming the file and the entry.
    """
    path = Path(path)
    root = path.parent
    doc = _read_json(path)
    if not isinstance(doc, dict):
        raise InputError(path, "COCO file must hold a JSON object with images, annotations, categories")
    for key in ("images", "annotations", "categories"):
        if not isinstance(doc.get(key), list):
            raise InputError(path, f"COCO file has no '{key}' list")

    categories: dict[int, str] = {}
    for i, cat in enumerate(doc["categories"]):
        entry = f"categories[{i}]"
        if not isinstance(cat, dict) or "id" not in cat or not isinstance(cat.get("name"), str):
            raise InputError(path, f"{entry} must be an object with 'id' and 'name'")
        cid = _int(cat["id"], path, f"{entry}.id")
        if cid in categories:
            raise InputError(path, f"{entry}: category id {cid} is listed twice")
        categories[cid] = cat["name"]

    images: dict[int, dict] = {}
    for i, im in enumerate(doc["images"]):
        entry = f"images[{i}]"
        if not isinstance(im, dict):
            raise InputError(path, f"{entry} must be an object")
        for key in ("id", "file_name", "width", "height"):
            if key not in im:
                raise InputError(path, f"{entry} has no '{key}'")
        iid = _int(im["id"], path, f"{entry}.id")
        if iid in images:
            raise InputError(path, f"{entry}: image id {iid} is listed twice")
        file = safe_join(root, im["file_name"], path, f"{entry} ({im['file_name']!r})")
        if not file.is_file():
            raise InputError(path, f"{entry}: image {im['file_name']!r} does not exist (looked for {file})")
        w = _int(im["width"], path, f"{entry}.width", positive=True)
        h = _int(im["height"], path, f"{entry}.height", positive=True)
        if check_sizes:
            real = image_size(file)
            if real != (w, h):
                raise InputError(path, f"{entry}: declares {w}x{h} but {im['file_name']} is {real[0]}x{real[1]}")
        images[iid] = {"entry": entry, "file": file, "size": (w, h), "raw": im, "instances": []}

    for i, ann in enumerate(doc["annotations"]):
        entry = f"annotations[{i}]"
        if not isinstance(ann, dict):
            raise InputError(path, f"{entry} must be an object")
        if "image_id" not in ann or "category_id" not in ann:
            raise InputError(path, f"{entry} needs 'image_id' and 'category_id'")
        iid = _int(ann["image_id"], path, f"{entry}.image_id")
        cid = _int(ann["category_id"], path, f"{entry}.category_id")
        if iid not in images:
            raise InputError(path, f"{entry}: image_id {iid} is not in images")
        if cid not in categories:
            raise InputError(path, f"{entry}: unknown category_id {cid} (categories: {sorted(categories)})")
        img = images[iid]
        img["instances"].append(_instance(ann, categories[cid], img["size"], path, entry))

    # group left/right images into pairs
    by_pair: dict[str, dict[str, dict]] = {}
    singles: list[dict] = []
    for img in images.values():
        pair, side = _pair_key(img["raw"]["file_name"], img["raw"])
        if pair is not None and side in ("left", "right"):
            slot = by_pair.setdefault(pair, {})
            if side in slot:
                raise InputError(path, f"{img['entry']}: pair {pair!r} has two {side} images")
            slot[side] = img
        else:
            singles.append(img)
    items: list[LabelledImage] = []
    order = {id(img): n for n, img in enumerate(images.values())}
    entries: list[tuple[int, LabelledImage]] = []
    for pair, slot in by_pair.items():
        left, right = slot.get("left"), slot.get("right")
        if left is None:
            singles.append(right)
            continue
        if right is not None and right["size"] != left["size"]:
            raise InputError(path, f"{right['entry']}: right image of {pair!r} is {right['size']}, left is {left['size']}")
        extra = {k: v for k, v in left["raw"].items() if k not in ("id", "file_name", "width", "height")}
        entries.append((order[id(left)], LabelledImage(
            path=left["file"], size=left["size"], instances=tuple(left["instances"]), source=pair,
            right_path=right["file"] if right else None,
            right_instances=tuple(right["instances"]) if right else (), pair=pair, extra=extra)))
    for img in singles:
        extra = {k: v for k, v in img["raw"].items() if k not in ("id", "file_name", "width", "height")}
        entries.append((order[id(img)], LabelledImage(
            path=img["file"], size=img["size"], instances=tuple(img["instances"]),
            source=source_id(img["raw"]["file_name"]), extra=extra)))
    items = [it for _, it in sorted(entries, key=lambda e: e[0])]
    names = [categories[c] for c in sorted(categories)]
    log.info("read %d images (%d annotations) from %s", len(images), len(doc["annotations"]), path)
    return LabelledDataset(root, "coco", names, items)


def _instance(ann: dict, category: str, size: tuple[int, int], path: Path, entry: str) -> Instance:
    w, h = size
    seg = ann.get("segmentation")
    polygons: tuple[np.ndarray, ...] = ()
    rle = None
    if isinstance(seg, list) and seg:
        polys = []
        for k, flat in enumerate(seg):
            if not isinstance(flat, list) or len(flat) % 2 or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in flat
            ):
                raise InputError(path, f"{entry}.segmentation[{k}] must be a flat list of x, y numbers")
            poly = np.asarray(flat, dtype=np.float64).reshape(-1, 2)
            check_polygon(poly, size, path, f"{entry}.segmentation[{k}]")
            polys.append(poly)
        polygons = tuple(polys)
    elif isinstance(seg, dict):
        if "size" not in seg or "counts" not in seg:
            raise InputError(path, f"{entry}.segmentation: RLE needs 'size' and 'counts'")
        if not isinstance(seg["size"], list) or list(seg["size"]) != [h, w]:
            raise InputError(path, f"{entry}.segmentation: RLE size {seg['size']} is not the image's [{h}, {w}]")
        try:
            counts = seg["counts"]
            runs = _string_to_counts(counts) if isinstance(counts, str) else [int(c) for c in counts]
        except (ValueError, TypeError, OverflowError) as exc:
            raise InputError(path, f"{entry}.segmentation: malformed RLE ({exc})") from None
        if sum(runs) != h * w or any(r < 0 for r in runs):
            raise InputError(path, f"{entry}.segmentation: RLE covers {sum(runs)} pixels, the image has {h * w}")
        rle = {"size": [h, w], "counts": seg["counts"]}
    elif seg not in (None, [], {}):
        raise InputError(path, f"{entry}.segmentation must be a list of polygons or an RLE object")

    bbox_raw = ann.get("bbox")
    if bbox_raw is not None:
        if not (isinstance(bbox_raw, list) and len(bbox_raw) == 4 and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) for v in bbox_raw)):
            raise InputError(path, f"{entry}.bbox must be [x, y, width, height], finite numbers")
        x, y, bw, bh = (float(v) for v in bbox_raw)
        if bw < 0 or bh < 0 or x < -1 or y < -1 or x + bw > w + 1 or y + bh > h + 1:
            raise InputError(path, f"{entry}.bbox {bbox_raw} is off the {w}x{h} image")
        bbox = (x, y, x + bw, y + bh)
    elif polygons:
        bbox = polygon_bbox(polygons)
    elif rle is not None:
        bbox = mask_bbox(rle_decode(rle)) or (0.0, 0.0, 0.0, 0.0)
    else:
        raise InputError(path, f"{entry} has neither a segmentation nor a bbox")
    inst = ann.get("instance")
    return Instance(category=category, bbox=bbox, image_size=size, polygons=polygons, rle=rle,
                    instance=None if inst is None else _int(inst, path, f"{entry}.instance"),
                    iscrowd=bool(ann.get("iscrowd", 0)), box_only=not polygons and rle is None)


# ----------------------------------------------------------------------------------------------- write
def write_coco(path: str | os.PathLike, images: list[dict], annotations: list[dict], categories: list[dict],
               info: dict | None = None) -> None:
    """Write a COCO file atomically (compact JSON)."""
    from polenet.atomic import write_text_atomic

    doc = {"info": info or {}, "images": images, "annotations": annotations, "categories": categories}
    write_text_atomic(path, json.dumps(doc, separators=(",", ":")))
