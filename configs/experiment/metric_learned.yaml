# @package _global_
# The most accurate learned metric controller so far (issue 5): metric x learned perception on the benchmark targets
# - a retinal target's tip from the joint readings (controller.tip_source: auto; a floating one's stays triangulated),
# - no new triangulation while the shadow tip is within 60 px (at 1024) of the target shadow
#   (controller.offset_freeze_px): where the two shadows merge, the segmenter's shadow tip is biased and the
#   triangulated depth with it (0.1-0.17 mm in benchmark episode 9; 0.01-0.04 mm farther out),
# - no triangulation while the shadow tip is within 40 px (at 1024) of the view's rim (controller.offset_rim_px): the rim
#   cuts the shadow's cap and the net's tip sits behind the true one (0.18-0.29 mm low in episodes 176 and 274),
# - the offset the median of the last 5 accepted triangulations (controller.offset_window),
# - the offset gate armed after 3 triangulations (controller.offset_arm): the first, often on a shadow just entering
#   the view, is 0.2 mm off in depth in episodes 29 and 37, and a gate armed on it rejected every good one after it;
#   the freeze, too, acts only after 3.
# - the cannula's tip found where the net grows a thin neck from its cap into the target's shadow
#   (perception.features.cannula_neck_frac: pixels beyond the last slice half the shaft's width wide, plus the cap's
#   taper, are dropped; without it episodes 97, 324 and 357 lose the cannula by the target and end lost).
# - no triangulation whose camera ray (through the tip) and light ray (through the shadow tip) miss each other by more
#   than 0.5 mm (controller.max_ray_gap_mm): the "shadow" is then a dark blob off the tip's light line, not its shadow
#   (benchmark episode 646 landed 3.05 mm off in depth on such triangulations, 115 px at 512 off the line; with the
#   check 0.021 mm; the segmenter's real shadow tips give gaps below 0.3 mm),
# - an arrival refused (outcome lost) while the measured tip's image lies more than 40 px (at 1024) from the goal's
#   projection (controller.arrive_check_px): a tip estimate the camera contradicts is no landing (646 without the gap
#   check: 70 px at 512, lost instead of a 3 mm "landing"; a 1 mm light error moves normal arrivals up to 21 px).
# Each is off in the defaults: with a light calibration error the held offset no longer cancels for floating
# targets, and the neck trim was measured on metric only (docs/RESULTS.md, "Metric, 500 targets").
#   python -m eyels.closed_loop experiment=metric_learned eval.num_targets=500
defaults:
  - override /eval: benchmark
  - override /perception: learned
  - override /controller: metric
controller:
  tip_source: auto
  offset_rim_px: 40.0
  offset_freeze_px: 60.0
  offset_window: 5
  offset_arm: 3
  max_ray_gap_mm: 0.5
  arrive_check_px: 40.0
perception:
  features:
    cannula_neck_frac: 0.5
