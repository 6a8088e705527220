"""``polenet train``: fit the colour bounds and the classifier on a labelled dataset (Lightning)."""
from __future__ import annotations

import argparse
import os


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="train the perception (HSV bounds + Hu-feature MLP) on a labelled dataset",
        description="Fit the HSV colour bounds and the Hu-feature MLP jointly by gradient on a labelled dataset "
        "(COCO annotations.json, YOLO or LabelMe layout). Writes checkpoints, config.yaml and logs into RUN_DIR; "
        "rerunning on a RUN_DIR with checkpoints/last.ckpt resumes. Further options go to LightningCLI, e.g. "
        "--trainer.max_epochs 20, --model.lr 0.02, --trainer.strategy ddp --trainer.devices 2 (see "
        "--print_config and configs/README.md).",
    )
    p.add_argument("--data", required=True, action="append",
                   help="training dataset folder; repeat to train on several (e.g. two synthetic sets, or "
                   "synthetic scenes and photos): their images are pooled, each keeps its own sources")
    p.add_argument("--val", help="validation dataset folder (default: a split of --data by source)")
    p.add_argument("--config", help="experiment config, e.g. configs/joint.yaml")
    p.add_argument("--out", required=True, help="run folder")
    p.set_defaults(func=run, _passthrough=True)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from polenet.errors import InputError

    for d in args.data:
        if not Path(d).is_dir():
            raise InputError(d, "training dataset folder does not exist")
        if os.pathsep in d:
            raise InputError(d, f"a dataset folder name with {os.pathsep!r} cannot be given (it separates folders)")
    if args.val and not Path(args.val).is_dir():
        raise InputError(args.val, "validation dataset folder does not exist")
    if args.config and not Path(args.config).is_file():
        raise InputError(args.config, "config file does not exist")
    if args.config:
        import yaml

        try:
            doc = yaml.safe_load(Path(args.config).read_text(encoding="utf-8"))
        except (yaml.YAMLError, ValueError) as exc:  # ValueError: not UTF-8, an int of > 4300 digits
            raise InputError(args.config, f"not valid YAML ({str(exc).splitlines()[0]})") from None
        if not isinstance(doc, dict):
            raise InputError(args.config, "a training config must be a YAML mapping (trainer:, model:, data:)")
    # read the labels before Lightning starts: a bad dataset is one line here, not an error after its log
    from polenet.data.dataset import load_dataset

    for d in args.data:
        load_dataset(d)
    if args.val:
        load_dataset(args.val)
    from polenet.train.cli import run_training

    run_training(os.pathsep.join(args.data), args.val, args.config, args.out, list(getattr(args, "extra", [])))
    print(f"run written to {args.out} (checkpoints in {Path(args.out) / 'checkpoints'})")
    return 0
