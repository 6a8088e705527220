# The shipped `photos` model since session 4: photos.yaml with the stereo model's pixel loss (balance 0.2 + soft Dice) and 1500
# warm-up pre-training steps. See configs/README.md for what it measured.
model:
  net:
    class_path: polenet.perception.model.PolePerception
    init_args:
      config:
        # thin edges (2 px): a far pole is 8-12 px wide and must survive colour AND NOT edges
        edges: {edge_low: 0.06, edge_high: 0.12, steps: 2}
        # the learned per-pixel colour/texture front end (receptive field 123 px at full size)
        pixelnet: {channels: 12, dilations: [1, 2, 4, 8, 16], stride: 2}
  init: statistical
  learn_bounds: true
  learn_classifier: true
  lr: 0.02
  lr_bounds: 0.005
  pixel_weight: 1.0
  pixel_balance: 0.2
  pixel_dice: 1.0
  pretrain_schedule: onecycle
  pos_weight: 2.0
  threshold: 0.5
  pretrain_steps: 1500
  pretrain_lr: 0.01
data:
  max_side: 320
  crop_width: null
  val_fraction: 0.1
  batch_size: 4
  seed: 0
trainer:
  max_epochs: 20
