"""PixelNet alone on labelled photos: train N steps, report pixel IoU / precision / recall on a held-out set.

How good the per-pixel front end can get on its own, without the rest of the pipeline::

    python benchmarks/pixelnet_photos.py ../shared/data/poles-real/train ../shared/data/poles-real/valid \
        --steps 1500                      # 12 channels: IoU 0.29 at logit 2 (about 12 min, 1 thread)

Class-balanced BCE (``--balance`` = the weight share of pole pixels) plus ``--dice`` x soft Dice (the
training's ``train.module.pixel_loss``), Adam with a one-cycle schedule,
images at ``--max-side`` (320), batch 8, one thread.
"""
import sys, time, argparse, numpy as np, torch, torch.nn.functional as F
from polenet.train.datamodule import PoleDataModule
from polenet.perception.pixelnet import PixelNet
from polenet.train.module import pixel_loss
ap = argparse.ArgumentParser(); ap.add_argument("train"); ap.add_argument("valid")
ap.add_argument("--max-side", type=int, default=320); ap.add_argument("--steps", type=int, default=500); ap.add_argument("--channels", type=int, default=12)
ap.add_argument("--dil", default="1,2,4,8,16"); ap.add_argument("--lr", type=float, default=0.01); ap.add_argument("--stride", type=int, default=2)
ap.add_argument("--balance", type=float, default=0.5, help="weight share of pole pixels")
ap.add_argument("--dice", type=float, default=0.0, help="weight of the soft Dice term (train.module.pixel_loss)")
ap.add_argument("--arch", default="dilated", choices=("dilated", "unet", "effnet"))
ap.add_argument("--pretrained", help="arch effnet: ImageNet encoder weights (a name of polenet.perception.pixelnet.BACKBONES or a .pth)"); ap.add_argument("--widths", default="16,32,48,64")
ap.add_argument("--load", help="skip training: a saved state_dict (--save) or a training checkpoint's PixelNet")
ap.add_argument("--no-norm", action="store_true"); ap.add_argument("--threads", type=int, default=1); ap.add_argument("--save", help="write the trained PixelNet's state_dict here")
a = ap.parse_args(); torch.manual_seed(0); torch.set_num_threads(a.threads)
dm = PoleDataModule(data=a.train, max_side=a.max_side, crop_width=None, batch_size=8, val_fraction=0.0001, seed=0); dm.setup("fit")
vm = PoleDataModule(data=a.valid, max_side=a.max_side, crop_width=None, batch_size=8, val_fraction=0.0001, seed=0); vm.setup("fit")
net = PixelNet(a.channels, tuple(int(x) for x in a.dil.split(",")), a.stride, arch=a.arch, widths=tuple(int(x) for x in a.widths.split(",")), norm=not a.no_norm)
if a.pretrained:
    from polenet.perception.pixelnet import load_backbone
    print("backbone tensors loaded:", load_backbone(net, a.pretrained))
opt = torch.optim.Adam(net.parameters(), lr=a.lr)
sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=a.lr, total_steps=a.steps, pct_start=0.1)
step = 0; t0 = time.time()
if a.load:
    sd = torch.load(a.load, map_location="cpu", weights_only=False); sd = sd.get("state_dict", sd)
    pre = "net.pixelnet."; sd = {k[len(pre):]: v for k, v in sd.items() if k.startswith(pre)} or sd
    net.load_state_dict(sd); a.steps = 0
while step < a.steps:
    for b in dm.train_dataloader():
        logit = net(b["image"]); t, v = b["pole_mask"], b["valid"]
        loss = pixel_loss(logit, t, v, balance=a.balance, dice=a.dice, logits=True)
        opt.zero_grad(); loss.backward(); opt.step(); sched.step(); step += 1
        if step % 100 == 0: print(step, "%.4f" % float(loss), "%.0fs" % (time.time() - t0), flush=True)
        if step >= a.steps: break
net.eval(); res = {}
import cv2
from polenet.evaluate.matching import box_iou


def component_boxes(mask):
    """Boxes [x0, y0, x1, y1] of the 8-connected components of a uint8 mask, at least 4 px^2."""
    n, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    return [(x, y, x + w, y + h) for x, y, w, h, _ in stats[1:] if w * h >= 4]


# box bound: the fraction of labelled poles that some connected component of (logit > thr) covers at box
# IoU >= 0.5 (no classifier can find the others; benchmarks/photos_box_bound.py for a model)
cover = {thr: [0, 0] for thr in (0, 1, 2)}
with torch.no_grad():
    lg, ts = [], []
    for b in list(vm.train_dataloader()):
        l = net(b["image"]); m = b["valid"] > 0
        lg.append(l[m]); ts.append(b["pole_mask"][m] > 0.5)
        for k in range(len(l)):
            inst = b["instances"][k, 0].numpy()
            gt = [(xs.min(), ys.min(), xs.max() + 1, ys.max() + 1) for n in range(1, int(inst.max()) + 1)
                  for ys, xs in [np.nonzero(inst == n)] if len(xs)]
            for thr in cover:
                pb = component_boxes(((l[k, 0] > thr) & m[k, 0]).numpy().astype(np.uint8))
                cover[thr][0] += sum(any(box_iou(g, q) >= 0.5 for q in pb) for g in gt); cover[thr][1] += len(gt)
    lg = torch.cat(lg); ts = torch.cat(ts)
    for thr in (0, 1, 2, 3):
        p = lg > thr; tp = (p & ts).sum().item(); fp = (p & ~ts).sum().item(); fn = (~p & ts).sum().item()
        res[thr] = "IoU %.3f P %.3f R %.3f" % (tp / max(tp + fp + fn, 1), tp / max(tp + fp, 1), tp / max(tp + fn, 1))
    for thr, (c, n) in cover.items():
        res[thr] += " boxes %.3f" % (c / max(n, 1))
if a.save: torch.save(net.state_dict(), a.save)
print(f"arch {a.arch} widths {a.widths} norm {not a.no_norm} ch {a.channels} dil {a.dil} stride {a.stride} steps {a.steps} bal {a.balance} dice {a.dice}: {res} ({time.time()-t0:.0f}s)")
