# Fine-tuning the photos model (configs/photos-dice.yaml, runs/photos-dice: 2 epochs on 320 photos) on
# all the training photos with photometric and mirror augmentation (train/datamodule.py
# AUGMENT_DEFAULTS). Same network; the fit starts from photos-dice's weights (model.init_weights on
# the command line, see configs/README.md), no pre-training, a fresh cosine schedule.
model:
  net:
    class_path: polenet.perception.model.PolePerception
    init_args:
      config:
        edges: {edge_low: 0.06, edge_high: 0.12, steps: 2}
        pixelnet: {channels: 12, dilations: [1, 2, 4, 8, 16], stride: 2}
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
  max_side: 320
  crop_width: null
  val_fraction: 0.1
  batch_size: 4
  seed: 0
  augment: {}
trainer:
  max_epochs: 3
