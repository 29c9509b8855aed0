"""``controller=servo`` settings: mm, px at 1024 px (scaled to the frame), frames. One source of defaults."""

from __future__ import annotations

from dataclasses import dataclass

from eyels.config_keys import check_ranges, num
from eyels.control.base import ControlConfigError, check


@dataclass(frozen=True)
class ServoConfig:
    """The servo's settings (their ranges are checked before any work)."""

    # the approach
    standoff_mm: float = num(0.10, 0.0, 2.0, "mm")  # a retinal target: stop this far above it
    min_clearance_mm: float = num(0.08, 0.0, 2.0, "mm")  # retinal floor: this far above the light ray's fitted end
    probe_mm: float = num(0.3, 0.01, 1.0, "mm")  # the three probing moves of the tip's Jacobian
    shadow_probe_mm: float = num(0.2, 0.01, 1.0, "mm")  # ... and of the shadow's
    gain: float = num(1.0, 0.05, 1.0)  # fraction of the tip's error across the light line corrected per frame
    slide_frac: float = num(0.4, 0.05, 1.0)  # along the light ray, close this fraction of the image distance per frame
    waypoint_frac: float = num(0.3, 0.0, 0.8)  # before the shadow shows, aim this fraction from the target to the light
    waypoint_min_px: float = num(100.0, 0.0, 1024.0, "px at 1024")  # ... at least this far
    waypoint_max_frac: float = num(0.5, 0.0, 0.9)  # ... at most this fraction of the way to the light tip
    low_mm: float = num(1.0, 0.01, 10.0, "mm")  # endgame: below this height above the goal ...
    lateral_slack_mm: float = num(0.1, 0.001, 5.0, "mm")  # ... no descent with a larger lateral error
    # image thresholds
    occlusion_px: float = num(34.0, 1.0, 200.0, "px at 1024")  # gaps below this may hide under the cannula tip
    on_ray_px: float = num(12.0, 1.0, 200.0, "px at 1024")  # the shadow this near the target shadow: on the ray
    sample_px: float = num(4.0, 0.5, 200.0, "px at 1024")  # a light-ray sample: the shadow this near along the line
    rough_sample_px: float = num(8.0, 0.5, 200.0, "px at 1024")  # ... with a rough robot
    floating_across_px: float = num(16.0, 1.0, 200.0, "px at 1024")  # ... and across it (a floating target)
    retinal_across_px: float = num(20.0, 1.0, 200.0, "px at 1024")  # ... (a retinal target)
    retinal_stub_px: float = num(60.0, 0.0, 200.0, "px at 1024")  # a retinal rim stub counts this near the target
    #                                                                 shadow and this far from the tip (0: never)
    endgame_shadow_px: float = num(12.0, 0.0, 200.0, "px at 1024")  # floating endgame: a shadow this far beyond the
    #                                                                  target shadow lowers the goal (0: never)
    tol_px: float = num(0.25, 0.01, 200.0, "px at 1024")  # arrival tolerance on the image errors
    tol_mm: float = num(0.004, 1e-4, 0.5, "mm")  # arrival tolerance on the joint readings
    fit_weight_px: float = num(20.0, 1.0, 200.0, "px at 1024")  # light-ray fit weights 1/(|d| + this)²
    # the light ray's fit and its uncertainty
    max_samples: int = num(48, 4, 1000, integer=True)
    beta_prior_weight: float = num(1e-4, 0.0, 1.0)  # ridge holding the refitted 1/k_z near the shadow Jacobian's
    unc_sigmas: float = num(3.0, 1.0, 10.0)  # uncertainties: this many standard errors
    linear_unc_frac: float = num(0.05, 0.0, 1.0)  # a linear fit's uncertainty: this fraction of its extrapolation
    extrap_unc_frac: float = num(0.15, 0.0, 1.0)  # retinal floor: at least this × the height extrapolated
    two_fits_sigma_px: float = num(0.3, 0.0, 20.0, "px at 1024")  # measured noise above this: floor above both fits
    two_fits_max_alt_unc_mm: float = num(0.5, 0.0, 100.0, "mm")  # ... unless the other is less certain (0: any)
    widen_ratio: float = num(1.0, 0.0, 10.0)  # back up the ray when its samples span less than this × what is left
    max_widen: int = num(2, 0, 100, integer=True)
    parallel_sin: float = num(0.1, 0.0, 0.99)  # a light ray this close to the view direction: degenerate
    retreat_lateral_frac: float = num(0.25, 0.0, 10.0)  # a retreat moves sideways at most this × its rise (0: any)
    # outliers: a keypoint farther than this from where its Jacobian puts it since its last accepted frame is held
    innovation_px: float = num(16.0, 1.0, 1000.0, "px at 1024")  # ... this many px ...
    innovation_frac: float = num(0.5, 0.0, 10.0)  # ... + this × the predicted image motion + noise_sigmas·√2·σ
    innovation_frames: int = num(2, 1, 100, integer=True)  # ... unless rejected this many frames in a row (a new track)
    # patience (frames)
    shadow_patience: int = num(30, 1, 10_000, integer=True)  # the shadow lost mid-approach
    limit_patience: int = num(4, 1, 10_000, integer=True)  # a joint ignoring its commands (a limit)
    lost_patience: int = num(5, 1, 10_000, integer=True)  # the cannula not visible
    max_retreats: int = num(3, 1, 100, integer=True)  # retreats without a new light-ray sample
    sample_patience: int = num(200, 10, 10_000, integer=True)  # the shadow seen, no new light-ray sample
    guard_patience: int = num(20, 1, 10_000, integer=True)  # floating: the floor set aside after this many guards
    dropout_frames: int = num(1, 0, 100, integer=True)  # a shadow gone for this many frames: waited for
    # measured noise, latency and actuation noise
    broyden_min_step_mm: float = num(0.01, 0.0, 1.0, "mm")  # shorter moves do not update a Jacobian
    noise_floor_px: float = num(0.6, 0.01, 20.0, "px at 1024")  # measured keypoint σ above this: noisy
    noise_sigmas: float = num(3.0, 1.0, 10.0)  # noise-aware tolerances: this many standard errors
    tip_model_min_n: int = num(10, 8, 10_000, integer=True)  # frames before the tip's projective model is fitted
    tip_model_span_mm: float = num(0.3, 0.0, 5.0, "mm")  # ... and √n × its least explored spread
    max_tip_samples: int = num(300, 16, 10_000, integer=True)
    max_shadow_samples: int = num(80, 8, 10_000, integer=True)
    shadow_curvature_px: float = num(16.0, 0.01, 1000.0, "px/mm² at 1024")  # noisy shadow fit: affine model error
    shadow_prior_frac: float = num(0.3, 0.01, 10.0)  # ... its Jacobian's prior std / its rms entry
    broyden_noise_k: float = num(4.0, 0.0, 100.0)  # noisy Broyden gain |J dv|² / (|J dv|² + k·2σ²)
    max_latency_frames: int = num(4, 0, 100, integer=True)  # frames a move may take to show
    settle_mm: float = num(0.01, 1e-4, 1.0, "mm")  # noisy: hold still before a sample until its std is below this
    settle_max_frames: int = num(8, 0, 1000, integer=True)  # ... for at most this many frames
    noisy_max_unc_mm: float = num(1.0, 0.01, 10.0, "mm")  # noisy: no endgame on an end less certain than this
    rough_frac: float = num(0.03, 1e-4, 1.0)  # measured actuation noise above this: careful samples
    sample_floor_mm: float = num(0.005, 1e-5, 1.0, "mm")  # careful: a sample's smallest std
    correction_unc: float = num(0.3, 0.0, 10.0)  # careful: relative error of the samples' off-ray corrections

    def validate(self) -> "ServoConfig":
        check_ranges(self, "controller", ControlConfigError)
        check(self.min_clearance_mm <= self.standoff_mm, "controller.min_clearance_mm", self.min_clearance_mm,
              f"[0, standoff_mm = {self.standoff_mm}]")
        check(self.waypoint_frac <= self.waypoint_max_frac, "controller.waypoint_max_frac", self.waypoint_max_frac,
              f"[waypoint_frac = {self.waypoint_frac}, 0.9]")
        check(self.tip_model_min_n <= self.max_tip_samples, "controller.tip_model_min_n", self.tip_model_min_n,
              "[8, max_tip_samples]")
        return self
