# The shipped `stereo-fast` model (sessions 6-7; session 7 starts it from session 6's stereo, see configs/README.md): the shipped `stereo` network (runs/stereo4) with its colour, edge and
# segment stages at half resolution (max_side 384: a quarter of the pixels) and its PixelNet at stride 1
# there, so that the PixelNet sees what it saw before (stride 2 on the full image is the same 2x2 average).
# Starts from stereo4's weights (model.init_weights, on the command line, see configs/README.md), no
# pre-training, a fresh cosine schedule over 4 epochs, no augmentation (comparable with the shipped model).
# min_area 12 at half size is the shipped 50 at full size; a pixel-loss balance of 0.35 (stereo: 0.2)
# weighs pole pixels more (fuller silhouettes; chosen on synth-val against 0.2, see configs/README.md).
model:
  net:
    class_path: polenet.perception.model.PolePerception
    init_args:
      config:
        edges: {edge_low: 0.06, edge_high: 0.12, steps: 2}
        pixelnet: {channels: 12, dilations: [1, 2, 4, 8, 16], stride: 1}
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
