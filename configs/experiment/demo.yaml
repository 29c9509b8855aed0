# @package _global_
# make demo: a short closed loop with the shipped segmenter reading rendered frames (under a minute on 2 cores):
# experiment=servo_learned_calibrated (the most accurate learned servo, every option commented there) on 8 random
# targets of seed 7 instead of the benchmark set. Writes results.csv, summary.json, table.md, the Fig. 7/8-style
# plots and an episode GIF to out_dir. Servo's own defaults on the same targets: `experiment=demo_servo_defaults`.
defaults:
  - servo_learned_calibrated
  - _self_
eval:
  benchmark: false
  num_targets: 8
  seed: 7
  n_jobs: 2
  chunk_size: 16
  max_steps: 600    # a demo, not the benchmark: a stalled episode is called stuck after 600 moves, not 1500
  resume: false     # make demo always runs its episodes
out_dir: outputs/demo
