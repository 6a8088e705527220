# Session 5 candidate: configs/stereo-dice.yaml (the shipped `stereo` recipe) trained from scratch with
# photometric and mirror augmentation of the training images (train/datamodule.py AUGMENT_DEFAULTS) on
# two synthetic sets (polenet train --data datasets/synth-train2 --data datasets/synth-train3), with a
# shorter pre-training and 5 epochs to fit the session's time. See configs/README.md for what it measured.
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
  lr: 0.02
  lr_bounds: 0.005
  pixel_weight: 1.0
  pixel_balance: 0.2
  pixel_dice: 1.0
  pos_weight: 2.0
  threshold: 0.5
  pretrain_steps: 1000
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
  augment: {}
trainer:
  max_epochs: 5
