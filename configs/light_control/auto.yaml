# @package controller.robust.light_control
defaults:
  - "off"
  - _self_

# auto: on a degenerate light, move the light probe (a second RCM instrument) until the shadows
# separate, re-take the hand marks and go on.
mode: auto
