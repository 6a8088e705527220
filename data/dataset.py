"""The one labelled-dataset type that training, evaluation and the data tools use.

A :class:`LabelledDataset` is a sequence of :class:`LabelledImage`: one photo, or the left image of a
stereo pair with its right image. Each holds its instances (:class:`Instance`: category name, box and a
mask decoded on demand at the image's size). :func:`load_dataset` reads any of the layouts polenet knows
(COCO instance segmentation, YOLO ``images/`` + ``labels/``, LabelMe JSON) and tells them apart itself.

Pixel coordinates are ``[u, v]`` = ``[column, row]``. Boxes are ``(x0, y0, x1, y1)`` in pixels, float,
continuous image coordinates (pixel ``(c, r)`` covers ``[c, c+1) x [r, r+1)``), inclusive-exclusive as
in INTERFACE.md. Polygons are stored in the same continuous coordinates as COCO uses them.
"""
from __future__ import annotations

import hashlib
import logging
import os
import random
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from polenet.errors import InputError

log = logging.getLogger(__name__)

#: The categories polenet labels. ``distractor`` marks labelled non-pole objects (columns, walls, other poles).
CATEGORIES = ("pole", "crossarm", "hole", "nut", "distractor")

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")

_RF_SUFFIX = re.compile(r"\.rf\.[0-9a-fA-F]+$")


@dataclass(frozen=True)
class Instance:
    """One labelled object in one image.

    Attributes:
        category: category name (``pole``, ``crossarm``, ``hole``, ``nut``, ``distractor`` or the
            source's own name for other classes).
        bbox: ``(x0, y0, x1, y1)`` float pixels, inclusive-exclusive.
        image_size: ``(width, height)`` of the image the instance belongs to.
        polygons: polygons as ``(K, 2)`` float64 arrays of ``[u, v]`` (continuous coordinates), or ``()``.
        rle: a COCO RLE dict (``{"size": [h, w], "counts": str | list}``), or ``None``.
        instance: id linking the same object across the left and right image of a pair, or ``None``.
        iscrowd: COCO's crowd flag.
        box_only: the label is a box alone (YOLO box lines); ``mask()`` then fills the box.
    """

    category: str
    bbox: tuple[float, float, float, float]
    image_size: tuple[int, int]
    polygons: tuple[np.ndarray, ...] = ()
    rle: dict | None = None
    instance: int | None = None
    iscrowd: bool = False
    box_only: bool = False

    def mask(self) -> np.ndarray:
        """The instance's binary mask.

        Returns:
            ``(H, W)`` bool array at the image's size.
        """
        w, h = self.image_size
        if self.rle is not None:
            from polenet.data.coco import rle_decode

            return rle_decode(self.rle)
        if self.polygons:
            return polygons_to_mask(self.polygons, (w, h))
        m = np.zeros((h, w), dtype=bool)
        x0, y0, x1, y1 = self.bbox
        m[int(round(max(y0, 0))):int(round(min(y1, h))), int(round(max(x0, 0))):int(round(min(x1, w)))] = True
        return m

    @property
    def area(self) -> float:
        """Mask area in pixels (decodes the mask)."""
        return float(self.mask().sum())


@dataclass(frozen=True)
class LabelledImage:
    """One labelled image, or one stereo pair (left image, with the right one beside it).

    Attributes:
        path: the (left) image file.
        size: ``(width, height)`` in pixels.
        instances: instances of the (left) image.
        source: id of the original photo; augmented copies share it (see :func:`source_id`).
        right_path: the right image of a stereo pair, or ``None`` for a single photo.
        right_instances: instances of the right image (same ``instance`` ids as on the left), or ``()``.
        pair: the pair's name (e.g. ``scene_0001``), or ``None``.
        extra: anything else the source file holds per image (kept, not interpreted).
    """

    path: Path
    size: tuple[int, int]
    instances: tuple[Instance, ...]
    source: str
    right_path: Path | None = None
    right_instances: tuple[Instance, ...] = ()
    pair: str | None = None
    extra: dict = field(default_factory=dict, compare=False)

    @property
    def is_pair(self) -> bool:
        return self.right_path is not None

    @property
    def calib_path(self) -> Path | None:
        """The rig of this pair, as INTERFACE.md finds it: ``calib.yaml`` in the image's folder, then in
        its parent; ``None`` when neither exists."""
        for folder in (self.path.parent, self.path.parent.parent):
            if (folder / "calib.yaml").is_file():
                return folder / "calib.yaml"
        return None

    @property
    def truth_path(self) -> Path | None:
        """``truth.json`` beside the image (synthetic pairs), or ``None``."""
        p = self.path.parent / "truth.json"
        return p if p.is_file() else None

    def masks(self, category: str | None = None, side: str = "left") -> np.ndarray:
        """Stack the masks of one side's instances (optionally only of one category).

        Returns:
            ``(N, H, W)`` bool.
        """
        insts = self.instances if side == "left" else self.right_instances
        sel = [i for i in insts if category is None or i.category == category]
        w, h = self.size
        if not sel:
            return np.zeros((0, h, w), dtype=bool)
        return np.stack([i.mask() for i in sel])

    def category_mask(self, category: str, side: str = "left") -> np.ndarray:
        """Union of the masks of one category: ``(H, W)`` bool."""
        return self.masks(category, side).any(axis=0)


