"""The training data: labelled images (both images of each stereo pair) with their pole masks.

Reads any layout :func:`polenet.data.load_dataset` knows (COCO ``annotations.json``, YOLO, LabelMe).
Each item is one image: ``image`` (3, H, W) float32 RGB in [0, 1] (raw value / white level, so 8-
and 16-bit sources look alike), ``pole_mask`` (1, H, W) float32 {0, 1} (union of the ``pole``
instances), ``instances`` (1, H, W) int64 pole-instance ids (0 = background). Decoded images are
cached in memory: a training set is small (the seeds trained on tens of photos).
"""
from __future__ import annotations

import dataclasses
import hashlib
import logging
import math
import os
from pathlib import Path

import cv2
import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from polenet.errors import InputError
from polenet.imageio import read_image, white_level
from polenet.runtime.exposure import Exposure

log = logging.getLogger(__name__)


class PoleImages(Dataset):
    """Images and pole masks from a list of dataset items.

    Args:
        items: dataset items from :func:`polenet.data.load_dataset` (one per image).
        max_side: images larger than this (longest side, pixels) are downscaled with area interpolation;
            ``None`` keeps the full size. Masks follow with nearest-neighbour.
        crop_width: when set, each access returns a full-height strip of this width (poles are
            vertical: a strip keeps a pole whole at a fraction of the pixels); the strip is centred on a
            labelled pole with probability ``pole_bias``, else placed at random. ``None``: whole images.
        seed: seed of the strip positions and of the augmentation.
        exposure: the runtime's exposure normalisation (:class:`polenet.runtime.exposure.Exposure`),
            applied to each image after its augmentation and before its strip is cut, with the gain of
            the whole image, as :class:`polenet.runtime.detector.Detector` applies it to the left image
            of a pair: a network trained with it sees what the runtime gives it. ``None``: none.
        augment: photometric and flip augmentation of each access (:func:`augment_image`; keys of
            :data:`AUGMENT_DEFAULTS`, ``{}`` for all defaults); ``None``: none (validation).
    """

    def __init__(self, items: list, max_side: int | None = None, crop_width: int | None = None,
                 pole_bias: float = 0.7, seed: int = 0, augment: dict | None = None,
                 exposure: Exposure | None = None):
        self.crop_width = crop_width
        self.exposure = exposure
        self.pole_bias = pole_bias
        self._rng = np.random.default_rng(seed)
        if augment is not None:
            unknown = set(augment) - set(AUGMENT_DEFAULTS)
            if unknown:
                raise InputError(None, f"unknown augmentation keys {sorted(unknown)} (known: {', '.join(AUGMENT_DEFAULTS)})")
            augment = {**AUGMENT_DEFAULTS, **augment}
        self.augment = augment
        # one entry per image: the left and the right image of a pair are both training images
        self.items = []
        for item in items:
            self.items.append((Path(item.path), tuple(item.instances)))
            if getattr(item, "right_path", None) is not None:
                self.items.append((Path(item.right_path), tuple(item.right_instances)))
        self.max_side = max_side
        self._cache: dict[int, dict] = {}

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, idx: int) -> dict:
        item = self.plain(idx)
        if self.augment is None and self.exposure is None:
            return self._crop(item)
        if self.exposure is None:  # the order of the runs before the exposure option (strip, then augmentation)
            return augment_image(self._crop(item), self.augment, self._rng)
        # the gain is the whole image's, as at run time: augment the whole image, normalise, then cut the strip
        if self.augment is not None:
            item = augment_image(item, self.augment, self._rng)
        return self._crop(apply_exposure(item, self.exposure))

    def plain(self, idx: int) -> dict:
        """The whole image ``idx`` as decoded (no strip, no augmentation)."""
        if idx not in self._cache:
            self._cache[idx] = self._load(idx)
        return self._cache[idx]

    def _crop(self, item: dict) -> dict:
        w = item["image"].shape[-1]
        if not self.crop_width or w <= self.crop_width:
            return item
        cols = torch.nonzero(item["pole_mask"][0].any(0)).flatten()
        if len(cols) and self._rng.random() < self.pole_bias:
            centre = int(cols[self._rng.integers(len(cols))])
            x0 = int(np.clip(centre - self.crop_width // 2 + self._rng.integers(-self.crop_width // 4, self.crop_width // 4 + 1),
                             0, w - self.crop_width))
        else:
            x0 = int(self._rng.integers(0, w - self.crop_width + 1))
        sl = slice(x0, x0 + self.crop_width)
        return {**item, "image": item["image"][..., sl], "pole_mask": item["pole_mask"][..., sl],
                "instances": item["instances"][..., sl]}

    def _load(self, idx: int) -> dict:
        path, insts = self.items[idx]
        bgr = read_image(path)
        h, w = bgr.shape[:2]
        instances = np.zeros((h, w), np.int64)
        n = 0
        for inst in insts:
            if inst.category != "pole":
                continue
            n += 1
            mask = inst.mask()
            if mask.shape != (h, w):
                raise InputError(path, f"label mask is {mask.shape[1]}x{mask.shape[0]}, image is {w}x{h}")
            instances[mask] = n
        rgb = bgr[:, :, ::-1].astype(np.float32) / np.float32(white_level(bgr))
        if self.max_side and max(h, w) > self.max_side:
            s = self.max_side / max(h, w)
            size = (max(8, round(w * s)), max(8, round(h * s)))
            rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
            instances = cv2.resize(instances.astype(np.int32), size, interpolation=cv2.INTER_NEAREST).astype(np.int64)
        return {
            "image": torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1))),
            "pole_mask": torch.from_numpy((instances > 0).astype(np.float32))[None],
            "instances": torch.from_numpy(instances)[None],
            "path": str(path),
        }


