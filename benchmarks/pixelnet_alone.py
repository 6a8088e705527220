"""PixelNet alone on a labelled dataset: train N steps, report pixel IoU / precision / recall held out.

How good the per-pixel front end gets on its own, and how the pixel loss shapes its mask (the
stereo scenes: 768 px images, 320 px wide crops as `configs/stereo.yaml` trains)::

    python benchmarks/pixelnet_alone.py datasets/synth-train2 datasets/synth-test --steps 1500
        # balance 0.5: IoU 0.270 at logit 0 (P 0.280 R 0.882), best 0.433 at logit 3 (663 s, 1 thread)
    python benchmarks/pixelnet_alone.py datasets/synth-train2 datasets/synth-test --steps 1500 --balance 0.2 --dice 1
        # IoU 0.404 at logit 0 (P 0.489 R 0.700), best 0.442 at logit 2
    ... --balance 0.2 --dice 1 --channels 24 --stride 4      # best 0.428 at logit 2 (618 s)

The loss is the training's (:func:`polenet.train.module.pixel_loss`); Adam with a one-cycle schedule.
"""
import argparse
import time

import torch

from polenet.perception.pixelnet import PixelNet
from polenet.train.datamodule import PoleDataModule
from polenet.train.module import pixel_loss

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("train")
ap.add_argument("valid")
ap.add_argument("--max-side", type=int, default=768)
ap.add_argument("--crop", type=int, default=320, help="training crop width (0: whole images)")
ap.add_argument("--steps", type=int, default=500)
ap.add_argument("--channels", type=int, default=12)
ap.add_argument("--dil", default="1,2,4,8,16")
ap.add_argument("--stride", type=int, default=2)
ap.add_argument("--lr", type=float, default=0.01)
ap.add_argument("--balance", type=float, default=0.5, help="weight share of pole pixels")
ap.add_argument("--dice", type=float, default=0.0, help="weight of the soft Dice term")
ap.add_argument("--batch", type=int, default=4)
ap.add_argument("--threads", type=int, default=1)
a = ap.parse_args()
torch.manual_seed(0)
torch.set_num_threads(a.threads)
dm = PoleDataModule(data=a.train, max_side=a.max_side, crop_width=a.crop or None, batch_size=a.batch,
                    val_fraction=0.0001, seed=0)
dm.setup("fit")
vm = PoleDataModule(data=a.valid, max_side=a.max_side, crop_width=None, batch_size=4, val_fraction=0.0001, seed=0)
vm.setup("fit")
net = PixelNet(a.channels, tuple(int(x) for x in a.dil.split(",")), a.stride)
opt = torch.optim.Adam(net.parameters(), lr=a.lr)
sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=a.lr, total_steps=a.steps, pct_start=0.1)
step, t0 = 0, time.time()
while step < a.steps:
    for b in dm.train_dataloader():
        loss = pixel_loss(net(b["image"]), b["pole_mask"], b["valid"], a.balance, a.dice, logits=True)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        step += 1
        if step % 100 == 0:
            print(step, "%.4f" % float(loss), "%.0fs" % (time.time() - t0), flush=True)
        if step >= a.steps:
            break
net.eval()
res = {}
with torch.no_grad():
    lg, ts = [], []
    for b in vm.train_dataloader():
        m = b["valid"] > 0
        lg.append(net(b["image"])[m])
        ts.append(b["pole_mask"][m] > 0.5)
    lg, ts = torch.cat(lg), torch.cat(ts)
    for thr in (-1, 0, 1, 2, 3):
        p = lg > thr
        tp, fp, fn = (p & ts).sum().item(), (p & ~ts).sum().item(), (~p & ts).sum().item()
        res[thr] = "IoU %.3f P %.3f R %.3f" % (tp / max(tp + fp + fn, 1), tp / max(tp + fp, 1), tp / max(tp + fn, 1))
print(f"channels {a.channels} dilations {a.dil} stride {a.stride} steps {a.steps} balance {a.balance} dice {a.dice}:")
for thr, r in res.items():
    print(f"  logit > {thr}: {r}")
print(f"({time.time() - t0:.0f} s)")
