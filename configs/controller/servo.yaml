# The uncalibrated servo controller (eyels.control.servo): tip + shadow image features, online image
# Jacobians (probes + Broyden), a slide along the light ray through the target, and an extrapolated
# endgame on the robot's joint readings. Pixel thresholds are given at 1024 px (scaled to the frame).
name: servo
standoff_mm: 0.10          # retinal targets: stop this far above the retina
max_step_mm: 0.5           # bound on the tip displacement per frame
probe_mm: 0.3              # the three probing moves of the tip's Jacobian
shadow_probe_mm: 0.2       # the three probing moves of the shadow's Jacobian
gain: 1.0                  # fraction of the feature error corrected per frame
slide_frac: 0.4            # along the light ray, close this fraction of the remaining image distance per frame
waypoint_frac: 0.3         # before the shadow shows, aim this image fraction from the target towards the light ...
waypoint_min_px: 100.0     # ... but at least this far (px at 1024)
waypoint_max_frac: 0.8     # ... and at most this fraction of the way to the light tip
descent_frac: 0.5          # descend at most this fraction of the (certified or fitted) height margin per frame
k_max_px_per_mm: 120.0     # safety prior: upper bound on the tip–shadow gap per mm of height (px at 1024)
fov_radius_frac: 0.95      # the image's field-of-view circle, radius / half frame
occlusion_px: 34.0         # gaps below this may hide under the cannula tip (px at 1024)
on_ray_px: 12.0            # |shadow − target shadow| below which a frame samples the light ray (px at 1024)
tol_px: 0.25               # arrival tolerance on the image errors (px at 1024)
tol_mm: 0.004              # arrival tolerance on the joint readings (mm)
min_clearance_mm: 0.05     # retina guard: floor above the extrapolated retina
retinal_px: 1.0            # target and target shadow marked closer than this: a retinal target (px at 1024)
fit_weight_px: 20.0        # light-ray fit weights 1/(|d| + this)² (px at 1024)
low_mm: 1.0                # endgame: below this height above the goal ...
lateral_slack_mm: 0.1      # ... no descent with a larger lateral error
max_blind_descent_mm: 10.0 # total descent allowed before any shadow was seen
shadow_patience: 30        # frames with the shadow lost mid-approach before giving up (outcome lost)
limit_patience: 4          # frames a joint ignores its command before giving up (joint limit)
max_samples: 48
beta_prior_weight: 1.0e-4  # ridge holding the refitted 1/k_z near the shadow Jacobian's value
unc_sigmas: 3.0            # ... and at least this many standard errors of the fitted end (noise)
linear_unc_frac: 0.05      # uncertainty of a linear-only ray fit: this fraction of the extrapolated height (raises the retinal goal)
widen_ratio: 1.0           # back up the light ray when its samples span less than this × the distance left
max_widen: 2
max_retreats: 3            # retreats without a new light-ray sample before giving up (degenerate light)
sample_patience: 0         # frames with the shadow seen (outside the endgame) and no new light-ray sample before giving up as a degenerate light (light_control=auto moves the light; 0: never)
retreat_lateral_frac: 0.25  # a retreat (up the camera ray) moves sideways at most this x its rise (0: no bound); on 1926 oracle rows as before, under 2 px noise + 1 frame latency one more landing (docs/RESULTS.md)
lost_patience: 5           # frames without the cannula before giving up
# perception noise (learned perception): expected keypoint noise std (px at 1024; widens the arrival
# tolerance and the endgame's uncertainty), the α of the motion-compensated feature filter (1 = none),
# frames a vanished shadow is waited for (no blind motion), shortest move that updates a Jacobian
noise_px: 0.0
filter_gain: 1.0
dropout_frames: 1
broyden_min_step_mm: 0.01
# measured noise and latency (no setting needed: servo measures both). Keypoint noise σ comes from the
# residuals of the tip's projective model (image ≈ DLT camera of the joint-measured tip offset); above
# noise_floor_px servo denoises the tip with that model, fits the shadow locally, holds still to average
# before light-ray samples, and ends the ray at its crossing with the camera ray through the target.
# Latency: the first move's delay is measured; later frames that cannot show the last move yet are
# waited out (no decision, no Jacobian update). Actuation noise: measured from the executed steps.
noise_floor_px: 0.6        # σ below this (px at 1024): the noise-free logic, unchanged
retinal_noise_floor_px: 0.0  # ... for a retinal target (px at 1024; 0: noise_floor_px). σ is the tip's noise only; a
                           # retinal target's floor rests on its shadow tip too (a net's: ~0.8 px std at 512 by the target)
