# @package _global_
# The most accurate learned servo so far (issue 5): servo x learned perception on the benchmark targets with
# - the segmenter's measured shadow-tip bias subtracted (perception.shadow_tip_bias_px: the shipped net's
#   shadow_tip_px.along_median, 0.82 px at 512 on the frames of its own servo approaches to non-benchmark
#   scenes, is 1.6 px at 1024; the measuring command is in docs/RESULTS.md), for floating targets only,
# - the static target shadow (perception.static_target_shadow),
# - a retinal floor that ignores a second light-ray fit less certain than 0.5 mm (controller.two_fits_max_alt_unc_mm;
#   1 mm until 2026-12-19),
# - light-ray samples judged by the shadow's along-line error (controller.along_line_samples: across the line the
#   keypoints' inconsistency, up to on_ray_px, is no depth error),
# - a floating target's shadow lost on the light ray ends on the joints (controller.floating_endgame),
# - the cannula's tip, where the net merges it with its shadow, placed on the shaft's centre line with the shaft's
#   width (perception.features.shaft_cap_fit; the width from the slices' extent across the line since 2026-12-24 #4:
#   their pixel counts made it 30 % short along a pixel diagonal — benchmark 500 floating |dz| 0.0296 -> 0.0288 mm,
#   retinal 0.1910 -> 0.1889 mm, the same outcomes),
# - shadow probes that keep the moves which showed the shadow and probe the axes they miss
#   (controller.probe_missing_axes),
# - a floating target's rim-stub shadow tip counted as seen (controller.floating_stub_shadow; retinal: never),
# - for a floating target, a shadow cap accepted from 20° of visible arc (perception.floating_features; the target
#   in front of the cap hides the rest of it; retinal targets keep 45°: their retina is extrapolated from the tips),
# - for a floating target, a light-ray sample's shadow up to 16 px (at 1024) across the light line
#   (controller.floating_across_px; the keypoints' inconsistency there reached 14 px, beyond on_ray_px's 12),
# - for a floating target, the slide's floor (the light-ray fit's end less the standoff) set aside after 20 guarded
#   frames without a new sample (controller.floating_guard_patience: the shadow asks to pass it, the fit is wrong).
# - with the light tip's image at the view's rim next to the target, the light moved before the first move until 100 px
#   (at 1024) of view lie from the target towards it (controller.robust.light_control.start_room_px), and the ray
#   acquired at most half-way to the light tip (controller.waypoint_max_frac: nearer, the cannula tip sits by the
#   light's glow at the rim, where the net loses it).
# - for a retinal target by the rim, where the shadow's band leaves the view behind its cap, a rim stub's shadow
#   tip counted as seen within 60 px (at 1024) of the target shadow and 60 px or more from the cannula tip
#   (controller.retinal_stub_px), its tip centred by the ellipse of its cap (perception.features.stub_ellipse, retinal
#   targets only: the circle's centre lay 2.6 px at 512 behind the exact tip).
# - for a retinal target, a light-ray sample's shadow up to 20 px (at 1024) across the light line
#   (controller.retinal_across_px: by the target shadow the net's shadow tip lay 7-9 px at 512 across it).
# - the windows around the cannula tip and its shadow tip segmented a second time at the frame's own resolution, by
#   the zoom net (perception.zoom, perception.zoom_checkpoint: the shipped net fine-tuned on such crops only,
#   python train/seg.py train=zoom checkpoint=checkpoints/segmenter_zoom.pt), and the retina guard's clearance above
#   the extrapolated retina raised from 0.05 to 0.08 mm (controller.min_clearance_mm: with the zoom's tips the
#   light-ray fit's uncertainty is smaller, its end no less wrong, 0.05 mm left one contact in 500).
# - for a retinal target, a light-ray fit whose end lies above the retina the visible gap certifies (gap / k_max below
#   the tip, the shadow over 3 occlusion radii from it) used for neither goal nor floor (controller.retinal_cert_check:
#   three samples far from the end put one 3 mm too high, and the tip landed 2.7 mm above the retina, episode 265).
# - for a floating target, cannula pixels off the cannula's largest component, 40 px (at 1024) or more from it and touching
#   the cannula shadow, relabelled cannula shadow (perception.floating_features.stray_cannula_px: where the shadow runs
#   under a bright target the net calls its dark ring around the target cannula, and the shadow was missing; benchmark
#   168 stuck -> landed; for retinal targets it is off: there it made a contact in 500 and one in 200 held out).
# - for a floating target whose shadow lies within 50 px (at 1024) of the view's rim, the light moved before the first
#   move until it does not (controller.robust.light_control.start_rim_px: by the rim the net misses the cannula shadow's
#   cap; benchmark 176 and 405 stuck -> landed; on 400 held-out targets one landing lost, seed 2028 episode 190), its
#   walks going on through up to 5 forbidden placements in a row (controller.robust.light_control.walk_through_steps:
#   176's first four are).
# - the shadow seen and no new light-ray sample for 200 frames outside the endgame, a degenerate light for this
#   approach (controller.sample_patience: a slide held where the net's shadow tip lies across the light line, or a
#   limit cycle of slide, shadow lost and search; the wrapper moves the light, and with its moves used up the episode
#   ends lost with that reason instead of spending its step budget stuck; landings on the benchmark 500 went up to
#   120 frames without a sample, so 60 changed five of them).
# - for a floating target, the keypoint filter's image Jacobian learned over the tip's offset from the trocar, not the
#   joints (controller.robust.temporal.jacobian: tip, retinal_jacobian: joints): the joint-space one under-predicts a
#   descent and its filtered tip lagged the net's by 0.3 px (up to 1.7 px at 512); benchmark floating |dz| 0.0301 ->
#   0.0296 mm, every retinal row as before; on 800 held-out targets two more landings, floating |dz| no better
#   (0.0295 -> 0.0312 mm, within the noise; docs/RESULTS.md, 2026-12-23 #5).
# - a needed keypoint held for up to 24 frames instead of 8 before the episode is lost (controller.robust.hold_patience:
#   the net loses the cannula's tip for a few frames at a pose and finds it again in the next frames' sensor noise;
#   held-out 2027 episodes 147 and 186 lost -> landed; a hold is no motion, and only episodes that were lost after 8
#   held frames change; docs/RESULTS.md, 2026-12-24).
# - for a retinal target, the floor's uncertainty at least 0.15 x the height the light-ray fit extrapolates below its
#   lowest sample, less where its nearest sample lies within half the samples' span of the end
#   (controller.extrap_unc_frac: the end's error grows with that height, its low 5 % at -0.09 to -0.12 of it on the
#   benchmark's retinal landings, beyond the 5 % of linear_unc_frac; benchmark 513 made a contact with a fit 0.19 mm too
#   low from samples 1.8-3.4 mm above the retina; docs/RESULTS.md, 2026-12-24 #2).
# - the servo default tight_samples (on since 2026-12-24 #3, for exact keypoints) kept off: with the net's keypoints
#   on the benchmark 500 it changed 294 rows, the same 497 / 0 / 0 / 3, floating |dz| 0.0296 -> 0.0310 mm, retinal
#   0.1910 -> 0.1912 mm, median steps 38 -> 40 (docs/RESULTS.md, 2026-12-24 #3).
# - the light's placements kept with the light probe's image 60 px (at 1024) or more from the target mark
#   (controller.robust.light_control.probe_clear_px: benchmark 393's walk for approach room put it 25 px at 512 from
#   the retinal target, over the cannula's tip and its shadow, and the episode was lost; it lands now: benchmark 500
#   497 -> 498, docs/RESULTS.md, 2026-12-24 #4).
# - for a floating target, in the endgame (descending on the joints to the light-ray fit's end), its shadow's full cap
#   seen 12 px (at 1024) or more beyond the target shadow along the light line, the tip's image on the target, lowers
#   the goal to where the shadow says the target is (controller.floating_endgame_shadow_px; never raised: a shadow
#   short of the target shadow there was the net's cap merged with it more often than a low tip): benchmark floating
#   |dz| 0.0288 -> 0.0275 mm on the 500, 0.0316 -> 0.0306 on all 1926, 0.0310 -> 0.0301 on 800 held out, 25 landings
#   changed, 21 nearer the target (docs/RESULTS.md, 2026-12-24 #6).
# Measured and not set here (docs/RESULTS.md, 2026-12-24 #5): a retinal target's light-ray fits in the microscope's exact
#   perspective (controller.retinal_perspective_mm=112, with controller.endgame_samples=true and
#   controller.extrap_unc_frac=0.09): benchmark 500 retinal 0.1906 -> 0.1473 mm but 497 landings (283 lost), and on all
#   1926 a contact (1906: its d^2 second fit's disagreement had been the floor's margin; with that fit kept for the
#   floor, 0.1863 mm on the 500).
# Measured and not set here: the cannula's tip found past the light probe where the probe crosses the shaft
#   (perception.features.occluded_tip_px=80, 2026-12-24 #4): it changes benchmark 370 only, on exact masks 393 only,
#   both still lost (the probe cuts the cannula's shadow too). And (docs/RESULTS.md, 2026-12-23 #4): the tip-space Jacobian for retinal targets too, with
#   controller.retinal_noise_floor_px=0.2: 495 / 0 / 0 / 5, retinal 0.167 mm on the benchmark, but 5 retinal contacts
#   on exact masks (the lag's inflated noise estimate had been the retinal floor's margin).
# Each is off in the defaults: measured on servo only (docs/RESULTS.md).
#   python -m eyels.closed_loop experiment=servo_learned_calibrated eval.num_targets=500
defaults:
  - override /eval: benchmark
  - override /perception: learned
  - override /controller: servo
  - override /light_control: auto
