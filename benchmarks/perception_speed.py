"""Per-stage speed of the perception: torch eager vs onnxruntime, ms per 494x768 image.

    .venv/bin/python benchmarks/perception_speed.py [--runs 20] [--threads 2] [--json out.json]

torch: eager, ``torch.no_grad``, hard (inference) forms, ``torch.set_num_threads(threads)``.
onnxruntime: each stage exported alone with the dynamo exporter (opset 18, static 494x768), and the
full pixel graph as ``polenet export`` writes it (dynamic sizes; format 2, the robot's, and
format 1, ``--maps all``), ORT_ENABLE_EXTENDED,
``session.intra_op.allow_spinning = 0``, ``threads`` intra-op threads. Runtime-side NumPy/OpenCV work
(components + top-K + Hu features) and the MLP are timed too. Medians of ``--runs`` runs after 3 warm-ups.
"""
from __future__ import annotations

import argparse
import json
import logging
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn

from polenet.export import export_model
from polenet.export.parity import make_session
from polenet.perception.hsv import hsv_planes
from polenet.perception.model import PolePerception
from polenet.runtime import features as rt

log = logging.getLogger("benchmarks.perception_speed")
H, W = 494, 768


def _median_ms(fn, runs: int) -> float:
    for _ in range(3):
        fn()
    ts = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t) * 1e3)
    return statistics.median(ts)


class _Stage(nn.Module):
    def __init__(self, fn):
        super().__init__()
        self.fn = fn

    def forward(self, x):
        return self.fn(x)


def _scene() -> np.ndarray:
    """A 494x768 BGR street-like image: real photo texture (scikit-image) with a grey pole pasted in."""
    try:
        import skimage.data as skd

        bgr = cv2.resize(cv2.cvtColor(skd.astronaut(), cv2.COLOR_RGB2BGR), (W, H))
    except ImportError:
        bgr = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)
    bgr[:, 360:400] = (150, 128, 115)
    bgr[90:105, 200:560] = (140, 124, 112)
    return bgr


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    for name in ("onnx_ir", "onnxscript", "torch"):
        logging.getLogger(name).setLevel(logging.WARNING)
    torch.set_num_threads(args.threads)

    net = PolePerception.hand_tuned().eval()
    bgr = _scene()
    img = torch.from_numpy(bgr[..., ::-1].astype(np.float32) / 255).permute(2, 0, 1)[None].contiguous()
    with torch.no_grad():
        hsv = net.hsv(img)
        edges = net.edges(hsv[:, 2:3], hard=True)
    stages = {
        "rgb_to_hsv (kornia)": (lambda x: net.hsv(x), img),
        "hsv_planes (exported path)": (lambda x: hsv_planes(x), img),
        "hsv planes + colour window (hard, exported path)": (lambda x: net.colour(hsv_planes(x), hard=True), img),
        "colour window alone (hard)": (lambda x: net.colour(x, hard=True), hsv),
        "soft edges, 8 hysteresis steps (hard)": (lambda v: net.edges(v, hard=True), hsv[:, 2:3]),
        "kornia canny (reference)": (lambda v: __import__("kornia").filters.canny(v, 0.025 * 8, 0.075 * 8)[1], hsv[:, 2:3]),
        f"line stage, both families, {net.lines.n_angles} angles (hard)": (lambda e: net.lines(e, hard=True), edges),
    }
    rows = []
    with tempfile.TemporaryDirectory() as tmp, torch.no_grad():
        for name, (fn, x) in stages.items():
            eager = _median_ms(lambda: fn(x), args.runs)
            path = Path(tmp) / "stage.onnx"
            try:
                torch.onnx.export(_Stage(fn).eval(), (x,), str(path), dynamo=True, opset_version=18,
                                  report=False, verbose=False)
                sess = make_session(path, args.threads)
                feed = {sess.get_inputs()[0].name: x.numpy()}
                ort_ms = _median_ms(lambda: sess.run(None, feed), args.runs)
            except Exception as exc:  # report, do not hide, a stage that does not export
                log.warning("%s: export/run failed: %s", name, exc)
                ort_ms = float("nan")
            rows.append((name, eager, ort_ms))
            log.info("%-45s torch %7.2f ms   onnxruntime %7.2f ms", name, eager, ort_ms)

        # the full pixel stage, as exported by `polenet export` (dynamic shapes, BGR raw input): the
        # robot's graph (format 2, segment_mask only) and the debugging one (format 1, five maps)
        batch = bgr[None].astype(np.float32)
        feed = {"image": batch, "white_level": np.array([255.0], np.float32), "features": np.zeros((0, 10), np.float32)}
        pair = np.concatenate([batch, batch[:, :, ::-1]])
        eager = _median_ms(lambda: net.pixel_forward(img, hard=True, lines=False), args.runs)
        eager_all = _median_ms(lambda: net.pixel_forward(img, hard=True), args.runs)
        for maps, label, torch_ms in (("all", "format 1, five maps", eager_all), ("runtime", "format 2, segment_mask", eager)):
            full = Path(tmp) / f"model-{maps}.onnx"
            export_model(net, full, {}, maps=maps)
            sess = make_session(full, args.threads)
            names = [o.name for o in sess.get_outputs() if o.name != "scores"]
            ort_ms = _median_ms(lambda: sess.run(names, feed), args.runs)
            rows.append((f"full pixel stage (exported graph, {label})", torch_ms, ort_ms))
            log.info("%-45s torch %7.2f ms   onnxruntime %7.2f ms", rows[-1][0], torch_ms, ort_ms)
            ort_pair = _median_ms(lambda: sess.run(names, {**feed, "image": pair}), args.runs)
            rows.append((f"full pixel stage, stereo pair as batch 2 (per pair, {label})", float("nan"), ort_pair))
            log.info("%-45s onnxruntime %7.2f ms per pair", rows[-1][0], ort_pair)

        mask = sess.run(["segment_mask"], feed)[0][0]
        labels, stats = rt.label_top_k(mask, net.top_k, net.min_area)
        t_label = _median_ms(lambda: rt.label_top_k(mask, net.top_k, net.min_area), args.runs)
        t_feat = _median_ms(lambda: rt.segment_features(labels, len(stats), stats), args.runs)
        feats, _ = rt.segment_features(labels, len(stats), stats)
        tiny = {"image": np.zeros((1, 8, 8, 3), np.float32), "white_level": feed["white_level"], "features": feats}
        t_mlp = _median_ms(lambda: sess.run(["scores"], tiny), args.runs)
        with torch.no_grad():
            lab_t, k = net.label_segments(torch.from_numpy(mask)[None, None].float())
            m_t = torch.from_numpy(mask)[None, None].float()
            t_feat_torch = _median_ms(lambda: net.segment_features(m_t, lab_t, k), args.runs)
        rows += [("components + top-K (cv2, runtime)", float("nan"), t_label),
                 (f"Hu features of {len(stats)} segments (torch | NumPy/cv2 runtime)", t_feat_torch, t_feat),
                 ("MLP on the features (ORT scores path)", float("nan"), t_mlp)]
        for r in rows[-3:]:
            log.info("%-45s torch %7.2f ms   runtime %7.2f ms", *r)
    if args.json:
        args.json.write_text(json.dumps([{"stage": n, "torch_ms": e, "onnxruntime_ms": o} for n, e, o in rows], indent=1))
    print("| stage | torch eager ms | onnxruntime / runtime ms |\n|---|---|---|")
    for n, e, o in rows:
        print(f"| {n} | {e:.2f} | {o:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
