"""How one stereo pair goes through an exported graph fastest on this machine's cores: one batch of two on two
intra-op threads (what the detector does), the two images run at once on two single-thread runs of one session
(onnxruntime releases the GIL), or the two one after the other on two threads.

    python benchmarks/ort_threads.py stereo-fast
    python benchmarks/ort_threads.py stereo

The built-in 768x494 pair (polenet.evaluate.peer.synthetic_pair), brought to the model's ``max_side`` as the
detector does; 20 interleaved rounds after 3 warm-up runs of each; medians and 10th percentiles in ms.
"""
from __future__ import annotations

import argparse
import time
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
import onnxruntime as ort

from polenet.evaluate.peer import synthetic_pair
from polenet.runtime.model import resolve_model, session_options


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", nargs="?", default="stereo-fast", help="shipped model name or ONNX file")
    ap.add_argument("--rounds", type=int, default=20)
    args = ap.parse_args(argv)
    left, right = synthetic_pair()
    _, path = resolve_model(args.model)
    s2 = ort.InferenceSession(str(path), session_options(2), providers=["CPUExecutionProvider"])
    s1 = ort.InferenceSession(str(path), session_options(1), providers=["CPUExecutionProvider"])
    ms = s2.get_modelmeta().custom_metadata_map.get("max_side")
    h, w = left.shape[:2]
    if ms and max(h, w) > int(ms):
        s = int(ms) / max(h, w)
        size = (round(w * s), round(h * s))
        left, right = (cv2.resize(im, size, interpolation=cv2.INTER_AREA) for im in (left, right))
    nf = next(i.shape[1] for i in s2.get_inputs() if i.name == "features")

    def feeds(ims):
        return {"image": np.stack([i.astype(np.float32) for i in ims]), "white_level": np.array([255], np.float32),
                "features": np.zeros((0, nf), np.float32)}

    both, one_l, one_r = feeds([left, right]), feeds([left]), feeds([right])
    pool = ThreadPoolExecutor(2)

    def parallel():
        a = pool.submit(s1.run, ["segment_mask"], one_l)
        b = pool.submit(s1.run, ["segment_mask"], one_r)
        a.result(), b.result()

    ways = {"batch of 2, 2 threads": lambda: s2.run(["segment_mask"], both),
            "2 x 1 thread at once": parallel,
            "one by one, 2 threads": lambda: (s2.run(["segment_mask"], one_l), s2.run(["segment_mask"], one_r))}
    times = {k: [] for k in ways}
    for f in ways.values():
        for _ in range(3):
            f()
    for _ in range(args.rounds):
        for k, f in ways.items():
            t0 = time.perf_counter()
            f()
            times[k].append(1e3 * (time.perf_counter() - t0))
    print(f"{args.model}: image {left.shape[1]}x{left.shape[0]}, {args.rounds} rounds")
    for k, v in times.items():
        print(f"  {k:24s} median {np.median(v):6.1f} ms   p10 {np.percentile(v, 10):6.1f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
