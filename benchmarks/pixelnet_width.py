"""What a PixelNet of each hidden width costs in onnxruntime: ms per stereo pair, the network alone.

Each width's :class:`polenet.perception.pixelnet.PixelNet` (random weights: the time does not depend on
them) is exported to ONNX and run in onnxruntime with the runtime's session options
(:func:`polenet.runtime.model.session_options`) on a stereo pair as one batch of 2, at the size
``stereo-fast`` runs it (a 768x494 pair halved: 384x247, stride 1). Interleaved rounds, medians::

    python benchmarks/pixelnet_width.py --widths 12,10,8,6 --runs 15
"""
from __future__ import annotations

import argparse
import io
import time

import numpy as np
import torch

from polenet.perception.pixelnet import PixelNet


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--widths", default="12,10,8,6")
    ap.add_argument("--dilations", default="1,2,4,8,16")
    ap.add_argument("--size", default="384x247", help="WxH the network runs at")
    ap.add_argument("--runs", type=int, default=15, help="timed rounds (each runs every width once)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--all-optimisations", action="store_true",
                    help="ORT_ENABLE_ALL (NCHWc layouts) instead of the runtime's ORT_ENABLE_EXTENDED")
    args = ap.parse_args()
    import onnxruntime as ort

    from polenet.runtime.model import session_options

    w, h = (int(v) for v in args.size.split("x"))
    dil = tuple(int(d) for d in args.dilations.split(","))
    x = torch.rand(2, 3, h, w)
    sessions = {}
    for c in (int(v) for v in args.widths.split(",")):
        torch.manual_seed(c)
        net = PixelNet(channels=c, dilations=dil, stride=1).eval()
        buf = io.BytesIO()
        torch.onnx.export(net, (x,), buf, input_names=["image"], output_names=["logit"],
                          dynamic_axes={"image": {2: "h", 3: "w"}}, dynamo=False)
        opts = session_options(args.threads)
        if args.all_optimisations:
            opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        sessions[c] = ort.InferenceSession(buf.getvalue(), opts, providers=["CPUExecutionProvider"])
    feed = {"image": x.numpy()}
    for s in sessions.values():
        for _ in range(3):
            s.run(None, feed)
    times = {c: [] for c in sessions}
    for _ in range(args.runs):
        for c, s in sessions.items():
            t = time.perf_counter()
            s.run(None, feed)
            times[c].append(1e3 * (time.perf_counter() - t))
    macs = {c: (5 * c * 9 + (len(dil) - 1) * c * c * 9 + c) for c in sessions}
    level = "ORT_ENABLE_ALL" if args.all_optimisations else "the runtime's options"
    print(f"PixelNet alone, dilations {dil}, a {w}x{h} pair as batch 2, {args.threads} threads, {level}, "
          f"{args.runs} interleaved rounds")
    print(f"{'channels':>8} {'ms/pair':>8} {'p90':>8} {'MAC/px':>7}")
    for c in sessions:
        print(f"{c:>8} {np.median(times[c]):8.2f} {np.percentile(times[c], 90):8.2f} {macs[c]:>7}")


if __name__ == "__main__":
    main()