#: the augmentation's ranges (``PoleDataModule(augment=...)``), each drawn uniformly per image:
#: ``flip`` probability of a left-right mirror (a pole stays a pole); ``brightness``, ``contrast``,
#: ``gamma``, ``white_balance`` (per channel) log-ranges of a factor (0.3: x e^[-0.3, 0.3]);
#: ``saturation`` log-range of the chroma's scale about the grey axis; ``hue_deg`` a rotation of the
#: chroma about the grey axis; ``noise`` the largest Gaussian noise sigma (of full scale); ``blur`` the
#: probability of a Gaussian blur of sigma 0.5-1.2 px; ``jpeg`` the probability of a JPEG round trip at a
#: quality drawn from 40-90 (8 x 8 block artefacts and chroma subsampling, as a compressing camera or a
#: video link gives; after the noise, as a camera compresses what its sensor recorded; 0 by default, so the
#: recipes written before it repeat). Other renderers, cameras and white balances
#: than the training set's are what the robot meets: the colour stages must not learn one renderer's
#: exact greys.
AUGMENT_DEFAULTS = {"flip": 0.5, "brightness": 0.35, "contrast": 0.3, "gamma": 0.3, "white_balance": 0.08,
                    "saturation": 0.4, "hue_deg": 10.0, "noise": 0.02, "blur": 0.3, "jpeg": 0.0}


