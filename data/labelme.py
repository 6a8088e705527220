"""LabelMe JSON: one ``NAME.json`` per image, ``shapes`` of ``polygon`` / ``rectangle`` type.

``imagePath`` is relative to the JSON file's folder and may not leave the dataset folder. Labels must be
polenet categories (``pole``, ``crossarm``, ``hole``, ``nut``, ``distractor``) or be listed, one a line,
in a ``labels.txt`` in the dataset folder (LabelMe's own ``--labels`` file; ``__ignore__`` and
``_background_`` lines are skipped). Shapes that share a ``group_id`` form one instance.
"""
from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from polenet.data.dataset import (
    CATEGORIES, Instance, LabelledDataset, LabelledImage, check_polygon, image_size, polygon_bbox, safe_join,
    source_id, read_json,
)
from polenet.errors import InputError

log = logging.getLogger(__name__)


def _known_labels(root: Path) -> list[str]:
    names = list(CATEGORIES)
    f = root / "labels.txt"
    if f.is_file():
        try:
            text = f.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            raise InputError(f, "not UTF-8 text (one label a line)") from None
        for line in text.splitlines():
            line = line.strip()
            if line and line not in ("__ignore__", "_background_") and line not in names:
                names.append(line)
    return names


def load_labelme(root: str | os.PathLike) -> LabelledDataset:
    """Read every ``*.json`` in ``root`` (not recursive) as a LabelMe file.

    Raises:
        InputError: malformed JSON, a missing or unsafe ``imagePath``, an unknown label, a shape off
            the image; each names the JSON file and the shape.
    """
    root = Path(root)
    known = _known_labels(root)
    items = []
    used: list[str] = []
    for jf in sorted(root.glob("*.json")):
        doc = read_json(jf)
        if not isinstance(doc, dict) or not isinstance(doc.get("shapes"), list) or "imagePath" not in doc:
            raise InputError(jf, "not a LabelMe file (needs 'shapes' and 'imagePath')")
        img = safe_join(root, str(doc["imagePath"]).replace("\\", "/"), jf, "imagePath")
        if not img.is_file():
            raise InputError(jf, f"imagePath {doc['imagePath']!r}: image does not exist (looked for {img})")
        size = image_size(img)
        dw, dh = doc.get("imageWidth"), doc.get("imageHeight")
        if dw is not None and dh is not None and (dw, dh) != size:
            raise InputError(jf, f"imageWidth x imageHeight {dw}x{dh} differ from {img.name} ({size[0]}x{size[1]})")
        groups: dict[tuple[str, int], list[np.ndarray]] = {}
        insts = []
        for k, shape in enumerate(doc["shapes"]):
            entry = f"shapes[{k}]"
            if not isinstance(shape, dict):
                raise InputError(jf, f"{entry} must be an object")
            label = shape.get("label")
            if label not in known:
                raise InputError(jf, f"{entry}: unknown label {label!r} (known: {', '.join(known)}; "
                                     "add others to labels.txt)")
            kind = shape.get("shape_type", "polygon") or "polygon"
            try:
                pts = np.asarray(shape.get("points"), dtype=np.float64).reshape(-1, 2)
            except (TypeError, ValueError):
                raise InputError(jf, f"{entry}: points must be a list of [x, y]") from None
            if kind == "rectangle":
                if len(pts) != 2:
                    raise InputError(jf, f"{entry}: a rectangle has 2 points, got {len(pts)}")
                (x0, y0), (x1, y1) = pts.min(axis=0), pts.max(axis=0)
                pts = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
            elif kind != "polygon":
                raise InputError(jf, f"{entry}: shape_type {kind!r} is not supported (polygon, rectangle)")
            # LabelMe points are pixel-centre coordinates; COCO-style continuous coordinates are +0.5
            poly = pts + 0.5
            check_polygon(poly, size, jf, f"{entry} ({label})")
            gid = shape.get("group_id")
            if gid is not None and (isinstance(gid, bool) or not isinstance(gid, int)):
                raise InputError(jf, f"{entry}: group_id must be an integer or null, got {gid!r}")
            if label not in used:
                used.append(label)
            if gid is None:
                insts.append(Instance(category=label, bbox=polygon_bbox([poly]), image_size=size, polygons=(poly,)))
            else:
                groups.setdefault((label, int(gid)), []).append(poly)
        for (label, _), polys in groups.items():
            insts.append(Instance(category=label, bbox=polygon_bbox(polys), image_size=size, polygons=tuple(polys)))
        items.append(LabelledImage(path=img, size=size, instances=tuple(insts), source=source_id(img.name)))
    if not items:
        raise InputError(root, "no LabelMe .json files")
    log.info("read %d LabelMe files from %s", len(items), root)
    return LabelledDataset(root, "labelme", known, items)
