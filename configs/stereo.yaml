# The shipped `stereo` model: the joint fit with the learned per-pixel front end (PixelNet) before the
# moments: HSV bounds (+ edge and line thresholds) and the Hu-feature MLP together, by gradient,
# starting from the 2014 statistical fit of the training set's pole hue.
model:
  net:
    class_path: polenet.perception.model.PolePerception
    init_args:
      config:
        # thin edges (2 px): a far pole is 8-12 px wide and must survive colour AND NOT edges
        edges: {edge_low: 0.06, edge_high: 0.12, steps: 2}
        # the learned per-pixel colour/texture front end (receptive field 123 px at full size)
        pixelnet: {channels: 12, dilations: [1, 2, 4, 8, 16], stride: 2}
        # the MLP also sees the mean PixelNet probability of each segment (an 11th feature)
        classifier: {hidden: 10, pixel_score: true}
  init: statistical
  learn_bounds: true
  learn_classifier: true
  lr: 0.02
  lr_bounds: 0.005
  pixel_weight: 1.0
  pos_weight: 2.0
  threshold: 0.5
  pretrain_steps: 300
  pretrain_lr: 0.01
  # decay both learning rates along a cosine: at a constant rate the validation F1 swung by 0.2
  lr_schedule: cosine
data:
  max_side: 768
  crop_width: 320
  batch_size: 4
  val_fraction: 0.2
  seed: 0
trainer:
  max_epochs: 12
