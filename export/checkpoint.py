"""Load a :class:`PolePerception` from what training leaves behind, or from a config file.

- A Lightning checkpoint (``.ckpt``), loaded with ``torch.load(..., weights_only=True)``: the network's
  ``state_dict`` under ``checkpoint["state_dict"]`` with the prefix ``net.``; its config under
  ``checkpoint["polenet"]["net_config"]`` (written by ``PoleLitModule.on_save_checkpoint``) or, failing
  that, ``checkpoint["hyper_parameters"]["net_config"]``; the decision threshold and the data hash
  under ``checkpoint["polenet"]``.
- A YAML or JSON perception config (the keys of :data:`polenet.perception.model.DEFAULT_CONFIG`,
  optionally nested under ``net_config`` or ``perception``): the hand-tuned or statistical baselines.
- The name ``hand-tuned``: :meth:`PolePerception.hand_tuned`.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

from polenet.errors import InputError
from polenet.perception.model import PolePerception

__all__ = ["load_perception"]


def _config_from_file(path: Path) -> dict:
    import yaml

    try:
        text = path.read_text(encoding="utf-8")
        data = json.loads(text) if path.suffix.lower() == ".json" else yaml.safe_load(text)
    except (OSError, UnicodeDecodeError, ValueError, yaml.YAMLError) as exc:
        where = getattr(exc, "problem_mark", None)
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        at = f", line {where.line + 1} column {where.column + 1}" if where is not None else ""
        raise InputError(path, f"not a readable YAML/JSON perception config ({first}{at})") from None
    if not isinstance(data, dict):
        raise InputError(path, f"a perception config must be a mapping, got {type(data).__name__}")
    for key in ("net_config", "perception"):
        if isinstance(data.get(key), dict):
            data = data[key]
    return data


def load_perception(source: str | os.PathLike) -> tuple[PolePerception, dict]:
    """Build the network from a checkpoint, a config file or ``"hand-tuned"``.

    Returns:
        the network (eval mode) and the metadata to store with its export (``model_name``,
        ``training_config``, ``data_hash``, ``source``).
    """
    if str(source) == "hand-tuned":
        return PolePerception.hand_tuned().eval(), {"model_name": "hand-tuned", "source": "hand-tuned"}
    path = Path(source)
    if not path.is_file():
        raise InputError(path, "does not exist" if not path.exists() else "is not a file")
    if path.suffix.lower() in (".yaml", ".yml", ".json"):
        cfg = _config_from_file(path)
        try:
            net = PolePerception.from_config(cfg)
        except (ValueError, TypeError) as exc:
            raise InputError(path, f"bad perception config: {exc}") from None
        return net.eval(), {"model_name": path.stem, "training_config": {"perception_config_file": cfg},
                            "source": path.name}
    import torch

    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for corrupt or foreign files
        raise InputError(path, f"not a readable checkpoint ({type(exc).__name__}: {str(exc).splitlines()[0][:200]})") from None
    if not isinstance(ckpt, dict) or not isinstance(ckpt.get("state_dict"), dict):
        raise InputError(path, "checkpoint has no 'state_dict'")
    extra = ckpt.get("polenet") if isinstance(ckpt.get("polenet"), dict) else {}
    hparams = ckpt.get("hyper_parameters") if isinstance(ckpt.get("hyper_parameters"), dict) else {}
    cfg = extra.get("net_config") or hparams.get("net_config")
    if not isinstance(cfg, dict):
        raise InputError(path, "checkpoint holds no perception config (checkpoint['polenet']['net_config'])")
    state = {k[len("net."):]: v for k, v in ckpt["state_dict"].items() if k.startswith("net.")}
    if not state:
        raise InputError(path, "checkpoint's state_dict has no 'net.' entries (not a polenet training checkpoint)")
    try:
        net = PolePerception.from_config(cfg)
        net.load_state_dict(state, strict=True)
    except (ValueError, RuntimeError, TypeError) as exc:
        raise InputError(path, f"checkpoint does not fit the perception network: {str(exc).splitlines()[0]}") from None
    if "threshold" in extra:
        net.decision_threshold.fill_(float(extra["threshold"]))
    meta = {
        "model_name": path.parent.name or path.stem,
        "training_config": json.loads(json.dumps(hparams, default=str)),
        "data_hash": str(extra.get("data_hash", "")),
        "max_side": extra.get("max_side"),
        "source": path.name,
    }
    if extra.get("exposure") is not None:
        # the input's exposure rule it was trained with: the runtime must apply the same (metadata ``exposure``)
        from polenet.runtime.exposure import Exposure

        try:
            meta["exposure"] = Exposure.from_metadata(extra["exposure"]).to_json()
        except ValueError as exc:
            raise InputError(path, f"checkpoint's exposure rule is unreadable: {exc}") from None
    return net.eval(), meta
