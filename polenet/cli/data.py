"""``polenet data``: make synthetic labelled stereo pairs, and inspect labelled datasets.

    polenet data synth OUT --count N --seed S [--calib calib.yaml] [--workers W] [--bit-depth 8|16]
                           [--spec mexican-concrete|japanese-concrete|FILE]
    polenet data stats DIR [--json] [--no-area] [--values]
    polenet data show DIR --out OUT_DIR [--limit N]
"""
from __future__ import annotations

import argparse
import json
import os


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("data", help="make synthetic stereo data; inspect labelled datasets",
                              description="Synthetic labelled stereo pairs (COCO + 3D truth), and dataset tools.")
    sub = p.add_subparsers(dest="data_command", metavar="ACTION")

    s = sub.add_parser("synth", help="render synthetic labelled stereo pairs")
    s.add_argument("out", help="dataset folder to write")
    s.add_argument("--count", type=int, default=10, help="number of stereo pairs (default 10)")
    s.add_argument("--seed", type=int, default=0, help="dataset seed (default 0)")
    s.add_argument("--calib", help="calib.yaml of the rig to render (default: a random rig drawn from the seed)")
    s.add_argument("--vary-rig", action="store_true", help="a different random rig per scene (scene_*/calib.yaml)")
    s.add_argument("--size", default="768x494", help="image size WxH of a random rig (default 768x494)")
    s.add_argument("--workers", type=int, default=max(1, min(4, (os.cpu_count() or 2) - 1)),
                   help="worker processes")
    s.add_argument("--bit-depth", type=int, choices=(8, 16), default=8,
                   help="8-bit PNG, or 16-bit PNG holding 10-bit raw values")
    s.add_argument("--spec", default=None, help="pole spec: mexican-concrete, japanese-concrete or a YAML file")
    s.add_argument("--distance", default=None, metavar="LO-HI",
                   help="horizontal distance camera -> pole base in metres (default 2-15; e.g. 2-5, the robot's "
                   "working range, for a close-range test set)")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.set_defaults(func=_synth)

    st = sub.add_parser("stats", help="counts per class, image sizes, label coverage")
    st.add_argument("dir", help="dataset (COCO folder or .json, YOLO folder, LabelMe folder)")
    st.add_argument("--json", action="store_true", help="print JSON")
    st.add_argument("--no-area", action="store_true", help="skip decoding masks (faster)")
    st.add_argument("--values", action="store_true",
                    help="also read the images: 5/50/95 %% percentiles of HSV V per class")
    st.set_defaults(func=_stats)

    sh = sub.add_parser("show", help="write label overlays as PNG")
    sh.add_argument("dir", help="dataset")
    sh.add_argument("--out", required=True, help="folder for the overlay PNGs")
    sh.add_argument("--limit", type=int, default=20, help="at most this many images (0 = all; default 20)")
    sh.set_defaults(func=_show)

    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _synth(args) -> int:
    from polenet.cli.main import UsageError
    from polenet.data.synth.generate import generate_dataset
    from polenet.spec import load_spec
    from polenet.stereo.rig import StereoRig

    if args.count < 1:
        raise UsageError("--count must be at least 1")
    if args.workers < 1:
        raise UsageError("--workers must be at least 1")
    try:
        w, h = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        raise UsageError(f"--size must be WxH, got {args.size!r}") from None
    options = None
    if args.distance is not None:
        from polenet.data.synth.scene import SceneOptions

        try:
            lo, hi = (float(v) for v in args.distance.split("-"))
        except ValueError:
            raise UsageError(f"--distance must be LO-HI in metres, got {args.distance!r}") from None
        if not 0.5 <= lo < hi <= 100.0:
            raise UsageError(f"--distance must satisfy 0.5 <= LO < HI <= 100, got {args.distance!r}")
        options = SceneOptions(distance_m=(lo, hi))
    rig = StereoRig.load(args.calib) if args.calib else None
    spec = load_spec(args.spec)
    r = generate_dataset(args.out, args.count, seed=args.seed, rig=rig, spec=spec, workers=args.workers,
                         bit_depth=args.bit_depth, options=options, vary_rig=args.vary_rig and rig is None,
                         image_size=(w, h), progress=not args.no_progress)
    print(f"{args.out}: {r['pairs']} pairs in {r['seconds']:.1f} s with {args.workers} workers "
          f"({r['seconds_per_pair']:.2f} s, {r['cpu_seconds_per_pair']:.2f} CPU s per pair in a worker)")
    return 0


def _stats(args) -> int:
    from polenet.data.dataset import load_dataset
    from polenet.data.stats import dataset_stats, format_stats

    s = dataset_stats(load_dataset(args.dir), area=not args.no_area, values=args.values)
    print(json.dumps(s, indent=1) if args.json else format_stats(s))
    return 0


def _show(args) -> int:
    from polenet.data.dataset import load_dataset
    from polenet.data.show import show_dataset

    files = show_dataset(load_dataset(args.dir), args.out, limit=args.limit or None)
    print(f"{len(files)} overlays in {args.out}")
    return 0
