# @package _global_
# make demo: the servo with the shipped segmenter reading rendered frames (the defaults are the best learned setup),
# on eval=demo's 8 targets; writes results.csv, summary.json, table.md, the Fig. 7/8-style plots and a GIF.
defaults:
  - override /eval: demo
  - override /perception: learned
  - override /controller: servo
out_dir: outputs/demo
