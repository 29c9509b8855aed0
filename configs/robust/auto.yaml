# @package controller.robust
# The robust controller wrapper (eyels.control.robust), merged into controller.robust: temporal gating
# of the tip / shadow-tip keypoints, holds (never a blind motion), the degenerate-light safety (Fig. 9).
# enabled: auto = on for every perception but the oracle (so oracle results do not change), and on
# whenever light_control=auto. Pixel values at 1024 px.
enabled: auto
hold_patience: 8            # frames a needed keypoint may stay missing (held, no motion) before outcome lost (experiment=servo_learned_calibrated: 24)
fov_radius_frac: 0.95       # the field-of-view circle, radius / half frame
rim_margin_px: 16.0         # a shadow last seen this close to the rim (+ 2× its last motion) may have left the field (px at 1024)
shadow_guard_px: 40.0       # shadow pixels this close to the tip while its tip is unmeasured: no descent, back out (px at 1024; 0: off)
shadow_guard_mm: 0.1        # ... by this much (ΔR out, mm)
shadow_guard_latch: true    # ... and refuse descents until a shadow tip is measured again (paper × learned 200: 18 contacts -> 0, RESULTS)
shadow_guard_stub_px: 80.0  # a stub shadow tip (placed without its cap) this far from the tip, on a frame after the shadow
                            # lay within shadow_guard_px of it or while the guard is latched: no shadow, the guard latched
                            # (px at 1024; 0: off; paper x learned 500: 269, 290 contact -> stuck, no landing changed, RESULTS)
temporal:                   # eyels.perception.temporal.TemporalConfig
  enabled: true
  slack_px: 12.0            # jitter allowed on top of what the last commands explain (px at 1024)
  px_per_mm: 100.0          # image px per mm of tip motion, an upper bound (px at 1024)
  shadow_gain: 4.0          # shadow bound = this × max(1, |cs − lp| / |c − lp|) × the tip's bound
  r_default_mm: 24.0        # insertion depth assumed without joint readings
  command_margin: 1.5       # × the commanded motion (actuation noise, backlash)
  history: 3                # bound over the last this many commands (covers latency ≤ 2 frames)
  reacquire_frames: 3       # rejected measurements that agree this many frames in a row become the track
  smooth: auto              # Kalman-filter each keypoint on the joint readings (image Jacobian learned online, RLS);
                            # auto: on unless the perception is the noise-free oracle (exact keypoints)
  meas_px: 2.0              # initial measurement-noise std (px at 1024), adapted online
  gate_sigma: 3.0           # the gate also admits this many std of the innovation noise
  model_frac: 0.2           # prediction error std / predicted image motion
  forget: 0.95              # RLS forgetting factor
  noise_adapt: 0.05         # rate of the measurement-noise estimate
  clip_sigma: 1.5           # the filtered keypoint stays within this many noise std of the measurement (0: off)
  smooth_shadow: true       # filter the shadow tip too (else it passes the gate raw)
  jacobian: joints          # the image Jacobian the filter learns (RLS) is over: joints (Δr mm, Δazimuth, Δpolar deg)
                            # | tip (the tip's offset from the trocar, mm, by the RCM kinematics). The joint-space one
                            # under-predicts descents: the learned servo's filtered tip lagged the net's by 0.3 px on
                            # average at its light-ray samples, up to 1.7 px at 512. tip was measured there and not
                            # kept: without the lag, exact masks gave 5 retinal contacts in 500 (RESULTS, 2026-12-23 #4)
  retinal_jacobian: same    # for a retinal target (the hand marks within the controller's retinal_px): same (as jacobian)
                            # | joints | tip. experiment=servo_learned_calibrated: tip for floating targets, joints for
                            # retinal ones (their floor's margin needs the lag's inflated noise estimate; RESULTS, 2026-12-23 #5)
degenerate:                 # eyels.control.robust.DegenerateConfig
  enabled: true
  min_sin: 0.25             # |sin| between the light line and the cannula's image line below this: degenerate
  at_target: true           # first frame: check the configuration at the target from the hand marks
  esp_min_deg: 2.0          # p_esp controllers (paper): shadow line within this of l_lp→t: ill-defined
  patience: 3               # frames in a row before a runtime check fires
  beside_px: 80.0           # waiting for the shadow (the paper's enabling shadow): its pixels this close to the tip with
                            # no shadow tip, the light line within beside_max_sin of the cannula's: it hides under the
                            # cannula (px at 1024; 0: off; paper x learned 500: 321 contact -> lost at 1.9 mm, no landing
                            # changed, RESULTS)
  beside_max_sin: 0.5