class LabelledDataset(Sequence[LabelledImage]):
    """A sequence of :class:`LabelledImage` read from one folder.

    Attributes:
        root: the dataset folder.
        layout: ``"coco"``, ``"yolo"`` or ``"labelme"``.
        categories: category names in the source's order.
        items: the images (pairs count once).
    """

    def __init__(self, root: str | os.PathLike, layout: str, categories: Sequence[str],
                 items: Sequence[LabelledImage]):
        self.root = Path(root)
        self.layout = layout
        self.categories = tuple(categories)
        self.items = tuple(items)

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index):  # type: ignore[override]
        if isinstance(index, slice):
            return self.subset(range(*index.indices(len(self))))
        return self.items[index]

    def __iter__(self) -> Iterator[LabelledImage]:
        return iter(self.items)

    def __repr__(self) -> str:
        return f"LabelledDataset({str(self.root)!r}, layout={self.layout!r}, {len(self)} images)"

    def subset(self, indices: Sequence[int]) -> "LabelledDataset":
        """A dataset of the given items, same root, layout and categories."""
        return LabelledDataset(self.root, self.layout, self.categories, [self.items[i] for i in indices])

    @property
    def sources(self) -> list[str]:
        return [it.source for it in self.items]


def source_id(name: str) -> str:
    """The original photo a file name comes from: the stem, with Roboflow's ``.rf.<hash>`` removed.

    ``0000421_r_jpg.rf.7d7d20fa.jpg`` -> ``0000421_r_jpg``; ``scene_0001/left.png`` -> ``scene_0001/left``.
    """
    p = Path(name)
    stem = str(p.with_suffix("")) if p.suffix.lower() in IMAGE_SUFFIXES + (".txt", ".json") else str(p)
    return _RF_SUFFIX.sub("", stem.replace(os.sep, "/"))


def parse_fold(spec: str) -> tuple[int, int]:
    """``"k/K"`` -> ``(k, K)``: fold ``k`` of ``K`` (``0 <= k < K``, ``K >= 2``); ``ValueError`` otherwise."""
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", str(spec))
    if not m or not (int(m[2]) >= 2 and int(m[1]) < int(m[2])):
        raise ValueError(f"a fold is k/K with 0 <= k < K and K >= 2, got {spec!r}")
    return int(m[1]), int(m[2])


def fold_of(source: str, folds: int) -> int:
    """The fold (``0 .. folds - 1``) a source (:func:`source_id`) falls in: its name's MD5 modulo ``folds``,
    the same on every machine and for every subset it is part of (out-of-fold fits: one model per fold,
    trained without it, run on it)."""
    return int(hashlib.md5(source.encode()).hexdigest(), 16) % folds


def without_fold(dataset: LabelledDataset, spec: str) -> LabelledDataset:
    """``dataset`` less the images of fold ``spec`` (``"k/K"``, :func:`parse_fold`, by :func:`fold_of`)."""
    k, n = parse_fold(spec)
    return dataset.subset([i for i, it in enumerate(dataset.items) if fold_of(it.source, n) != k])


