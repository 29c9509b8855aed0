# @package _global_
# As the paper's simulator: the cannula's size ignored (no occlusion of the shadow tip).
defaults:
  - override /eval: benchmark
  - override /perception: oracle
  - override /controller: paper
perception:
  occlusion: false
