# @package controller.robust.light_control
# Light control (eyels.light), merged into controller.robust.light_control. off: a degenerate light
# (Fig. 9) stops the episode safely (outcome lost, reason "degenerate light: ...").
mode: "off"
step_deg: 2.0               # light-probe pivot step about its own trocar (deg per frame)
max_steps: 120              # light-probe frames per repositioning
max_moves: 2                # repositionings per episode
separable_sin: 0.5          # stop once |sin| at the target reaches this (30°) ...
separable_tip_sin: 0.35     # ... and at the cannula tip this (20.5°)
margin_mm: 1.0              # the light tip stays this far inside the eye ...
cannula_clearance_mm: 1.0   # ... and this far from the cannula's shaft
fov_margin_px: 20.0         # the target shadow this far inside the field of view (px at 1024)
fov_radius_frac: 0.95
approach_room_px: 100.0     # ... and this much view from the target towards the light tip (px at 1024)
start_room_px: 0.0          # auto: at the first frame, move the light if that room is below this (px at 1024; 0: never)
start_shadow_sep_px: 0.0    # auto: ... and, for a floating target, if its image lies closer than this to its shadow's (px at 1024; 0: never)
start_rim_px: 0.0           # auto: ... and, for a floating target, if its shadow lies closer than this to the view's rim (px at 1024; 0: never)
walk_through_steps: 0       # a walk goes on through this many forbidden light placements in a row (0: it ends at the first)
probe_clear_px: 0.0         # a placement needs the light probe's image (its trocar's mark to its tip's) this far from the target mark (px at 1024; 0: no bound)
lit_margin_deg: 5.0         # the target's and the tip's shadows this far inside the light cone
approach_mm: 1.0            # shadows of the points this far above the target / the retina below the tip: visible, lit
retract_mm: 2.0             # mid-approach: back the cannula out this far (ΔR out) before moving the light;
                            # the restarted controller knows nothing of its height
retract_step_mm: 0.25
