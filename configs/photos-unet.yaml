# The photos model with the U-Net front end (session 8): photos-dice.yaml with the per-pixel network
# replaced by a small U-Net (polenet.perception.pixelnet, arch "unet": four levels of 16-32-48-64
# channels at half size, about 0.23 M weights; it sees about 200 px around a pixel at full size
# against the dilated net's 123), trained on all 800 training photos with augmentation. See
# configs/README.md for the commands and what it measured.
model:
  net:
    class_path: polenet.perception.model.PolePerception
    init_args:
      config:
        # thin edges (2 px): a far pole is 8-12 px wide and must survive colour AND NOT edges
        edges: {edge_low: 0.06, edge_high: 0.12, steps: 2}
        pixelnet: {arch: unet, widths: [16, 32, 48, 64], stride: 2}
  init: statistical
  learn_bounds: true
  learn_classifier: true
  lr: 0.005
  lr_bounds: 0.003
  pixel_weight: 1.0
  pixel_balance: 0.2
  pixel_dice: 1.0
  pretrain_schedule: onecycle
  pos_weight: 2.0
  threshold: 0.5
  pretrain_steps: 1500
  pretrain_lr: 0.005
  lr_schedule: cosine
data:
  max_side: 320
  crop_width: null
  val_fraction: 0.1
  batch_size: 8
  seed: 0
  augment: {}
trainer:
  max_epochs: 3
