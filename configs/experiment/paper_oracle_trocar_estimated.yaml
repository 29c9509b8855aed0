# @package _global_
# The paper's simulation as published, with the trocar estimated by least squares from probing lines (§II-A).
defaults:
  - paper_oracle
  - _self_
perception:
  trocar: estimated  # the trocar's image from the cannula's lines, not the hand mark