noise_sigmas: 3.0          # noise-aware tolerances: this many standard errors
tip_model_min_n: 10        # frames before the tip's projective model is fitted
tip_model_span_mm: 0.3     # ... and √n × the samples' spread in their least explored direction
max_tip_samples: 300
max_shadow_samples: 80
shadow_curvature_px: 16.0  # noisy shadow fit: affine model error per mm² (px at 1024)
shadow_prior_frac: 0.3     # ... B's prior std as a fraction of its rms entry
broyden_noise_k: 4.0       # noisy Broyden gain |J dv|² / (|J dv|² + k·2σ²)
max_latency_frames: 4      # frames a move may take to show before it counts as not executed
settle_mm: 0.01            # noisy: hold still before a light-ray sample until its height std is below this ...
settle_max_frames: 8       # ... for at most this many frames
sample_px: 4.0             # noisy: light-ray samples within this of the target shadow (px at 1024)
noisy_max_unc_mm: 1.0      # careful: no endgame (back up the ray, then abort) while the end is less certain
rough_frac: 0.03           # measured actuation noise above this: careful samples ...
rough_sample_px: 8.0       # ... within this of the target shadow (px at 1024)
sample_floor_mm: 0.005     # careful: a light-ray sample's smallest std (mm)
correction_unc: 0.3        # careful: relative error of the samples' off-ray corrections
tight_samples: true        # the tight sample threshold (sample_px, along the light line) also without noise; false: on_ray_px (robustness light (-1, 2, -3) episode 203: a contact; docs/RESULTS.md, 2026-12-24 #3)
floating_endgame: false    # floating: a shadow lost on the light ray (on the target shadow) ends on the joints (endgame) at any tip-shadow gap
along_line_samples: false  # true: the tight sample (and arrival) threshold on the shadow's along-line error only; across the line within on_ray_px
probe_missing_axes: false  # true: shadow probes keep the moves that showed the shadow and probe the axes they miss
floating_stub_shadow: false # true: for a floating target a rim stub's shadow tip counts as seen
retinal_stub_px: 0.0       # > 0: for a retinal target too, within this of the target shadow and this far from the cannula tip (px at 1024; 0: never)
retinal_across_px: 0.0     # retinal, with along_line_samples: a sample's across-line bound (px at 1024; 0: on_ray_px)
floating_across_px: 0.0     # floating, with along_line_samples: a sample's across-line bound, and the near-end radius (px at 1024; 0: on_ray_px)
floating_guard_patience: 0  # floating: the slide's floor set aside after this many guarded frames since the last sample (0: never)
floating_endgame_shadow_px: 0.0  # floating endgame: its shadow seen this far (px at 1024) or more beyond the target shadow along the light line, the tip on the target, lowers the goal to v_z - f3 / k_z (never raises it; 0: off; 12 in servo_learned_calibrated, docs/RESULTS.md)
endgame_samples: false      # retinal: light-ray samples also in the endgame (the shadow still seen beyond the target shadow); in servo_learned_calibrated on 500: retinal 0.2211 -> 0.2074 mm, one landing fewer (2026-12-22 #3); with retinal_perspective_mm 0.1597 -> 0.1546 mm, the same outcomes (2026-12-24 #5; neither set there, docs/RESULTS.md)
extrap_unc_frac: 0.0        # retinal: the floor's uncertainty at least this x the height the light-ray fit extrapolates below its lowest sample (0: off; 0.15 in experiment=servo_learned_calibrated)
retinal_perspective_mm: 0.0 # retinal: light-ray fits in the exact perspective of a straight line, the microscope this far (mm) above the end, instead of a free d^2 term (0: off)
retinal_cert_check: false     # retinal: a light-ray fit ending above the retina the visible gap certifies (gap / k_max below the tip, gap > 3 x occlusion_px) is not used
dead_reckoning: true       # a lost shadow: descend only within the last visible certificate less the descent since
second_opinion: true       # retinal floor also above the light ray × camera ray end, when that is higher
floor_two_fits: true       # measured keypoint noise (learned perception): retinal floor above both the careful and the plain light-ray fit
two_fits_sigma_px: 0.3     # ... when the measured σ is above this (px at 1024; oracle keypoints ≈ 0: unchanged)
two_fits_max_sigma_px: 20.0 # ... and not above this (px at 1024; 20, the largest allowed: no cap in practice)
two_fits_max_alt_unc_mm: 0.0 # ... and only if the other fit is that certain (mm; 0: no bound). 0.5 in experiment=servo_learned_calibrated
parallel_sin: 0.1          # light ray this close to the view direction (sine): degenerate light (abort reason)
near_light_px: 100.0       # enabling shadow: no blind descent while the tip's image is this close to the light's (px at 1024)
shadow_gap_px: 40.0        # no shadow tip, but shadow pixels this close to the tip (learned perception): low, back up (px at 1024)
