# @package _global_
# The paper's simulation with the trocar estimated by least squares from probing lines (§II-A).
defaults:
  - override /eval: benchmark
  - override /perception: oracle
  - override /controller: paper
perception:
  trocar: estimated
