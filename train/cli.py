"""``polenet train``: LightningCLI over :class:`PoleLitModule` and :class:`PoleDataModule`.

``polenet train --data D [--val V] [--config configs/NAME.yaml] --out RUN_DIR [--trainer.* ...]``

Every class argument can be set from the YAML config or the command line (``--model.lr 0.02``,
``--trainer.max_epochs 20``, ``--trainer.strategy ddp --trainer.devices 2``); ``--print_config``
shows the resolved config. The run folder gets ``checkpoints/`` (``last.ckpt`` and the best by
validation F1, written atomically), ``config.yaml`` and CSV + TensorBoard logs. Running the same
command again on a folder that has ``checkpoints/last.ckpt`` resumes from it.
"""
from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import torch
from lightning.fabric.utilities.types import _PATH
from lightning.pytorch.cli import LightningCLI
from lightning.pytorch.plugins.io import TorchCheckpointIO

from polenet.atomic import atomic_path

log = logging.getLogger(__name__)


class AtomicCheckpointIO(TorchCheckpointIO):
    """``torch.save`` to a temporary file beside the target, then rename: a killed run never leaves a
    half-written checkpoint where a good one was."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path: _PATH, storage_options: Any | None = None) -> None:
        with atomic_path(path, suffix=".ckpt") as tmp:
            torch.save(checkpoint, tmp)

    def load_checkpoint(self, path: _PATH, map_location: Any | None = None, weights_only: bool | None = None) -> dict:
        return torch.load(path, map_location=map_location or "cpu", weights_only=True)


class PoleCLI(LightningCLI):
    def add_arguments_to_parser(self, parser) -> None:
        parser.add_argument("--out", required=True, help="run folder: checkpoints, logs, config")
        parser.link_arguments("out", "trainer.default_root_dir")

    def before_fit(self) -> None:
        # tell the module that the checkpoint will overwrite its weights: skip the start-up fitting
        # (front-end pre-training, normaliser), which setup() would otherwise redo before the restore
        self.model._resuming = bool(self.config[self.subcommand].get("ckpt_path"))

    def instantiate_trainer(self, **kwargs):
        # Objects that need the run folder (checkpointing, loggers, atomic checkpoint IO) are added here,
        # not in trainer_defaults, so that config.yaml stays a plain file that reruns the experiment.
        from lightning.pytorch.callbacks import ModelCheckpoint
        from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger

        out = self.config[self.subcommand]["out"]
        trainer_cfg = self.config[self.subcommand]["trainer"]
        kwargs.setdefault("plugins", [AtomicCheckpointIO()])
        if trainer_cfg.get("logger") in (None, True):
            kwargs["logger"] = [CSVLogger(out, name="logs"), TensorBoardLogger(out, name="tb")]
        ckpt_dir = str(Path(out) / "checkpoints")
        # last.ckpt after every epoch (what a resume starts from), and the best by validation F1;
        # one callback cannot do both: with a monitor, save_last only follows improvements
        last = ModelCheckpoint(dirpath=ckpt_dir, filename="epoch-{epoch:02d}", monitor=None, save_top_k=1,
                               save_last=True, enable_version_counter=False)
        best = ModelCheckpoint(dirpath=ckpt_dir, filename="best-{epoch:02d}", monitor="val/segment_f1",
                               mode="max", save_top_k=1)
        callbacks = self._get(self.config_init, "trainer", default={}).get("callbacks") or []
        kwargs["callbacks"] = (callbacks if isinstance(callbacks, list) else [callbacks]) + [last, best]
        return super().instantiate_trainer(**kwargs)


def build_args(data: str, val: str | None, config: str | None, out: str, rest: list[str]) -> list[str]:
    """The LightningCLI argument list for one ``polenet train`` call (resuming when the run has a last.ckpt)."""
    args = ["fit"]
    if config:
        args += ["--config", config]
    args += ["--data.data", data, "--out", out]
    if val:
        args += ["--data.val", val]
    last = Path(out) / "checkpoints" / "last.ckpt"
    if last.is_file() and "--ckpt_path" not in rest:
        log.warning("resuming from %s", last)
        args += ["--ckpt_path", str(last)]
    return args + list(rest)


def run_training(data: str, val: str | None, config: str | None, out: str, rest: list[str]) -> PoleCLI:
    """Train (or resume) and return the CLI object (``cli.trainer``, ``cli.model``)."""
    from polenet.train.datamodule import PoleDataModule
    from polenet.train.module import PoleLitModule

    import warnings

    # polenet's own parser has read sys.argv and hands LightningCLI the rest as `args`
    warnings.filterwarnings("ignore", message="LightningCLI's args parameter is intended")
    # Lightning 2.6's own use of a torch API it deprecated: nothing a user can act on
    warnings.filterwarnings("ignore", message=r"`isinstance\(treespec, LeafSpec\)` is deprecated")
    os.makedirs(out, exist_ok=True)
    # Lightning gives its loggers their own INFO handler ("GPU available: False", "Restored all
    # states", ...): follow polenet's level instead (-v shows them), so that an error is one line
    level = logging.getLogger().getEffectiveLevel()
    for name in ("lightning.pytorch", "lightning.fabric", "lightning_fabric", "pytorch_lightning"):
        logging.getLogger(name).setLevel(level)
    trainer_defaults = {
        "accelerator": "cpu",
        "deterministic": True,
        "enable_model_summary": False,
        "log_every_n_steps": 5,
    }
    return PoleCLI(
        PoleLitModule,
        PoleDataModule,
        args=build_args(data, val, config, out, rest),
        trainer_defaults=trainer_defaults,
        seed_everything_default=0,
        save_config_kwargs={"overwrite": True},
        parser_kwargs={"fit": {"default_env": False}},
    )
