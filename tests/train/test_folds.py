"""``data.fold`` (PoleDataModule, refit_classifier --fold): a fold's photos are left out of training and validation."""
from __future__ import annotations

from pathlib import Path

import pytest

from polenet.errors import InputError

pytest.importorskip("torch")
FIX = Path(__file__).parents[1] / "data" / "fixtures" / "yolo"


def test_a_fold_is_left_out_of_both_splits_and_a_bad_fold_is_one_clear_error():
    from polenet.data.dataset import fold_of, source_id
    from polenet.train.datamodule import PoleDataModule

    seen = []
    for k in (0, 1):
        dm = PoleDataModule(data=str(FIX), fold=f"{k}/2", val_fraction=0.0, max_side=64, crop_width=None)
        dm.setup()
        paths = [p for p, _ in dm.train_set.items] + [p for p, _ in dm.val_set.items]
        assert paths and all(fold_of(source_id(p.name), 2) != k for p in paths)
        seen.append({p.name for p in paths})
    assert not seen[0] & seen[1] and len(seen[0] | seen[1]) == 4  # the fixture's 4 photos, each in one fold
    with pytest.raises(InputError, match="data.fold"):
        PoleDataModule(data=str(FIX), fold="2/2")
