# @package _global_
# make demo's targets (8 random targets of seed 7) with the shipped segmenter and servo's own defaults
# (controller=servo, perception=learned, none of experiment=servo_learned_calibrated's options): the demo until 2026-12-24.
defaults:
  - override /perception: learned
  - override /controller: servo
eval:
  num_targets: 8
  seed: 7
  n_jobs: 2
  max_steps: 600
  resume: false
out_dir: outputs/demo_servo_defaults
