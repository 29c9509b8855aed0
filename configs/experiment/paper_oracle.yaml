# @package _global_
# The paper's simulation: its controller, oracle perception, the 1926 benchmark targets.
defaults:
  - override /eval: benchmark
  - override /perception: oracle
  - override /controller: paper
