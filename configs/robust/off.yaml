# @package controller.robust
defaults:
  - auto
  - _self_

enabled: false   # no wrapper: the inner controller alone
