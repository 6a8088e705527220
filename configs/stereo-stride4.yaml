# Speed candidate (session 4; was configs/stereo-fast.yaml): stereo-dice.yaml with the PixelNet at stride 4 (a quarter of its
# convolution cost: the PixelNet is ~41 of the stereo graph's ~55 ms per 768x494 pair). See configs/README.md.
model:
  net:
    class_path: polenet.perception.model.PolePerception
    init_args:
      config:
        edges: {edge_low: 0.06, edge_high: 0.12, steps: 2}
        pixelnet: {channels: 12, dilations: [1, 2, 4, 8, 16], stride: 4}
        classifier: {hidden: 10, pixel_score: true}
  init: statistical
  learn_bounds: true
  learn_classifier: true
  lr: 0.02
  lr_bounds: 0.005
  pixel_weight: 1.0
  pixel_balance: 0.2
  pixel_dice: 1.0
  pos_weight: 2.0
  threshold: 0.5
  pretrain_steps: 1500
  pretrain_lr: 0.01
  # warm-up then decay: at a constant 0.01 this loss killed the PixelNet's ReLUs in the first steps
  pretrain_schedule: onecycle
  lr_schedule: cosine
data:
  max_side: 768
  crop_width: 320
  batch_size: 4
  val_fraction: 0.2
  seed: 0
trainer:
  max_epochs: 10
