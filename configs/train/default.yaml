# The default training schedule (the shipped checkpoint).
name: default
init: null              # a checkpoint to start from (fine-tuning; same model and input size), null: random init
steps: 3300
batch_size: 8
lr: 0.004
warmup: 0.1
weight_decay: 0.0001
dice_weight: 1.0
class_weights: [1.0, 1.0, 1.0, 2.5, 2.5]   # cross-entropy weight per class (background, cannula, cannula_shadow,
                                           # target, target_shadow); the small target classes count 2.5×
loss_size: net          # net: CE + Dice against soft labels at the net's input size (area-averaged masks);
                        # frame: the logits upsampled to the frame (as in use) against the frame's labels;
                        # tried (v7, docs/RESULTS.md): target IoU 0.869 -> 0.878, mAP50-95 0.839 -> 0.849, but
                        # shadow tip p95 3.86 -> 4.47 px and 1.6x the step time, so not the default
zoom_fraction: 0.0      # the share of samples that are native-resolution crops of the net's input size around a
                        # cannula tip or shadow tip (not resized), for perception.zoom; 0: whole frames only
zoom_jitter_px: 64.0    # a crop's centre moved up to this far from its tip each way (frame px)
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
