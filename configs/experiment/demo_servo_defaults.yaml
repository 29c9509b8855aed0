# @package _global_
# make demo's targets (eval=demo: 8 random targets of seed 7) with the shipped segmenter and servo's own defaults
# (controller=servo, perception=learned, none of experiment=servo_learned_calibrated's options): the demo until 2026-12-24.
defaults:
  - override /eval: demo
  - override /perception: learned
  - override /controller: servo
out_dir: outputs/demo_servo_defaults