def split_by_source(dataset: LabelledDataset, val_fraction: float, seed: int = 0
                    ) -> tuple[LabelledDataset, LabelledDataset]:
    """Split into train and validation so that no source straddles the two.

    Sources are shuffled with ``seed`` and given to validation until it holds at least
    ``val_fraction`` of the images (at least one source when ``val_fraction > 0``), always leaving at
    least one source for training: a dataset of one source gives an empty validation set.

    Returns:
        ``(train, val)``.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    groups: dict[str, list[int]] = {}
    for i, it in enumerate(dataset.items):
        groups.setdefault(it.source, []).append(i)
    names = sorted(groups)
    random.Random(seed).shuffle(names)
    target = val_fraction * len(dataset)
    val_idx: list[int] = []
    val_sources = set()
    for name in names:
        if len(val_idx) >= target and (val_sources or val_fraction == 0.0):
            break
        if len(val_sources) + 1 >= len(names):
            break  # keep at least one source for training
        val_sources.add(name)
        val_idx.extend(groups[name])
    if val_fraction == 0.0:
        val_idx, val_sources = [], set()
    train_idx = [i for i in range(len(dataset)) if dataset.items[i].source not in val_sources]
    return dataset.subset(train_idx), dataset.subset(sorted(val_idx))


# ---------------------------------------------------------------------------------------------- helpers
def read_json(path: Path, missing: str = "file does not exist"):
    """A JSON file's content, or one :class:`InputError` naming the file and what is wrong with it."""
    import json

    if not path.is_file():
        raise InputError(path, missing)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise InputError(path, f"malformed JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    except UnicodeDecodeError:
        raise InputError(path, "not UTF-8 text") from None
    except ValueError as exc:  # an integer of more than 4300 digits
        raise InputError(path, f"malformed JSON ({str(exc).splitlines()[0][:120]})") from None


def polygons_to_mask(polygons: Sequence[np.ndarray], size: tuple[int, int]) -> np.ndarray:
    """Rasterise polygons given in continuous pixel coordinates (even-odd rule per polygon, union).

    A pixel ``(c, r)`` is inside when its centre ``(c + 0.5, r + 0.5)`` is inside the polygon, so
    the axis-aligned rectangle ``[x0, x1) x [y0, y1)`` with integer corners covers exactly
    ``(x1 - x0) * (y1 - y0)`` pixels.

    Args:
        polygons: each ``(K, 2)`` ``[u, v]`` floats, K >= 3.
        size: ``(width, height)``.

    Returns:
        ``(H, W)`` bool.
    """
    w, h = size
    m = np.zeros((h, w), dtype=bool)
    cols = np.arange(w) + 0.5
    for poly in polygons:
        p = np.asarray(poly, dtype=np.float64).reshape(-1, 2)
        if len(p) < 3:
            continue
        x0, y0 = p[:, 0], p[:, 1]
        x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
        r_lo = max(0, int(np.floor(p[:, 1].min() - 0.5)))
        r_hi = min(h - 1, int(np.ceil(p[:, 1].max())))
        if r_hi < r_lo:
            continue
        yc = np.arange(r_lo, r_hi + 1)[:, None] + 0.5  # (R, 1) row centres
        crosses = ((y0[None, :] <= yc) & (y1[None, :] > yc)) | ((y1[None, :] <= yc) & (y0[None, :] > yc))  # (R, E)
        with np.errstate(divide="ignore", invalid="ignore"):
            xs = x0[None, :] + (yc - y0[None, :]) * (x1 - x0)[None, :] / (y1 - y0)[None, :]
        xs = np.where(crosses, xs, np.inf)
        xs.sort(axis=1)
        n_cross = crosses.sum(axis=1)
        inside = np.zeros((len(yc), w), dtype=bool)
        for k in range(0, int(n_cross.max(initial=0)) - 1, 2):
            a, b = xs[:, k:k + 1], xs[:, k + 1:k + 2]
            inside ^= (cols[None, :] >= a) & (cols[None, :] < b)
        m[r_lo:r_hi + 1] |= inside
    return m


def polygon_bbox(polygons: Sequence[np.ndarray]) -> tuple[float, float, float, float]:
    allp = np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in polygons])
    return (float(allp[:, 0].min()), float(allp[:, 1].min()), float(allp[:, 0].max()), float(allp[:, 1].max()))


