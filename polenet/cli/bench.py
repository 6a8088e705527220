"""``polenet bench speed`` and ``polenet bench matching``: the benchmarks, one command each."""
from __future__ import annotations

import json


def register(subparsers) -> None:
    p = subparsers.add_parser("bench", help="benchmarks: runtime speed against the plain-OpenCV peer; "
                              "stereo matching on Middlebury",
                              description="Benchmarks that print a table and write JSON.")
    sub = p.add_subparsers(dest="bench", metavar="BENCH")
    s = sub.add_parser("speed", help="ms per stereo pair, per stage and end to end, and peak memory: "
                       "polenet's Detector beside the plain-OpenCV seed pipeline",
                       description="Median ms per stereo pair (end to end and per stage) and peak memory "
                       "(tracemalloc and ru_maxrss), each contender in its own process. Targets: polenet within "
                       "1.5x of the OpenCV peer and >= 30 pairs/s.")
    s.add_argument("--model", action="append", default=None, metavar="M",
                   help="contender to time beside the peer (ONNX file or shipped model; repeatable; default stereo)")
    s.add_argument("--dataset", default=None,
                   help="labelled stereo dataset whose pairs (and calib.yaml) to time; default: a built-in 768x494 pair")
    s.add_argument("--limit", type=int, default=20, help="pairs taken from --dataset (default 20)")
    s.add_argument("--repeats", type=int, default=50, help="timed runs per contender (default 50)")
    s.add_argument("--warmup", type=int, default=3, help="untimed runs first (default 3)")
    s.add_argument("--cores", type=int, default=2, help="pin each contender to this many cores (default 2; 0: no pin)")
    s.add_argument("--json", default="speed.json", help="where to write the results (default speed.json)")
    s.set_defaults(func=run_speed)
    m = sub.add_parser("matching", help="polenet.stereo.match_points on Middlebury beside SGBM and plain NCC "
                       "(polenet.stereo.middlebury_bench, also benchmarks/middlebury_matching.py)")
    m.add_argument("data_dir", help="folder of Middlebury scenes (e.g. ../shared/data/middlebury)")
    m.add_argument("--points", type=int, default=2000)
    m.add_argument("--seed", type=int, default=0)
    m.add_argument("--texture", type=float, default=4.0)
    m.add_argument("--json", default="middlebury_matching.json")
    m.set_defaults(func=run_matching)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def run_speed(args) -> int:
    from polenet.atomic import write_text_atomic
    from polenet.cli.main import UsageError
    from polenet.evaluate.speed import PEER, format_table, run_speed as bench

    for name, v in (("--repeats", args.repeats), ("--limit", args.limit)):
        if v <= 0:
            raise UsageError(f"{name} must be positive, got {v}")
    if args.warmup < 0 or args.cores < 0:
        raise UsageError("--warmup and --cores must be >= 0")
    contenders = [m for m in (args.model or ["stereo"]) if m != PEER] + [PEER]
    doc = bench(contenders, dataset=args.dataset, limit=args.limit, repeats=args.repeats, warmup=args.warmup,
                cores=args.cores or None)
    print(format_table(doc))
    write_text_atomic(args.json, json.dumps(doc, indent=1))
    print(f"written: {args.json}")
    return 0 if all("error" not in r for r in doc["contenders"]) else 1


def run_matching(args) -> int:
    from polenet.stereo.middlebury_bench import main as bench_main

    argv = [str(args.data_dir), "--points", str(args.points), "--seed", str(args.seed), "--texture",
            str(args.texture), "--json", str(args.json)]
    return int(bench_main(argv))
