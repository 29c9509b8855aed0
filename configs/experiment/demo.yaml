# @package _global_
# make demo: a short closed loop with the shipped segmenter reading rendered frames (under a minute on 2 cores):
# experiment=servo_learned_calibrated (the most accurate learned servo, every option commented there) on eval=demo's
# 8 random targets of seed 7 instead of the benchmark set. Writes results.csv, summary.json, table.md, the Fig. 7/8-style
# plots and an episode GIF to out_dir. Servo's own defaults on the same targets: `experiment=demo_servo_defaults`.
defaults:
  - servo_learned_calibrated
  - override /eval: demo
  - _self_
out_dir: outputs/demo
