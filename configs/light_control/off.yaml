# @package controller.robust.light_control
# A degenerate light (paper Fig. 9) stops the episode safely (outcome lost, reason "degenerate light: ..."), and the
# first frame asks for no room: the light probe never moves.
mode: "off"
