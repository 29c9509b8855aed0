# @package controller.robust
defaults:
  - auto
  - _self_

enabled: true    # the wrapper always on (also with oracle perception)
