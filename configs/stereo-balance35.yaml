# The shipped `stereo` model (session 6) when run on synth-train2 pooled with a close-range set (see
# configs/README.md): the session-4 `stereo` network (runs/stereo4) fine-tuned 4 epochs at full size
# with a pixel-loss balance of 0.35 (was 0.2), as configs/stereo-fast.yaml does at half size. Starts
# from stereo4's weights (model.init_weights, on the command line), no pre-training, a fresh cosine
# schedule, no augmentation. On synth-train2 alone it was a candidate (better on synth-val only).
model:
  net:
    class_path: polenet.perception.model.PolePerception
    init_args:
      config:
        edges: {edge_low: 0.06, edge_high: 0.12, steps: 2}
        pixelnet: {channels: 12, dilations: [1, 2, 4, 8, 16], stride: 2}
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
  max_side: 768
  crop_width: 320
  batch_size: 4
  val_fraction: 0.2
  seed: 0
trainer:
  max_epochs: 4