def _grey_axis_rotation(deg: float) -> torch.Tensor:
    """3x3 rotation of RGB about the grey axis (1, 1, 1) by ``deg`` degrees (Rodrigues)."""
    k = torch.ones(3, dtype=torch.float32) / math.sqrt(3.0)
    K = torch.tensor([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    t = math.radians(deg)
    return torch.eye(3) + math.sin(t) * K + (1.0 - math.cos(t)) * (K @ K)


def augment_image(item: dict, p: dict, rng: np.random.Generator) -> dict:
    """One random photometric (and mirror) variant of a training item (see :data:`AUGMENT_DEFAULTS`).

    ``image`` is (3, H, W) RGB in [0, 1]; the masks follow a mirror and are otherwise untouched. The
    result is clipped to [0, 1] (what a sensor records).
    """
    img = item["image"]
    out = dict(item)
    if rng.random() < p["flip"]:
        img = img.flip(-1)
        out["pole_mask"] = item["pole_mask"].flip(-1)
        out["instances"] = item["instances"].flip(-1)

    def u(r: float) -> float:
        return float(rng.uniform(-r, r)) if r > 0 else 0.0

    gains = torch.tensor([math.exp(u(p["white_balance"])) for _ in range(3)], dtype=torch.float32)
    img = img * (gains * math.exp(u(p["brightness"])))[:, None, None]
    img = img.clamp(0.0, 1.0) ** math.exp(u(p["gamma"]))
    grey = img.mean(0, keepdim=True)
    chroma = img - grey
    if p["hue_deg"] > 0:
        rot = _grey_axis_rotation(u(p["hue_deg"]))
        chroma = torch.einsum("ij,jhw->ihw", rot, chroma)
    img = grey + chroma * math.exp(u(p["saturation"]))
    mean = img.mean()
    img = (img - mean) * math.exp(u(p["contrast"])) + mean
    if p["blur"] > 0 and rng.random() < p["blur"]:
        sigma = float(rng.uniform(0.5, 1.2))
        arr = cv2.GaussianBlur(np.ascontiguousarray(img.permute(1, 2, 0).numpy()), (0, 0), sigma)
        img = torch.from_numpy(np.ascontiguousarray(arr.transpose(2, 0, 1)))
    if p["noise"] > 0:
        sd = float(rng.uniform(0.0, p["noise"]))
        gen = torch.Generator().manual_seed(int(rng.integers(2**31)))
        img = img + sd * torch.randn(img.shape, generator=gen)
    img = img.clamp(0.0, 1.0)
    if p["jpeg"] > 0 and rng.random() < p["jpeg"]:
        img = _jpeg_round_trip(img, int(rng.integers(40, 91)))
    out["image"] = img.contiguous()
    return out


def _jpeg_round_trip(img: torch.Tensor, quality: int) -> torch.Tensor:
    """(3, H, W) RGB in [0, 1] encoded as an 8-bit JPEG of ``quality`` by OpenCV and decoded again."""
    rgb8 = np.rint(img.permute(1, 2, 0).numpy() * 255.0).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb8[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:  # pragma: no cover - OpenCV encodes any 8-bit 3-channel image
        raise RuntimeError("cv2.imencode failed on a training image")
    bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return torch.from_numpy(np.ascontiguousarray(bgr[:, :, ::-1].transpose(2, 0, 1)).astype(np.float32) / 255.0)


def exposure_rule(value) -> Exposure | None:
    """An :class:`Exposure` from a config's or a checkpoint's ``exposure`` (a mapping or its JSON), ``None``
    for none; an unreadable one is an :class:`InputError`."""
    if value is None or isinstance(value, Exposure):
        return value
    try:
        return Exposure.from_metadata(dict(value) if not isinstance(value, str) else value)
    except (ValueError, TypeError) as exc:
        raise InputError(None, f"bad exposure rule {value!r}: {exc}") from None


def apply_exposure(item: dict, exposure: Exposure) -> dict:
    """``item`` with its image scaled by ``exposure``'s gain and clipped to full scale (the runtime's rule,
    :func:`polenet.runtime.features.run_perception` with ``gain=``). The image is (3, H, W) RGB in [0, 1];
    the gain is computed from it as from the runtime's BGR image at white level 1."""
    img = item["image"]
    bgr = img.permute(1, 2, 0).numpy()[:, :, ::-1]
    gain = exposure.gain(bgr, 1.0)
    if gain == 1.0:
        return item
    return {**item, "image": (img * np.float32(gain)).clamp_(max=1.0)}


def _collate(batch: list[dict]) -> dict:
    """Stack same-size images; a batch of mixed sizes is padded (pad pixels are ignored by the losses)."""
    hs = [b["image"].shape[1] for b in batch]
    ws = [b["image"].shape[2] for b in batch]
    H, W = max(hs), max(ws)
    out = {"image": [], "pole_mask": [], "instances": [], "valid": [], "path": [b["path"] for b in batch]}
    for b in batch:
        _, h, w = b["image"].shape
        pad = (0, W - w, 0, H - h)
        out["image"].append(torch.nn.functional.pad(b["image"], pad))
        out["pole_mask"].append(torch.nn.functional.pad(b["pole_mask"], pad))
        out["instances"].append(torch.nn.functional.pad(b["instances"], pad))
        valid = torch.zeros(1, H, W)
        valid[:, :h, :w] = 1
        out["valid"].append(valid)
    return {k: (torch.stack(v) if k != "path" else v) for k, v in out.items()}


def pooled_source(path: str, source: str) -> str:
    """A source's name among several data sets' (:func:`pooled_dataset`): prefixed with its folder's name."""
    return f"{Path(path).resolve().name}/{source}"


def pooled_dataset(paths: list[str]):
    """One dataset of the images of several dataset folders.

    Each image's ``source`` is prefixed with its folder's name, so that two synthetic sets' ``scene_0001``
    stay two sources (the split by source keeps a source on one side).
    """
    from polenet.data.dataset import LabelledDataset, load_dataset

    if not paths:
        raise InputError(None, "no training data: pass --data DATASET")
    sets = [load_dataset(p) for p in paths]
    if len(sets) == 1:
        return sets[0]
    items, cats = [], []
    for path, ds in zip(paths, sets):
        items += [dataclasses.replace(it, source=pooled_source(path, it.source)) for it in ds]
        cats += [c for c in ds.categories if c not in cats]
    layouts = {ds.layout for ds in sets}
    return LabelledDataset(sets[0].root, layouts.pop() if len(layouts) == 1 else "mixed", cats, items)


def dataset_hash(items: list) -> str:
    """SHA-256 over the image files' names and sizes and the label content: identifies the training data."""
    h = hashlib.sha256()
    for item in sorted(items, key=lambda it: str(it.path)):
        for p in (item.path, getattr(item, "right_path", None)):
            if p is not None:
                p = Path(p)
                h.update(p.name.encode())
                h.update(str(p.stat().st_size if p.exists() else -1).encode())
        for inst in tuple(item.instances) + tuple(getattr(item, "right_instances", ())):
            h.update(inst.category.encode())
            h.update(repr(getattr(inst, "bbox", "")).encode())
    return h.hexdigest()


class PoleDataModule(L.LightningDataModule):
    """Training and validation images from labelled datasets.

    Args:
        data: the training dataset folder (COCO, YOLO or LabelMe layout); several folders joined by
            ``os.pathsep`` (``polenet train --data A --data B``) are pooled (:func:`pooled_dataset`).
        val: a separate validation dataset; ``None`` splits ``data`` by source (Roboflow copies of one
            photo and both images of one stereo pair stay on the same side).
        val_fraction: share of sources held out when ``val`` is ``None``.
        max_side: downscale images whose longest side exceeds this (``None``: full size). The runtime
            runs the perception at the same working size (stored in the exported model).
        crop_width: train on full-height strips of this width (see :class:`PoleImages`); validation
            always sees whole images.
        batch_size: images per step.
        limit: use at most this many training images (smoke runs), ``None`` for all.
        seed: the split's seed.
        augment: augment the training images (:data:`AUGMENT_DEFAULTS`: give the keys to change,
            ``{}`` for the defaults); ``None`` (default): none. Validation images are never augmented.
        exposure: train (and validate) on exposure-normalised images, the rule's parameters as in
            :class:`polenet.runtime.exposure.Exposure` (e.g. ``{target: 0.51, power: 0.5}``, the shipped
            models' rule); ``None`` (default): none. The rule is stored in the checkpoints and written into
            the exported model's metadata, so the runtime applies the same rule.
    """

    def __init__(self, data: str = "", val: str | None = None, val_fraction: float = 0.2,
                 max_side: int | None = 768, crop_width: int | None = 320, batch_size: int = 4,
                 limit: int | None = None,
                 num_workers: int = 0, seed: int = 0, augment: dict | None = None,
                 exposure: dict | None = None, fold: str | None = None):
        """``fold``: ``"k/K"`` leaves out fold k of K of ``data`` (by source, :func:`polenet.data.dataset.fold_of`)
        before anything else, for out-of-fold fits (``fit_ranker --fold-model``)."""
        super().__init__()
        if fold is not None:
            from polenet.data.dataset import parse_fold
            try:
                parse_fold(fold)
            except ValueError as exc:
                raise InputError(None, f"data.fold: {exc}") from None
        self.save_hyperparameters()
        self.exposure = exposure_rule(exposure)
        self.train_set: PoleImages | None = None
        self.val_set: PoleImages | None = None
        self.data_hash = ""

    def setup(self, stage: str | None = None) -> None:
        if self.train_set is not None:
            return
        from polenet.data.dataset import load_dataset, split_by_source

        hp = self.hparams
        dataset = pooled_dataset([p for p in str(hp.data).split(os.pathsep) if p])
        if hp.get("fold"):
            from polenet.data.dataset import without_fold
            n = len(dataset)
            dataset = without_fold(dataset, hp.fold)
            log.info("fold %s left out: %d of %d images", hp.fold, n - len(dataset), n)
        if hp.val:
            train_items, val_items = list(dataset), list(load_dataset(hp.val))
        else:
            train_items, val_items = (list(s) for s in split_by_source(dataset, hp.val_fraction, hp.seed))
        if hp.limit:
            train_items = train_items[: hp.limit]
            val_items = val_items[: max(1, hp.limit // 4)]
        if not train_items:
            raise InputError(hp.data, "the dataset has no training images")
        self.data_hash = dataset_hash(train_items)
        log.info("training on %d images, validating on %d", len(train_items), len(val_items))
        self.train_set = PoleImages(train_items, hp.max_side, hp.crop_width, seed=hp.seed, augment=hp.augment,
                                    exposure=self.exposure)
        self.val_set = PoleImages(val_items, hp.max_side, exposure=self.exposure)

    def train_dataloader(self) -> DataLoader:
        return DataLoader(self.train_set, batch_size=self.hparams.batch_size, shuffle=True,
                          collate_fn=_collate, num_workers=self.hparams.num_workers,
                          generator=torch.Generator().manual_seed(self.hparams.seed))

    def val_dataloader(self) -> DataLoader:
        return DataLoader(self.val_set, batch_size=self.hparams.batch_size, shuffle=False,
                          collate_fn=_collate, num_workers=self.hparams.num_workers)

    def pole_hue_samples(self, max_pixels: int = 200_000) -> np.ndarray:
        """Hue (radians, 0..2π) of labelled pole pixels in the training set, for the 2014 statistical fit."""
        from polenet.perception.hsv import rgb_to_hsv_damped

        self.setup()
        rng = np.random.default_rng(self.hparams.seed)
        values = []
        for i in range(len(self.train_set)):
            item = self.train_set.plain(i) if self.train_set.augment is not None else self.train_set[i]
            mask = item["pole_mask"][0] > 0.5
            if not mask.any():
                continue
            hsv = rgb_to_hsv_damped(item["image"][None])[0]
            values.append(hsv[0][mask].numpy())
        if not values:
            raise InputError(self.hparams.data, "no labelled pole pixels to fit the hue statistics on")
        h = np.concatenate(values)
        if h.size > max_pixels:
            h = rng.choice(h, max_pixels, replace=False)
        return h
