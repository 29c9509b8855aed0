# @package controller.robust.light_control
# The default (eyels.control.light.LightControlConfig): a degenerate light, or too little room at the first frame,
# walks the light probe from the frames' marks and the joint readings.
mode: auto
