# The default training schedule (the shipped checkpoint).
name: default
steps: 3300
batch_size: 8
lr: 0.004
warmup: 0.1
weight_decay: 0.0001
dice_weight: 1.0
class_weights: [1.0, 1.0, 1.0, 2.5, 2.5]   # cross-entropy weight per class (background, cannula, cannula_shadow,
                                           # target, target_shadow); the small target classes count 2.5×
loss_size: net          # net: CE + Dice against soft labels at the net's input size (area-averaged masks);
                        # frame: the logits upsampled to the frame (as in use) against the frame's labels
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
