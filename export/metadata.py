"""Rewrite an exported model's ``metadata_props`` (onnx alone, no torch): the graph is copied unchanged.

Used by the fits that store runtime parameters beside a trained network (:mod:`polenet.train.fit_fusion`,
:mod:`polenet.train.set_exposure`). The new file is checked (``onnx.checker``) and written atomically.
"""
from __future__ import annotations

import os
from pathlib import Path

from polenet.atomic import atomic_path

__all__ = ["rewrite_metadata"]


def rewrite_metadata(src: str | os.PathLike, out: str | os.PathLike, updates: dict[str, str | None]) -> None:
    """Copy ``src`` to ``out`` with the metadata entries of ``updates`` set (a ``None`` value removes
    the key); every other entry and the graph stay as they are, in their order."""
    import onnx

    model = onnx.load(os.fspath(src))
    keep = [(p.key, p.value) for p in model.metadata_props if p.key not in updates]
    del model.metadata_props[:]
    for k, v in keep + [(k, v) for k, v in updates.items() if v is not None]:
        e = model.metadata_props.add()
        e.key, e.value = k, v
    onnx.checker.check_model(model)
    with atomic_path(Path(out)) as tmp:
        onnx.save_model(model, os.fspath(tmp))
