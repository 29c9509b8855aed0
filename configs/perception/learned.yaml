# Learned perception: render → segment (checkpoints/segmenter.pt) → masks → tips → Observation.
# Target, target shadow, light tip and trocar stay hand-marked (paper's model test).
_target_: eyels.perception.learned.LearnedPerception
checkpoint: checkpoints/segmenter.pt   # relative paths: working directory first, then the repository root
masks: net                # net (the segmenter) | truth (the renderer's exact masks: the extraction alone)
backend: torch            # torch | onnx (ONNX Runtime; exported from the checkpoint on first use)
threads: 1                # CPU threads of the net (1: torch with 2 threads stalls badly on a busy 2-core machine)
fast: true                # BatchNorm folded into the convs (torch) and a class-by-class argmax: labels equal up to
                          # near-ties (1 px in 400 frames), ~5 ms a frame faster; false: the bit-exact path of runs
                          # recorded before 2026-12-17 (docs/RESULTS.md, "Speed on an AVX2-only CPU")
onnx_path: null           # cache the exported ONNX model here (null: in memory)
trocar: given             # given (hand-marked) | estimated (least squares from probing lines)
mark_error_px: 0.0        # Gaussian error of the hand marks (px of the actual frame)
probe_span_deg: 1.0       # trocar probing: azimuth ± this span
static_target_shadow: false  # the target shadow's region from the first frame: target-shadow pixels outside it
                          # that touch the cannula shadow are cannula shadow (both are dark; the net mixes them).
                          # true: servo x learned 500 422 -> 428, |dz| 0.065 -> 0.044 mm; but paper 200 24 -> 21 and
                          # metric 500 187 -> 173 (docs/RESULTS.md), so off by default
shadow_tip_bias_px: 0.0   # the net's shadow-tip bias along the shadow's direction (px at 1024), subtracted from
                          # its band-placed tips for floating targets (retinal ones keep the raw, safe-side tip).
                          # The shipped net's on its own servo approaches: 1.6 (train/seg.py mode=eval ...
                          # data.loop_fraction=1 data.loop_runs=[learned servo]: shadow_tip_px.along_median 0.82 px
                          # at 512); used by experiment=servo_learned_calibrated (docs/RESULTS.md)
refine:                   # edge-aware refinement of the net's class probabilities at the frame's size (a guided
  mode: none              # filter, eyels.perception.refine): none | guided
  radius_px: 8.0          # window radius (px at 1024)
  eps: 1.0e-4             # regulariser (brightness in [0, 1], squared)
  target_guide: grey      # the target plane's guide: value | grey (the other planes: the value channel)
zoom: false               # segment the windows around the tips a second time at the frame's own resolution (a crop of
                          # the net's input size, not resized; Segmenter.zoom_labels) and read the tips off those
                          # labels. Needs a net trained on such crops too (train.zoom_fraction > 0)
zoom_checkpoint: null     # the net of the zoom pass (null: checkpoint's); same input size as checkpoint's
shadow_dir_sector_rho: 0.95  # the shadow's direction where its band cannot give it (a rim stub, or a band
                          # direction outside the sector between the cannula's and the light tip's directions):
                          # t + rho w, rho from the episode's last band, this prior before one
                          # (eyels.perception.shadow_dir; 0: off). Only the paper's p_esp reads it: paper x
                          # learned on benchmark targets 0-199 55 -> 75 landings (docs/RESULTS.md)
floating_features:        # overrides of `features` while the target is a floating one (its marks apart); retinal
                          # targets keep `features`. experiment=servo_learned_calibrated: min_partial_arc_deg 20
  # a cannula shadow whose cap is hidden (its front against the target or the target's shadow, never under the
  # cannula; the target shadow's region is taken on the first frame): its tip where its band meets the line from the
  # light tip through the cannula tip (eyels.perception.features.shadow_behind_cover). A "stub" tip. Paper x
  # learned on benchmark targets 0-199: 75 -> 91 landings (the oracle: 92; docs/RESULTS.md); measured with paper only
  hidden_cap: true
  # cannula pixels away from the cannula (off its largest component, this far from it, px at 1024) and touching its
  # shadow are shadow: the net calls the shadow's dark ring around a bright floating target cannula
  # (eyels.perception.features.claim_stray_cannula; 0: off, the library default; 40 in
  # experiment=servo_learned_calibrated. For retinal targets it was measured worse: the cannula's own pieces by the
  # merged tip and shadow, docs/RESULTS.md)
  stray_cannula_px: 0.0
features:                 # overrides of eyels.perception.features.FeatureConfig (px at 1024)
  # accept a shadow cap seen on one side only (under the cannula, at the rim) from 45° of arc (library
  # default 100°): less accurate (GT masks: shadow-tip p95 2.5 px instead of 1.3) but the shadow is lost
  # less often; on 6 episodes this turned 2 contacts + 3 lost into 0 contacts + 5 lost + 1 success
  min_partial_arc_deg: 45.0
  # a shadow entering the view at the rim (a stub: cap, no band) counts as seen, its tip from the cap's
  # circle (GT masks: 2-3 px behind the true tip). "Not visible" there made the paper's blind insertion
  # go on to contact
  rim_stubs: true
  # the shadow's direction from its band's two edges (library default: the PCA of its pixels, which tilts by a
  # median 14°, up to 40°, where the rim cuts the band obliquely; the edges: median 1.6°, on poses of paper x
  # learned episodes). Only the paper's p_esp (and the shadow-tip bias correction) read the direction
  shadow_dir_edges: true
  # a shadow whose cap the rim cuts near its centre: its tip on the line from the hand-marked light tip through
  # the cannula tip (where the oracle still sees it). A "stub" tip: presence for paper, no depth for servo
  light_line: true
  # (cannula_neck_frac, library default 0: off; 0.5 in experiment=metric_learned drops a thin neck the net grows from
  # the cannula's cap into the target's shadow, measured with the metric controller only: docs/RESULTS.md)
