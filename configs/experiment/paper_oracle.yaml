# @package _global_
# The paper's simulation as published: its controller alone (no shared gate, holds, light control or shield),
# oracle perception, the 1926 benchmark targets.
defaults:
  - override /eval: benchmark
  - override /perception: oracle
  - override /controller: paper
controller:
  robust:
    enabled: false  # the paper's method as published: its own safety check only
