# @package _global_
# CI smoke run (≤ 60 s): a few frames, a few steps, a small net; writes to outputs/, not checkpoints/.
defaults:
  - override /model: tiny
train:
  name: smoke
  init: null            # a checkpoint to start from (configs/train/default.yaml)
  steps: 20
  batch_size: 4
  lr: 0.004
  warmup: 0.1
  weight_decay: 0.0001
  dice_weight: 1.0
  loss_size: net        # net | frame (configs/train/default.yaml)
  class_weights: null   # cross-entropy weight per class (background, cannula, cannula_shadow, target, target_shadow)
  zoom_fraction: 0.0    # native-resolution crops (configs/train/default.yaml)
  zoom_jitter_px: 64.0
  log_every: 5
  val_every: 10
  save_every: 10
  resume: true
  max_minutes: null
  augment:
    enabled: true
    p: 0.8
    affine: 1.0
    flip: true
data:
  num_frames: 12
val:
  num_frames: 4
checkpoint: outputs/seg/smoke/segmenter.pt