perception:
  zoom: true
  zoom_checkpoint: checkpoints/segmenter_zoom.pt
  static_target_shadow: true
  shadow_tip_bias_px: 1.6
  features:
    shadow_dir_edges: false  # the bias is subtracted along the shadow's direction: as in the measured 500-target run
    shaft_cap_fit: true
    stub_ellipse: true
  floating_features:
    min_partial_arc_deg: 20.0
    stub_ellipse: false  # measured with it for floating stubs too: mean |dz| 0.0443 -> 0.0415 mm (two outliers mended,
                         # 67 of 122 changed landings worse, median 0.0281 -> 0.0299), on exact masks 0.0226 -> 0.0246
    stray_cannula_px: 40.0
    hidden_cap: false  # perception=learned's hidden-cap shadow tip (2026-12-22) was measured with the paper's controller
                       # only; with it servo (which counts a floating target's stub as seen) changes benchmark episode 15
controller:
  min_clearance_mm: 0.08
  two_fits_max_alt_unc_mm: 0.5
  along_line_samples: true
  floating_endgame: true
  probe_missing_axes: true
  floating_stub_shadow: true
  floating_across_px: 16.0
  floating_guard_patience: 20
  waypoint_max_frac: 0.5
  retinal_stub_px: 60.0
  retinal_across_px: 20.0
  retinal_cert_check: true
  extrap_unc_frac: 0.15
  floating_endgame_shadow_px: 12.0
  tight_samples: false
  sample_patience: 200
  robust:
    hold_patience: 24
    temporal:
      jacobian: tip
      retinal_jacobian: joints
    light_control:
      start_room_px: 100.0
      start_rim_px: 50.0
      walk_through_steps: 5
      probe_clear_px: 60.0
