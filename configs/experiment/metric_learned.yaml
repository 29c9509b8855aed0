# @package _global_
# The metric controller (calibrated light) with the shipped segmenter on the benchmark targets.
defaults:
  - override /eval: benchmark
  - override /perception: learned
  - override /controller: metric
perception:
  features:
    cannula_neck_frac: 0.5  # a thin neck the net grows from the cannula's cap into the target's shadow: dropped