def check_polygon(poly: np.ndarray, size: tuple[int, int], path: Path, entry: str, tol: float = 1.0) -> None:
    """Raise :class:`InputError` when a polygon has < 3 points, is not finite or leaves the image."""
    w, h = size
    if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 3:
        raise InputError(path, f"{entry}: polygon needs at least 3 points (x, y pairs), got {poly.size} numbers")
    if not np.all(np.isfinite(poly)):
        raise InputError(path, f"{entry}: polygon has non-finite coordinates")
    if poly[:, 0].min() < -tol or poly[:, 1].min() < -tol or poly[:, 0].max() > w + tol or poly[:, 1].max() > h + tol:
        raise InputError(
            path,
            f"{entry}: polygon leaves the {w}x{h} image (x in [{poly[:, 0].min():.1f}, {poly[:, 0].max():.1f}], "
            f"y in [{poly[:, 1].min():.1f}, {poly[:, 1].max():.1f}])",
        )


def safe_join(root: Path, name: str, label_file: Path, entry: str) -> Path:
    """``root / name``, refusing absolute names and names that climb out of ``root``."""
    if not isinstance(name, str) or not name:
        raise InputError(label_file, f"{entry}: file name must be a non-empty string, got {name!r}")
    if "\x00" in name:
        raise InputError(label_file, f"{entry}: file name {name!r} holds a NUL character")
    pure = Path(name)
    if pure.is_absolute() or name.startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", name):
        raise InputError(label_file, f"{entry}: file name {name!r} is absolute; it must be relative to {root}")
    full = (root / pure).resolve()
    try:
        full.relative_to(root.resolve())
    except ValueError:
        raise InputError(label_file, f"{entry}: file name {name!r} climbs out of the dataset folder {root}") from None
    return root / pure


def image_size(path: Path) -> tuple[int, int]:
    """``(width, height)`` of an image file, reading only its header where possible."""
    if not path.is_file():
        raise InputError(path, "image does not exist")
    try:
        from PIL import Image

        with Image.open(path) as im:
            return int(im.size[0]), int(im.size[1])
    except ImportError:
        pass
    except Exception:  # noqa: BLE001 - Pillow raises many types; fall back to OpenCV
        pass
    from polenet.imageio import read_image

    img = read_image(path)
    return int(img.shape[1]), int(img.shape[0])


def find_images(folder: Path) -> list[Path]:
    """Image files under ``folder`` (recursively), sorted."""
    return sorted(p for p in folder.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())


def detect_layout(path: str | os.PathLike) -> str:
    """``"coco"``, ``"yolo"`` or ``"labelme"`` for a dataset folder (or a COCO JSON file)."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "dataset folder does not exist")
    if path.is_file():
        if path.suffix.lower() == ".json":
            return "coco"
        raise InputError(path, "not a dataset: pass a folder (COCO, YOLO or LabelMe) or a COCO .json file")
    if (path / "annotations.json").is_file():
        return "coco"
    if (path / "images").is_dir() and (path / "labels").is_dir():
        return "yolo"
    jsons = sorted(path.glob("*.json"))
    if jsons:
        return "labelme"
    splits = [p.name for p in sorted(path.iterdir()) if p.is_dir() and (p / "images").is_dir() and (p / "labels").is_dir()]
    if splits:
        raise InputError(path, f"holds several YOLO splits ({', '.join(splits)}); pass one of them")
    raise InputError(path, "not a dataset: no annotations.json (COCO), no images/ + labels/ (YOLO), no LabelMe .json")


def load_dataset(path: str | os.PathLike, layout: str | None = None) -> LabelledDataset:
    """Read a labelled dataset, detecting its layout unless ``layout`` is given.

    Args:
        path: a COCO dataset folder (``annotations.json`` beside the images), a COCO ``.json`` file, a
            YOLO folder (``images/``, ``labels/``, optional ``data.yaml``) or a folder of LabelMe files.
        layout: ``"coco"``, ``"yolo"``, ``"labelme"`` or ``None`` to detect.

    Raises:
        InputError: missing images, malformed labels (naming the file and the entry).
    """
    path = Path(path)
    layout = layout or detect_layout(path)
    if layout == "coco":
        from polenet.data.coco import load_coco

        return load_coco(path / "annotations.json" if path.is_dir() else path)
    if layout == "yolo":
        from polenet.data.yolo import load_yolo

        return load_yolo(path)
    if layout == "labelme":
        from polenet.data.labelme import load_labelme

        return load_labelme(path)
    raise ValueError(f"unknown layout {layout!r}; use coco, yolo or labelme")


__all__ = [
    "CATEGORIES", "Instance", "LabelledImage", "LabelledDataset", "load_dataset", "detect_layout",
    "split_by_source", "source_id", "polygons_to_mask", "parse_fold", "fold_of", "without_fold",
]
