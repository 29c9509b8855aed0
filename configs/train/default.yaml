# The default training schedule (the shipped checkpoint).
name: default
steps: 2700
batch_size: 8
lr: 0.004
warmup: 0.1
weight_decay: 0.0001
dice_weight: 1.0
log_every: 10
val_every: 450
save_every: 50
resume: true
max_minutes: null
augment:
  enabled: true
  p: 0.8
  affine: 1.0
  flip: true
