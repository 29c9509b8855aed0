# @package _global_
# make demo: a short closed loop with the shipped segmenter reading rendered frames (≤ 3 min on 2 cores).
# Writes results.csv, summary.json, table.md, the Fig. 7/8-style plots and an episode GIF to out_dir.
defaults:
  - override /perception: learned
  - override /controller: servo
eval:
  num_targets: 8
  seed: 7
  n_jobs: 2
  max_steps: 600    # a demo, not the benchmark: a stalled episode is called stuck after 600 moves, not 1500
  resume: false     # make demo always runs its episodes
out_dir: outputs/demo
