# @package _global_
# The paper's simulation as published, and as its simulator: the cannula's size ignored (no occlusion of the shadow).
defaults:
  - paper_oracle
  - _self_
perception:
  occlusion: false  # the paper's simulator does not let the cannula hide its own shadow
