"""``polenet evaluate DATASET [--model M ...] [--out-dir REPORT]``: score models on a labelled dataset."""
from __future__ import annotations

import argparse
import shlex


def _bins(text: str) -> list[tuple[float, float]]:
    """``2-5,5-10,10-15`` -> [(2, 5), (5, 10), (10, 15)]."""
    out = []
    for part in text.split(","):
        try:
            a, b = part.split("-")
            out.append((float(a), float(b)))
        except ValueError:
            raise argparse.ArgumentTypeError(f"distance bins must look like 2-5,5-10,10-15; got {part!r}") from None
    return out


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "evaluate",
        help="score models on a labelled dataset: precision, recall, AP, confusion matrix, 3D errors, plots",
        description="Run each model through polenet's Detector on a labelled dataset (COCO stereo scenes with "
        "truth.json, or YOLO / COCO / LabelMe photos), print precision, recall, AP50 and the confusion matrix, "
        "and write report.md, report.json and the plots to --out-dir. The headline AP is COCO's 101-point "
        "interpolated AP50 on pole boxes.",
    )
    p.add_argument("dataset", help="labelled dataset folder (annotations.json, or images/ + labels/)")
    p.add_argument("--model", action="append", default=None, metavar="M",
                   help="ONNX file, a shipped model (stereo, stereo-fast, photos, hand-tuned) or opencv-peer (the plain-OpenCV "
                   "seed pipeline); repeat to compare (default: stereo)")
    p.add_argument("--out-dir", default="report", help="where report.md, report.json and the plots go (default: report)")
    p.add_argument("--limit", type=int, default=None, metavar="N", help="evaluate the first N images only")
    p.add_argument("--iou", choices=("box", "mask"), default="box", help="IoU of boxes (default) or of masks")
    p.add_argument("--no-axis-rule", action="store_true",
                   help="match by IoU alone, also in stereo scenes with 3D truth")
    p.add_argument("--no-merge", action="store_true",
                   help="do not join the collinear fragments of accepted segments (the detector's default joins "
                   "them when the model accepts the union; see docs/perception.md)")
    p.add_argument("--threshold", type=float, default=None, metavar="T",
                   help="decision threshold for every polenet model instead of its own (e.g. to compare models "
                   "at one operating point, or to choose one on a validation set); not the OpenCV peer's. A model's "
                   "stored stereo verification (segments down to its verify threshold whose 3D confirms a pole) is "
                   "then off unless --verify-threshold is given too")
    p.add_argument("--verify-threshold", type=float, default=None, metavar="T",
                   help="stereo verification threshold for every polenet model instead of its own (--verify-threshold "
                   "1 turns it off)")
    p.add_argument("--no-stereo-score", action="store_true",
                   help="score stereo candidates by their left segment alone, not by a model's stored stereo score "
                   "(both cameras' classifiers and the pair's 3D; docs/evaluation.md, session 8)")
    p.add_argument("--bins", type=_bins, default=None, metavar="2-5,5-10,10-15",
                   help="distance bins in metres (default 2-5,5-10,10-15)")
    p.add_argument("--worst", type=int, default=12, metavar="K", help="images in each worst-case grid (default 12)")
    p.add_argument("--pole-spec", default=None, metavar="SPEC",
                   help="pole-spec.yaml or a shipped spec name (japanese-concrete, mexican-concrete) the detector "
                        "gates and measures with (default: the dataset's own pole-spec.yaml, which polenet data synth "
                        "writes, else the default spec)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    from polenet.cli.main import UsageError
    from polenet.evaluate import metrics as M
    from polenet.evaluate.run import evaluate_dataset

    if args.limit is not None and args.limit <= 0:
        raise UsageError(f"--limit must be positive, got {args.limit}")
    for flag, value in (("--threshold", args.threshold), ("--verify-threshold", args.verify_threshold)):
        if value is not None and not 0.0 <= value <= 1.0:
            raise UsageError(f"{flag} must be in [0, 1], got {value}")
    if args.worst < 0:
        raise UsageError(f"--worst must be >= 0, got {args.worst}")
    try:
        bins = M.check_bins(args.bins) if args.bins else M.DEFAULT_DISTANCE_BINS
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    models = args.model or ["stereo"]
    command = ("polenet evaluate " + shlex.quote(args.dataset) + "".join(f" --model {shlex.quote(m)}" for m in models)
               + f" --out-dir {shlex.quote(args.out_dir)}" + (f" --limit {args.limit}" if args.limit else "")
               + (" --iou mask" if args.iou == "mask" else "") + (" --no-axis-rule" if args.no_axis_rule else "") + (" --no-merge" if args.no_merge else "")
               + (f" --threshold {args.threshold:g}" if args.threshold is not None else "")
               + (f" --verify-threshold {args.verify_threshold:g}" if args.verify_threshold is not None else "")
               + (" --no-stereo-score" if args.no_stereo_score else "")
               + (f" --pole-spec {shlex.quote(args.pole_spec)}" if args.pole_spec else ""))
    report = evaluate_dataset(args.dataset, models, args.out_dir, limit=args.limit, bins=bins, iou=args.iou,
                              axis_rule=not args.no_axis_rule, worst=args.worst, progress=not args.no_progress,
                              command=command, merge=not args.no_merge, threshold=args.threshold,
                              verify_threshold=args.verify_threshold, stereo_score=not args.no_stereo_score,
                              spec=args.pole_spec if args.pole_spec else "dataset")
    print(format_summary(report))
    print(f"report: {args.out_dir}/report.md (figures and report.json beside it)")
    return 0


def _n(v, digits=3) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def format_summary(report: dict) -> str:
    """The table ``polenet evaluate`` prints: per model P, R, F1, AP50 and the confusion matrix."""
    ds = report["dataset"]
    lines = [f"{ds['name']}: {ds['images']} images, " + ("stereo pairs" if ds["pairs"] else "single photos")
             + (f", {ds['with_truth']} with 3D truth" if ds.get("with_truth") else "")]
    head = f"{'model':<22}{'P':>7}{'R':>7}{'F1':>7}{'AP50':>7}{'VOC':>7}   confusion: pole det/rej, not-pole det/rej"
    lines.append(head)
    for s in report["models"]:
        d, c = s["detection"], s["confusion"]["counts"]
        lines.append(f"{s['model'][:21]:<22}{_n(d['precision']):>7}{_n(d['recall']):>7}{_n(d['f1']):>7}"
                     f"{_n(s['ap50_coco']):>7}{_n(s['ap50_voc']):>7}   "
                     f"{c['pole']['detected']}/{c['pole']['rejected']}, {c['not_pole']['detected']}/{c['not_pole']['rejected']}"
                     + (f"   ({s['images_failed']} images failed)" if s["images_failed"] else ""))
    lines.append("AP50 = COCO 101-point interpolated AP at box IoU 0.5 (headline); VOC = all-points AP50")
    return "\n".join(lines)
