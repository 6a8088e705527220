"""A ranker's last step: each reported box re-scored from the boxes around it (metadata ``ranker.rescore``).

The proposal ranker scores each box from its own patch and features, and its suppression (greedy or soft NMS)
decays boxes by their IoU with better ones. What neither sees is the rest of the photo's boxes: a fragment lying
inside a confident pole, a box that covers a better one, a box far below the photo's best. This stage is a small
MLP (tanh hidden units, sigmoid out; several joined as the mean of their probabilities) over
:func:`context_features`, the box's own score beside its relations to the higher-scored boxes of the same image
(IoU, containment both ways, their score gaps) and its shape. It reads the boxes and scores alone, so it is
fitted from an evaluation report (``python -m polenet.train.fit_rescorer``) on photos the rankers never saw,
and it is scale-free (every geometric feature a ratio). NumPy only.
"""
from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

__all__ = ["FEATURES", "Rescorer", "context_features"]

#: the features of :func:`context_features`, in order
FEATURES = (
    "logit",             # the box's own score's logit
    "iou_max",           # its highest IoU with a higher-scored box
    "inside_max",        # the largest fraction of it that lies inside one higher-scored box
    "covers_max",        # the largest fraction of one higher-scored box that lies inside it
    "gap_iou",           # logit gap to the higher box of highest IoU (0 where none overlaps)
    "gap_inside",        # ... to the higher box it lies most inside
    "gap_covers",        # ... to the higher box it covers most
    "log_overlapping",   # log(1 + higher-scored boxes it overlaps at IoU > 0.1)
    "log_rank",          # log(1 + its rank in the image)
    "log_aspect",        # log(height / width)
    "log_height",        # log(height / image height)
    "log_width",         # log(width / image width)
    "gap_best",          # logit gap to the image's best box
    "log_confident",     # log(1 + the image's boxes above 0.1)
)


def _logit(p: np.ndarray) -> np.ndarray:
    p = np.clip(np.asarray(p, np.float64), 1e-6, 1.0 - 1e-6)
    return np.log(p / (1.0 - p))


def context_features(scores: np.ndarray, boxes: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``(n, len(FEATURES))`` features of one image's ``n`` scored boxes (``(n, 4)`` x0, y0, x1, y1 in an image
    of ``size`` (w, h)); a box's relations are to the boxes that score higher (ties: the earlier one)."""
    s = np.asarray(scores, np.float64).reshape(-1)
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    n = s.size
    if n == 0:
        return np.zeros((0, len(FEATURES)))
    w, h = float(size[0]), float(size[1])
    lg = _logit(s)
    bw = np.maximum(b[:, 2] - b[:, 0], 1.0)
    bh = np.maximum(b[:, 3] - b[:, 1], 1.0)
    ix = np.clip(np.minimum(b[:, None, 2], b[None, :, 2]) - np.maximum(b[:, None, 0], b[None, :, 0]), 0, None)
    iy = np.clip(np.minimum(b[:, None, 3], b[None, :, 3]) - np.maximum(b[:, None, 1], b[None, :, 1]), 0, None)
    inter = ix * iy
    area = bw * bh
    iou = inter / np.maximum(area[:, None] + area[None, :] - inter, 1e-9)
    inside = inter / area[:, None]   # [i, j]: the fraction of i inside j
    covers = inter / area[None, :]   # [i, j]: the fraction of j inside i
    order = np.argsort(-s, kind="stable")
    rank = np.empty(n, np.int64)
    rank[order] = np.arange(n)
    higher = rank[None, :] < rank[:, None]  # [i, j]: j scores higher than i

    def most(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        m = np.where(higher, a, -1.0)
        j = m.argmax(axis=1)
        v = m[np.arange(n), j]
        gap = np.where(v > 0, lg[j] - lg, 0.0)
        return np.maximum(v, 0.0), gap

    iou_max, gap_iou = most(iou)
    inside_max, gap_inside = most(inside)
    covers_max, gap_covers = most(covers)
    overlapping = (higher & (iou > 0.1)).sum(axis=1)
    return np.stack([
        lg, iou_max, inside_max, covers_max, gap_iou, gap_inside, gap_covers, np.log1p(overlapping),
        np.log1p(rank), np.log(bh / bw), np.log(bh / h), np.log(bw / w), lg[order[0]] - lg,
        np.full(n, np.log1p(np.count_nonzero(s > 0.1))),
    ], axis=1)


@dataclass(frozen=True, eq=False)
class Rescorer:
    """Members ``(W1 (F, H), b1 (H,), w2 (H,), b2)`` over standardised features (``mean``, ``std``); the new score
    is the mean of their sigmoids. ``features`` must be this runtime's :data:`FEATURES`."""

    features: tuple[str, ...]
    mean: np.ndarray
    std: np.ndarray
    members: tuple[tuple[np.ndarray, np.ndarray, np.ndarray, float], ...]

    def __post_init__(self):
        if tuple(self.features) != FEATURES:
            raise ValueError(f"rescore features {list(self.features)} are not this runtime's {list(FEATURES)}")
        f = len(FEATURES)
        if self.mean.shape != (f,) or self.std.shape != (f,) or not np.all(self.std > 0):
            raise ValueError(f"rescore mean and std must be {f} values (std > 0)")
        if not self.members:
            raise ValueError("rescore needs at least one member")
        for w1, b1, w2, _ in self.members:
            hid = b1.shape[0]
            if w1.shape != (f, hid) or w2.shape != (hid,):
                raise ValueError(f"rescore member shapes {w1.shape}, {b1.shape}, {w2.shape} do not fit {f} features")
        arrays = [self.mean, self.std] + [a for m in self.members for a in m[:3]]
        if not all(np.all(np.isfinite(a)) for a in arrays) or not all(np.isfinite(m[3]) for m in self.members):
            raise ValueError("rescore weights must be finite")

    def __eq__(self, other) -> bool:  # (by value: a Ranker read twice from one file equals itself)
        if not isinstance(other, Rescorer):
            return NotImplemented
        return self.to_dict() == other.to_dict()

    def __hash__(self) -> int:
        return hash(json.dumps(self.to_dict()))

    def __call__(self, scores: np.ndarray, boxes: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        """The re-scored ``scores`` of one image's boxes (same order)."""
        return self.probabilities(context_features(scores, boxes, size))

    def probabilities(self, features: np.ndarray) -> np.ndarray:
        """The members' mean probability on :func:`context_features` rows ``(n, F)``."""
        x = np.asarray(features, np.float64).reshape(-1, len(FEATURES))
        z = (x - self.mean) / self.std
        out = np.zeros(len(x))
        for w1, b1, w2, b2 in self.members:
            out += 0.5 * (1.0 + np.tanh(0.5 * (np.tanh(z @ w1 + b1) @ w2 + b2)))  # (the sigmoid, no overflow)
        return out / len(self.members)

    @classmethod
    def from_metadata(cls, value) -> "Rescorer":
        d = json.loads(value) if isinstance(value, str) else dict(value)
        members = tuple((np.asarray(m["w1"], np.float64), np.asarray(m["b1"], np.float64),
                         np.asarray(m["w2"], np.float64), float(m["b2"])) for m in d["members"])
        return cls(tuple(d["features"]), np.asarray(d["mean"], np.float64), np.asarray(d["std"], np.float64), members)

    def to_dict(self) -> dict:
        return {"features": list(self.features), "mean": self.mean.tolist(), "std": self.std.tolist(),
                "members": [{"w1": w1.tolist(), "b1": b1.tolist(), "w2": w2.tolist(), "b2": float(b2)}
                            for w1, b1, w2, b2 in self.members]}
