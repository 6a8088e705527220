# Fine-tuning the shipped `stereo` model (configs/stereo-dice.yaml, runs/stereo4) with photometric and
# mirror augmentation of the training images (train/datamodule.py AUGMENT_DEFAULTS): other renderers,
# cameras and white balances than ours are what the robot meets. Same network; the fit starts from
# stereo4's weights (model.init_weights, given on the command line, see configs/README.md), no
# pre-training, a fresh cosine schedule over 3 epochs.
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
  pixel_balance: 0.2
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
  augment: {}
trainer:
  max_epochs: 3
