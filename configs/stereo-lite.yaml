# configs/stereo-fast.yaml with an 8-channel PixelNet (12 in stereo-fast): the speed candidate of session
# 13. Its 3x3 convolutions cost about channels^2, so the PixelNet's time halves (37 -> 18 ms per 768x494
# pair on the 2 cores, the graph alone; docs/perception.md). Started (model.init_weights, on the command
# line) from stereo-fast's network pruned to 8 channels (python -m polenet.train.prune_pixelnet) and
# distilled from it (python -m polenet.train.distill_pixelnet); the rest as stereo-fast: half resolution,
# 4 epochs, cosine schedule, pixel balance 0.35. Commands and figures in configs/README.md.
model:
  net:
    class_path: polenet.perception.model.PolePerception
    init_args:
      config:
        edges: {edge_low: 0.06, edge_high: 0.12, steps: 2}
        pixelnet: {channels: 8, dilations: [1, 2, 4, 8, 16], stride: 1}
        segments: {top_k: 16, min_area: 12}
        classifier: {hidden: 10, pixel_score: true}
  init: statistical
  learn_bounds: true
  learn_classifier: true
  lr: 0.01
  lr_bounds: 0.003
  pixel_weight: 1.0
  pixel_balance: 0.35
  pixel_dice: 1.0
  pos_weight: 2.0
  threshold: 0.5
  pretrain_steps: 0
  lr_schedule: cosine
data:
  max_side: 384
  crop_width: 320
  batch_size: 4
  val_fraction: 0.2
  seed: 0
trainer:
  max_epochs: 4
