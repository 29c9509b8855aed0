"""``controller=servo``: uncalibrated visual servoing on the tip and its shadow, landing along the light ray.

Inputs per frame: the Observation's pixels (tip, shadow tip, hand marks) and the robot's own joint
readings (``obs.joints``): never 3-D scene truth, the camera or the light position.

Features: e_tip = tip − target and e_sh = shadow_tip − target_shadow (px). Their image Jacobians
A and B (2×3 each, px per mm of tip displacement in the trocar frame of the joint readings) are
estimated online: three probing moves for A at the start (down, then towards the target along x and
y), three for B when the shadow first shows, then Broyden updates on every move. Working in the
tip's Cartesian offset keeps both nearly constant; exact RCM inverse kinematics turns a planned tip
displacement into (ΔR, ΔV, ΔH).

The idea (the paper's theorem, used uncalibrated): e_sh = 0 puts the tip on the light ray through
the target (its shadow sits on the target's shadow); B's null direction is that ray. The primary
task drives e_sh → 0; the secondary slides the tip along the ray until e_tip → 0, where the tip is
at the target. Along the ray the tip's 3-D position (from the joints) is an affine function of its
image distance d to the target, so :func:`eyels.control.depth.fit_ray_end` extrapolates the ray's
end — the target — even after the shadow hides under the cannula (a retinal target's shadow always
does, ~13 px at 512 before contact). Retinal targets then stop ``standoff_mm`` above that end.

Phases (``Command.phase``): ``probe`` → ``enable_shadow`` (tip servo + certified descent until the
shadow shows) → ``probe_shadow`` → ``slide`` (two-task servo) → ``endgame`` (the shadow hidden near the
end: descend on the joint readings to the extrapolated goal while the tip image stays on the target)
→ ``arrive``. ``hold`` when the cannula is missing (no blind motion; ``lost`` after ``lost_patience``).

Safety, by priority: (1) the retina guard — never below the extrapolated retina + ``min_clearance_mm``
(retinal targets), and never descend more than ``descent_frac`` of the certified height margin: gap /
``k_max`` while the shadow shows (``k_max`` bounds the gap's px per mm of height), d_exit / ``k_max``
before it first shows (d_exit = distance from the tip to the field-of-view rim along the light line:
a shadow nearer than that would be visible); (2) no descent while low and off the target's ray;
(3) every step ≤ ``max_step_mm``; a joint that stops following commands (a limit) aborts; a retreat's
sideways part ≤ ``retreat_lateral_frac`` × its rise (below).
Pixel thresholds are given at 1024 px and scaled by :func:`eyels.control.base.scale_px`.

Imperfect perception and robots (measured, not configured):

- *Latency.* The first move's delay (frames until the joints show it) is measured. With latency, a
  frame whose joints have not made the last commanded step yet is a still frame of the old pose: it
  is averaged into the estimators, the robot holds (phase ``wait``), and nothing is decided or
  updated on it. Without latency nothing changes.
- *Keypoint noise.* Every frame's (joint-measured tip offset, tip pixel) pair feeds a projective
  model of the tip's image (:mod:`eyels.control.projective`); its residuals give the keypoint noise
  σ (≈ 0 for oracle keypoints). Above ``noise_floor_px`` (for a retinal target ``retinal_noise_floor_px``
  when set: σ is the tip's noise alone, and a retinal target's floor rests on its shadow tip too) servo
  is *noisy*: the tip and A come from the model, the shadow and B from a locally weighted affine fit of
  the recent shadow samples, the tolerances widen to ``noise_sigmas`` standard errors, the robot holds
  still (``settle``) to average before each light-ray sample, and the ray's end is where the 3-D light
  ray (the samples) crosses the camera ray through the target (exact perspective, no extrapolation in d), with a propagated
  uncertainty that raises the retinal floor. An end that stays too uncertain is never descended to
  (abort; a light ray nearly along the view direction is reported as a degenerate light). With σ above
  ``two_fits_sigma_px`` (learned keypoints sit near the noise floor, where servo can flip between the two
  fits) the retinal floor lies above both the careful and the plain fit (``floor_two_fits``).
- *Actuation noise* (executed steps ≠ commanded): measured from the joint readings; above
  ``rough_frac`` the light-ray samples are taken closer to the target shadow (``careful``).
- A shadow lost mid-approach is descended on only within its last visible certificate less the
  descent since (joints): the light cone may not cover the whole view.
- *A segmenter's keypoints* (two options, off by default, on in ``experiment=servo_learned_calibrated``):
  ``along_line_samples`` — where the tight sample threshold applies, only the shadow's error *along* the light
  line must be small; across it, up to ``on_ray_px``, is the keypoints' inconsistency (the tip's bias magnified
  in its shadow, the shadow tip's own bias), which no motion removes and which carries no depth.
  ``floating_endgame`` — a floating target's shadow lost on the light ray (the slide holds it on the target
  shadow, against which a segmenter loses its cap) ends on the joints as a retinal one does, at any gap.
  ``probe_missing_axes`` — the shadow's probes go round z, x, y, and a probe whose next frame misses the
  shadow yields no move; three recorded moves that do not span the three axes (z, x, z) were dropped and
  probing began again, so a shadow a segmenter loses now and then ran out of probes. With the option the
  recorded moves are kept (the last six) and the next probe goes along the first axis none of them covers.
  ``floating_stub_shadow`` — for a floating target a rim stub's shadow tip counts as seen (for a retinal
  one not by this option: its 1–4 px bias puts the extrapolated retina too low). The floating target's shadow
  near the view's rim is where the slide must hold the shadow, and there only a stub is seen.
  ``retinal_stub_px`` — for a retinal target 20–35 px (at 512) inside the rim the shadow's band leaves the view
  right behind its cap, and the slide cycled for 1500 frames between a pose with the shadow short of the target
  shadow and one with a stub there, not seen (benchmark 55, 441, 453, on exact masks too). With the option (and
  ``perception.features.stub_ellipse``, which takes the stub's bias away) a retinal target's rim stub (placed
  from its cap, not on the light line: those were 12–16 px off on benchmark 301) counts while it lies within
  that distance (px at 1024) of the target shadow, the slide's goal, and at least that far from the cannula
  tip. Nearer the tip the cannula covers part of its cap (the stub's tip 3–13 px off on those episodes); far
  from the target shadow a stub is the shadow entering the view, where the net's stubs are up to 19 px off
  (benchmark 33, 132, 199, 321, 170–425 px from the target shadow at 512).
  ``floating_across_px`` — for a floating target, with ``along_line_samples``, the across-line bound (px at 1024)
  instead of ``on_ray_px`` (and the near-end test's radius, if larger): with the tip on the light line, a
  segmenter's shadow 7 px (at 512) across it left every frame unsampled and the slide still (benchmark episodes
  139, 414). Retinal targets keep ``on_ray_px`` unless ``retinal_across_px`` > 0: the same bound for them (the net's
  shadow tip by the target shadow 7–9 px at 512 across the line: benchmark 143, 154, 401, stuck or lost).
  ``floating_guard_patience`` — for a floating target, the slide's floor (the light-ray fit's end less the standoff)
  is set aside after this many guarded frames without a new light-ray sample, until the next one: the shadow kept
  asking to descend past a fit whose end lay 0.5 mm too high (episode 69). A retinal target's floor always holds.
  ``floating_endgame_shadow_px`` — for a floating target, in the endgame (descending on the joints to the light-ray
  fit's end, the tip's image on the target): a shadow seen this far (px at 1024) or more beyond the target shadow
  along the light line, its full cap (no stub), says the tip is still f3 / k_z above the target along the camera
  ray, and lowers the goal there; kept for the rest of the endgame (the shadow hides again by the target shadow).
  Never raised and never from a stub: on the benchmark 500 (the net) raising it moved 209, 357, 210, 230 and 341
  0.1–0.4 mm off, and a stub 29 px off the truth put 227 0.6 mm low; as it is, at 12 px, six floating landings of
  the 500 change, all nearer the target (docs/RESULTS.md, 2026-12-24 #6).
  ``endgame_samples`` — for a retinal target, light-ray samples also in the endgame: with the tip's image on the target
  (within ``on_ray_px``) and its shadow seen beyond the target shadow along the light line (across it within
  ``on_ray_px``), the frame is a sample at d ≈ 0 whose offset f3 / k_z lies along the camera ray; β, fitted with the
  ray, scales it. They are the samples closest to the retina (a shadow that still shows 12–17 px from the tip at 512).
  They are flagged (the samples' 11th column): the test that the fit's end lies below its samples and the careful
  fit's off-ray correction error (β's error is in the end's own standard error there) leave them out.
  ``retinal_cert_check`` — for a retinal target, a light-ray fit whose end (the extrapolated retina) lies above the
  retina the visible gap certifies (``h_cert`` = gap / ``k_max`` or the measured secant's bound, below the tip), while
  that gap is over 3 × ``occlusion_px``, is wrong and sets neither goal nor floor; the slide goes on, its descent
  bounded by the certificate. Three samples far from the end (benchmark episode 265, 78–107 px at 512) put the end
  3 mm above the retina; the tip, already below that fit's floor, landed there, 2.7 mm above the retina.
  ``sample_patience`` — with the shadow seen, outside the endgame, this many frames in a row without a new light-ray
  sample abort as a degenerate light (the robust wrapper's light move; ``lost`` once its moves are used up): a slide
  held at its waypoint with the net's shadow tip 20 px (at 512) across the light line (held-out seed 2028, episode
  117), or a limit cycle of ``slide``, ``hold`` and ``shadow_lost`` (benchmark 200 on exact masks) spent the whole step
  budget. Landings went up to 120 frames (learned) and over 200 (exact masks, benchmark 154) without a sample.
  ``retreat_lateral_frac`` — a retreat rises 0.5 ``max_step_mm`` up the camera ray, its sideways part from A (the
  tip's image kept still), and that part is at most this fraction of the rise (0.25; 0: no bound). The vertical is the
  microscope's axis (the paper's assumption 3), so a camera ray leaves it by a few percent; more is a tip Jacobian
  gone wrong. With four light moves (``light_control.max_moves=4``) benchmark episode 393's net tip stayed within
  13 px (at 512; the true tip's 6 mm are 270 px) while seven retreats in 12 frames walked the tip sideways and out of
  the eye (a contact).
  ``extrap_unc_frac`` — for a retinal target, the floor's uncertainty at least this fraction of the height the
  light-ray fit extrapolates below its lowest sample (0: off), less where the nearest sample lies within half the
  samples' span of the end (:func:`extrapolation_unc`). With learned keypoints the end's error grows with that
  height (benchmark, the last fits of 883 retinal landings, linear: error / height's low 5 % at −0.09, −0.10 to −0.12
  with the nearest sample over half the span from the end), beyond the 5 % that ``linear_unc_frac`` gives a linear
  fit: benchmark episode 513's 9 samples lay 1.8–3.4 mm above the retina, its fit ended 0.19 mm too low and its
  floor's uncertainty was 0.10 mm (a contact).
  ``retinal_perspective_mm`` — for a retinal target, every light-ray fit in the exact perspective of a straight line
  seen by a pinhole this far (mm) above its end, P(d) = end + w1·d / (1 + w1_z·d / Z) (:func:`depth.fit_ray_end`),
  instead of the free d² term once the samples cover 60 % of the way: as many unknowns as an affine fit, and no third
  3-vector to extrapolate the keypoints' noise with. On the net's last fits of 131 benchmark retinal episodes the end's
  mean |error| went 0.128 → 0.077 mm (an affine fit: 0.089), and it hardly depends on Z (60–300 mm: 0.076–0.083).
  The uncertainty is then a linear fit's (``linear_unc_frac`` of the extrapolated height, ``unc_sigmas`` standard
  errors). Z is the microscope's working distance, an instrument constant (the scene's camera is 100 mm above the
  eye's centre, 112 mm above the retina). Floating targets keep the d² term (with the model their |dz| was worse).
  Measured and not set (``experiment=servo_learned_calibrated`` with 112, docs/RESULTS.md 2026-12-24 #5): benchmark
  500 retinal 0.1906 → 0.1597 mm, but on all 1926 a contact (episode 1906): the other light-ray fit's d² term, whose
  disagreement with the affine one had been the floor's margin there, is gone too; with that fit kept for the floor
  1906 lands, and the 500's retinal figure is 0.1863 mm (with ``endgame_samples`` and ``extrap_unc_frac`` 0.09 too).
  ``tight_samples`` (on) — a light-ray sample, and progress along the ray, need the shadow within ``sample_px`` of
  the target shadow along the light line also with exact keypoints (across it ``on_ray_px`` holds, as with
  ``along_line_samples``; with noise the tight threshold applies anyway). A sample's offset
  f3 is moved onto the ray by f3 / k_z along the camera ray, k_z from the shadow's Jacobian B; a light close above the
  tip's start (the robustness sweep's (−1, 2, −3), benchmark scene 203) has B probed where the shadow's gain is
  several times the one near the retina, the slide then trails the target shadow by a steady 4.4 px (at 512), its
  samples lie up to 0.36 mm off the ray with corrections of a quarter of that, and β, refitted with the ray, is not
  identifiable from a constant offset: the quadratic fit (rms 0.0003 mm) ended 0.17 mm below the retina (a contact;
  the same samples moved onto the true ray end within 0.002 mm). With the tight threshold the slide waits until the
  shadow is on the target shadow, and the samples need almost no correction. Along the line only: the across-line
  bound too stalled floating targets with the net's keypoints (servo's defaults, ``experiment=demo_servo_defaults``: 6 → 4 of 8
  landings), whose shadow tip lies a few px across the line where its noise estimate is below the floor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from eyels.control import depth, jacobian, projective, rcm
from eyels.control.base import check, config_from_mapping, scale_px
from eyels.contracts import Command
from eyels.geometry import ray_exit_distance, unit_2d
from eyels.contracts import Observation
from eyels.perception.observation import marks_retinal, without_stub_shadow


@dataclass(frozen=True)
class ServoConfig:
    """``controller=servo`` settings: mm, px at 1024 px, frames."""

    standoff_mm: float = 0.10  # retinal targets: stop this far above the retina
    max_step_mm: float = 0.5  # bound on the tip displacement per frame
    probe_mm: float = 0.3  # the three probing moves for the tip's Jacobian
    shadow_probe_mm: float = 0.2  # the three probing moves for the shadow's Jacobian
    gain: float = 1.0  # fraction of the feature error corrected per frame
    slide_frac: float = 0.4  # along the light ray, close this fraction of the remaining image distance per frame
    waypoint_frac: float = 0.3  # before the shadow shows, aim this image fraction from the target towards the light
    waypoint_min_px: float = 100.0  # ... but at least this far (px at 1024), so steep light rays are sampled too
    waypoint_max_frac: float = 0.8  # ... and at most this fraction of the way to the light tip's image
    descent_frac: float = 0.5  # descend at most this fraction of the height margin per frame
    k_max_px_per_mm: float = 120.0  # upper bound on the gap's px per mm of height, at 1024 px (safety prior)
    fov_radius_frac: float = 0.95  # image field-of-view circle radius / half frame
    occlusion_px: float = 34.0  # gaps below this may hide under the cannula tip (radius ≈ 26 px at 1024)
    on_ray_px: float = 12.0  # |e_sh| below which a frame is a sample of the light ray (corrected onto it by B)
    tol_px: float = 0.25  # arrival: |e_tip| (and |e_sh| while the shadow shows)
    tol_mm: float = 0.004  # arrival on the joint readings: |z − z_goal|
    min_clearance_mm: float = 0.05  # retina guard: floor above the extrapolated retina
    retinal_px: float = 1.0  # target and target shadow marked closer than this: a retinal target
    fit_weight_px: float = 20.0  # ray-fit weights 1/(|d| + this)², px at 1024
    low_mm: float = 1.0  # endgame: "low" below this height above the goal ...
    lateral_slack_mm: float = 0.1  # ... where no descent happens with a larger lateral error
    max_blind_descent_mm: float = 10.0  # total descent allowed before any shadow was seen
    shadow_patience: int = 30  # frames with the shadow lost mid-approach before giving up
    limit_patience: int = 4  # frames a joint ignores its command before giving up (joint limit)
    max_samples: int = 48
    beta_prior_weight: float = 1e-4  # ridge (mm² per (mm/px)² of β) holding the refitted 1/k_z near B's value
    unc_sigmas: float = 3.0  # ... and at least this many standard errors of the fitted end (noise)
    linear_unc_frac: float = 0.05  # uncertainty of a linear-only ray fit: this fraction of the extrapolated height
    retinal_perspective_mm: float = 0.0  # retinal: light-ray fits in the exact perspective of a line, the microscope this far (mm) above the end (0: a free d² term)
    widen_ratio: float = 1.0  # back up the light ray when its samples span less than this × the distance left
    max_widen: int = 2  # ... at most this many times
    max_retreats: int = 3  # retreats without progress before giving up (degenerate light)
    lost_patience: int = 5  # frames with no cannula before giving up
    # perception noise (learned perception): keypoint noise std expected (px at 1024), the α of the
    # motion-compensated feature filter (1 = none), frames a vanished shadow is waited for, and the
    # shortest move that updates a Jacobian (shorter ones carry mostly noise)
    noise_px: float = 0.0
    filter_gain: float = 1.0
    dropout_frames: int = 1
    broyden_min_step_mm: float = 0.01
    # measured noise (keypoint noise σ from the tip's projective model, eyels.control.projective) and
    # latency (frames before a move shows in the joint readings and the image)
    noise_floor_px: float = 0.6  # σ below this (px at 1024): the noise-free logic, unchanged
    retinal_noise_floor_px: float = 0.0  # ... for a retinal target (px at 1024; 0: noise_floor_px)
    noise_sigmas: float = 3.0  # noise-aware tolerances: this many standard errors of the estimates
    tip_model_min_n: int = 10  # frames before the tip's projective model is fitted
    tip_model_span_mm: float = 0.3  # ... and √n × the samples' spread (std, mm) in their least explored direction
    max_tip_samples: int = 300
    max_shadow_samples: int = 80
    shadow_curvature_px: float = 16.0  # noisy shadow fit: the affine model's error per mm² of distance (px at 1024)
    shadow_prior_frac: float = 0.3  # ... and B's prior std, as a fraction of its rms entry
    broyden_noise_k: float = 4.0  # noisy Broyden gain |J dv|² / (|J dv|² + k·2σ²)
    max_latency_frames: int = 4  # frames a move may take to show before it counts as not executed
    settle_mm: float = 0.01  # noisy: hold still before a light-ray sample until its height std is below this ...
    settle_max_frames: int = 8  # ... for at most this many frames
    sample_px: float = 4.0  # noisy: a light-ray sample needs |shadow − target shadow| below this (px at 1024) ...
    noisy_max_unc_mm: float = 1.0  # noisy: the endgame needs the ray end this certain (else back up the ray)
    tight_samples: bool = True  # light-ray samples (and progress along the ray) only within sample_px along the light line, also without noise
    correction_unc: float = 0.3  # careful: relative error of the samples' off-ray corrections (in the end's uncertainty)
    near_light_px: float = 100.0  # enabling shadow: no blind descent with the tip's image this close to the light's
    shadow_gap_px: float = 40.0  # no shadow tip but shadow pixels this close to the tip (obs.info, learned perception): low
    dead_reckoning: bool = True  # a lost shadow: descend only within the last visible certificate (joints)
    second_opinion: bool = True  # retinal floor also above the light ray × camera ray end (tip model), when higher
    floor_two_fits: bool = True  # measured keypoint noise: the retinal floor above both the careful and the plain fit
    two_fits_sigma_px: float = 0.3  # ... above this σ (px at 1024; oracle keypoints ≈ 0: unchanged)
    two_fits_max_sigma_px: float = 20.0  # ... and up to this σ (px at 1024; 20, the largest allowed: no cap)
    two_fits_max_alt_unc_mm: float = 0.0  # ... and only if the other fit's uncertainty is within this (mm; 0: no bound)
    parallel_sin: float = 0.1  # a light ray this close to the view direction (sine) is a degenerate light
    rough_frac: float = 0.03  # measured actuation noise (relative std of executed steps) above this: careful samples
    rough_sample_px: float = 8.0  # ... within this of the target shadow (px at 1024)
    sample_floor_mm: float = 0.005  # careful: a light-ray sample's smallest std (mm)
    floating_endgame: bool = False  # floating: a shadow lost on the light ray ends on the joints (endgame), at any gap
    along_line_samples: bool = False  # the tight sample threshold on the shadow's along-line error only (across: on_ray_px)
    probe_missing_axes: bool = False  # shadow probes: keep the moves that showed it, probe the axes they miss
    floating_stub_shadow: bool = False  # floating targets: a rim stub's shadow tip counts as seen
    retinal_stub_px: float = 0.0  # retinal targets: ... within this of the target shadow, this far from the tip (px at 1024; 0: never)
    retinal_across_px: float = 0.0  # retinal: along_line_samples' across-line bound (px at 1024; 0: on_ray_px)
    floating_across_px: float = 0.0  # floating: along_line_samples' across-line bound, near-end radius (px at 1024)
    floating_guard_patience: int = 0  # floating: the floor set aside after this many guarded frames, no sample
    floating_endgame_shadow_px: float = 0.0  # floating endgame: a shadow this far beyond the target shadow lowers the goal (px at 1024; 0: off)
    endgame_samples: bool = False  # retinal: light-ray samples also in the endgame, where the shadow shows on the target
    retinal_cert_check: bool = False  # retinal: a light-ray fit whose end lies above the visible gap's certified retina is not used
    sample_patience: int = 0  # frames with the shadow seen, outside the endgame, with no new light-ray sample (0: never)
    retreat_lateral_frac: float = 0.25  # a retreat's horizontal part at most this × its rise (the camera ray is near vertical; 0: no bound)
    extrap_unc_frac: float = 0.0  # retinal floor: uncertainty at least this × the height the fit extrapolates below its lowest sample (0: off)

    def validate(self) -> "ServoConfig":
        check(0.0 <= self.standoff_mm <= 2.0, "controller.standoff_mm", self.standoff_mm, "[0, 2] mm")
        check(0.01 <= self.max_step_mm <= 2.0, "controller.max_step_mm", self.max_step_mm, "[0.01, 2] mm")
        for k in ("probe_mm", "shadow_probe_mm"):
            check(0.01 <= getattr(self, k) <= 1.0, f"controller.{k}", getattr(self, k), "[0.01, 1] mm")
        check(0.05 <= self.gain <= 1.0, "controller.gain", self.gain, "[0.05, 1]")
        check(0.05 <= self.slide_frac <= 1.0, "controller.slide_frac", self.slide_frac, "[0.05, 1]")
        check(0.0 <= self.waypoint_frac <= 0.8, "controller.waypoint_frac", self.waypoint_frac, "[0, 0.8]")
        check(self.waypoint_frac <= self.waypoint_max_frac <= 0.9, "controller.waypoint_max_frac",
              self.waypoint_max_frac, f"[waypoint_frac = {self.waypoint_frac}, 0.9]")
        check(0.05 <= self.descent_frac <= 0.95, "controller.descent_frac", self.descent_frac, "[0.05, 0.95]")
        check(1.0 <= self.k_max_px_per_mm <= 2000.0, "controller.k_max_px_per_mm", self.k_max_px_per_mm,
              "[1, 2000] px/mm at 1024 px")
        check(0.1 <= self.fov_radius_frac <= 1.5, "controller.fov_radius_frac", self.fov_radius_frac, "[0.1, 1.5]")
        for k in ("occlusion_px", "on_ray_px", "tol_px", "retinal_px", "fit_weight_px", "waypoint_min_px"):
            v = getattr(self, k)
            check(0.0 < v <= 200.0, f"controller.{k}", v, "(0, 200] px at 1024 px")
        check(0.0 < self.tol_mm <= 0.5, "controller.tol_mm", self.tol_mm, "(0, 0.5] mm")
        check(self.sample_patience == 0 or 10 <= self.sample_patience <= 10_000, "controller.sample_patience",
              self.sample_patience, "0 (never) or [10, 10000] frames")
        check(0.0 <= self.floating_endgame_shadow_px <= 200.0, "controller.floating_endgame_shadow_px",
              self.floating_endgame_shadow_px, "[0, 200] px at 1024 (0: off)")
        check(0.0 <= self.extrap_unc_frac <= 1.0, "controller.extrap_unc_frac", self.extrap_unc_frac, "[0, 1] (0: off)")
        check(self.retinal_perspective_mm == 0.0 or 20.0 <= self.retinal_perspective_mm <= 5000.0,
              "controller.retinal_perspective_mm", self.retinal_perspective_mm, "0 (off) or [20, 5000] mm")
        check(0.0 <= self.retreat_lateral_frac <= 10.0, "controller.retreat_lateral_frac", self.retreat_lateral_frac,
              "[0, 10] (0: no bound)")
        check(0 <= self.floating_guard_patience <= 10_000, "controller.floating_guard_patience",
              self.floating_guard_patience, "[0, 10000] frames (0: never)")
        check(0.0 <= self.retinal_stub_px <= 200.0, "controller.retinal_stub_px", self.retinal_stub_px,
              "[0, 200] px at 1024 (0: a retinal target's stub is never seen)")
        check(0.0 <= self.retinal_across_px <= 200.0, "controller.retinal_across_px", self.retinal_across_px,
              "[0, 200] px at 1024 (0: on_ray_px)")
        check(0.0 <= self.floating_across_px <= 200.0, "controller.floating_across_px", self.floating_across_px,
              "[0, 200] px at 1024 (0: on_ray_px)")
        check(0.0 <= self.min_clearance_mm <= self.standoff_mm or self.min_clearance_mm == 0.0,
              "controller.min_clearance_mm", self.min_clearance_mm, "[0, standoff_mm]")
        check(0.0 < self.low_mm <= 10.0, "controller.low_mm", self.low_mm, "(0, 10] mm")
        check(0.0 < self.lateral_slack_mm <= 5.0, "controller.lateral_slack_mm", self.lateral_slack_mm, "(0, 5] mm")
        check(0.0 < self.max_blind_descent_mm <= 20.0, "controller.max_blind_descent_mm",
              self.max_blind_descent_mm, "(0, 20] mm")
        for k in ("shadow_patience", "limit_patience", "lost_patience"):
            check(1 <= getattr(self, k) <= 10_000, f"controller.{k}", getattr(self, k), "[1, 10000] frames")
        check(4 <= self.max_samples <= 1000, "controller.max_samples", self.max_samples, "[4, 1000]")
        check(0.0 <= self.noise_px <= 20.0, "controller.noise_px", self.noise_px, "[0, 20] px at 1024")
        check(0.05 <= self.filter_gain <= 1.0, "controller.filter_gain", self.filter_gain, "[0.05, 1]")
        check(0 <= self.dropout_frames <= 100, "controller.dropout_frames", self.dropout_frames, "[0, 100] frames")
        check(0.0 <= self.broyden_min_step_mm <= 1.0, "controller.broyden_min_step_mm", self.broyden_min_step_mm,
              "[0, 1] mm")
        check(0.0 < self.noise_floor_px <= 20.0, "controller.noise_floor_px", self.noise_floor_px, "(0, 20] px at 1024")
        check(0.0 <= self.retinal_noise_floor_px <= 20.0, "controller.retinal_noise_floor_px", self.retinal_noise_floor_px,
              "[0, 20] px at 1024 (0: noise_floor_px)")
        check(1.0 <= self.noise_sigmas <= 10.0, "controller.noise_sigmas", self.noise_sigmas, "[1, 10]")
        check(8 <= self.tip_model_min_n <= self.max_tip_samples, "controller.tip_model_min_n", self.tip_model_min_n,
              "[8, max_tip_samples]")
        check(16 <= self.max_tip_samples <= 10_000, "controller.max_tip_samples", self.max_tip_samples, "[16, 10000]")
        check(0.0 <= self.tip_model_span_mm <= 5.0, "controller.tip_model_span_mm", self.tip_model_span_mm, "[0, 5] mm")
        check(8 <= self.max_shadow_samples <= 10_000, "controller.max_shadow_samples", self.max_shadow_samples,
              "[8, 10000]")
        check(0.0 < self.shadow_curvature_px <= 1000.0, "controller.shadow_curvature_px", self.shadow_curvature_px,
              "(0, 1000] px/mm² at 1024")
        check(0.01 <= self.shadow_prior_frac <= 10.0, "controller.shadow_prior_frac", self.shadow_prior_frac,
              "[0.01, 10]")
        check(0.0 <= self.broyden_noise_k <= 100.0, "controller.broyden_noise_k", self.broyden_noise_k, "[0, 100]")
        check(0.0 < self.settle_mm <= 1.0, "controller.settle_mm", self.settle_mm, "(0, 1] mm")
        check(0 <= self.settle_max_frames <= 1000, "controller.settle_max_frames", self.settle_max_frames,
              "[0, 1000] frames")
        check(0.0 < self.sample_px <= 200.0, "controller.sample_px", self.sample_px, "(0, 200] px at 1024")
        check(0.0 < self.noisy_max_unc_mm <= 10.0, "controller.noisy_max_unc_mm", self.noisy_max_unc_mm, "(0, 10] mm")
        check(0.0 <= self.near_light_px <= 1000.0, "controller.near_light_px", self.near_light_px, "[0, 1000] px at 1024")
        check(0.0 <= self.shadow_gap_px <= 1000.0, "controller.shadow_gap_px", self.shadow_gap_px, "[0, 1000] px at 1024")
        check(0.0 <= self.parallel_sin < 1.0, "controller.parallel_sin", self.parallel_sin, "[0, 1)")
        check(0.0 < self.rough_frac <= 1.0, "controller.rough_frac", self.rough_frac, "(0, 1]")
        check(0.0 < self.rough_sample_px <= 200.0, "controller.rough_sample_px", self.rough_sample_px,
              "(0, 200] px at 1024")
        check(0.0 < self.sample_floor_mm <= 1.0, "controller.sample_floor_mm", self.sample_floor_mm, "(0, 1] mm")
        check(0.0 <= self.two_fits_sigma_px <= 20.0, "controller.two_fits_sigma_px", self.two_fits_sigma_px,
              "[0, 20] px at 1024")
        check(self.two_fits_sigma_px <= self.two_fits_max_sigma_px <= 20.0, "controller.two_fits_max_sigma_px",
              self.two_fits_max_sigma_px, "[two_fits_sigma_px, 20] px at 1024")
        check(0.0 <= self.two_fits_max_alt_unc_mm <= 100.0, "controller.two_fits_max_alt_unc_mm",
              self.two_fits_max_alt_unc_mm, "[0, 100] mm (0: no bound)")
        check(0 <= self.max_latency_frames <= 100, "controller.max_latency_frames", self.max_latency_frames,
              "[0, 100] frames")
        return self


@dataclass(frozen=True)
class ServoMemory:
    """State between frames (tuples only: hashable, safe to replay).

    ``A``/``B`` the tip's / shadow's image Jacobians (2×3 row-major, px per mm) once probed;
    ``probes_a``/``probes_b`` the probing moves so far as (dv, dpx); ``prev`` the last frame's
    (tip px, shadow px or None, v mm, joints) and ``prev_dv`` the joint steps (Δr, Δpolar, Δazimuth) commanded then; ``samples``
    light-ray samples (x, y, z mm, d px, offset o (3, mm per unit β), 1/k_z, the sample's std mm, the tip's std px,
    1 for an endgame sample); ``goal`` the extrapolated goal (mm, trocar frame).
    """

    frame: int = 0
    A: tuple | None = None
    B: tuple | None = None
    probes_a: tuple = ()
    probes_b: tuple = ()
    prev: tuple | None = None
    prev_dv: tuple | None = None
    samples: tuple = ()
    shadow_seen: bool = False
    near_end: bool = False  # the last visible frame was on the light ray close to the target
    last_gap: float | None = None  # the last visible tip–shadow gap (px)
    last_vis: tuple | None = None  # (gap px, z mm, tip px) of the last frame with the shadow visible
    k_local: float | None = None  # measured d(gap)/dz (px per mm) from a vertical move with the shadow visible
    blind_descent_mm: float = 0.0
    goal: tuple | None = None
    endgame_goal_z: float | None = None  # floating: the endgame's goal height lowered by its shadow (mm; None: the fit's)
    lost_frames: int = 0
    widen: int = 0
    idle_frames: int = 0
    probes_b_issued: int = 0
    filt: tuple | None = None  # motion-compensated filtered (tip px, shadow px or None)
    shadow_gone: int = 0  # frames since the shadow was last visible
    retreats: int = 0  # retreats in a row without a new light-ray sample: since the sample ...
    retreat_ref: tuple | None = None  # ... retreat_ref (None: none yet)
    shadow_lost_frames: int = 0
    stalled_frames: int = 0
    tip_samples: tuple = ()  # (v mm ×3, tip px ×2) of every frame: the tip's projective model
    sigma: float = 0.0  # the keypoint noise in use (px of the frame)
    sigma_fit: float | None = None  # the tip model's last residual σ (px)
    sh_samples: tuple = ()  # noisy: (v mm ×3, shadow tip px ×2) of the recent frames with a shadow
    latency: int | None = None  # frames the first move took to show (None: no move yet)
    waits: int = 0  # still frames waited for the last move
    wait_ref: tuple | None = None  # joints of the last waited frame
    h_vis: tuple | None = None  # (certified height mm, z mm) of the last frame with the shadow visible
    act_sq: float = 0.0  # Σ (relative deviation of an executed joint step)² ...
    act_n: int = 0  # ... over this many steps
    settle: int = 0  # still frames held in a row to average the noise
    guarded: int = 0  # slide frames the floor held since the last light-ray sample (floating_guard_patience:
    guard_ref: tuple | None = None  # ... that sample; a floating target's floor is set aside while the count is up)
    unsampled: int = 0  # sample_patience: frames counted since the light-ray sample ...
    unsampled_ref: tuple | None = None  # ... unsampled_ref (None: none yet)
    phase: str = "probe"


@dataclass(frozen=True)
class _Px:
    size: int
    k_max: float
    occ: float
    on_ray: float
    tol: float
    wfit: float
    fov: float


def _thresholds(cfg: ServoConfig, size: int) -> _Px:
    # with noise, the filtered error's steady-state std is σ·sqrt(α / (2 − α)): tolerate 3 of those
    noise = cfg.noise_px * math.sqrt(cfg.filter_gain / (2.0 - cfg.filter_gain))
    return _Px(int(size), scale_px(cfg.k_max_px_per_mm, size), scale_px(cfg.occlusion_px, size), scale_px(cfg.on_ray_px, size),
               scale_px(max(cfg.tol_px, 3.0 * noise), size), scale_px(cfg.fit_weight_px, size),
               cfg.fov_radius_frac * size / 2.0)


def hidden_below_px(tip: np.ndarray, u: np.ndarray, trocar: np.ndarray, occ: float) -> float:
    """Largest gap (px) at which a shadow along u from the tip may still hide under the cannula.

    The tip cap hides gaps < ``occ``; a u pointing along the shaft (towards the trocar) lets the shaft
    hide it up to occ / sin(angle) (infinite when exactly aligned).
    """
    w = unit_2d(trocar - tip)
    if w is None:
        return occ
    cos = float(u @ w)
    if cos <= 0.0:
        return occ
    sin = math.sqrt(max(0.0, 1.0 - cos * cos))
    return math.inf if sin * 1e6 < occ else max(occ, occ / sin)


def _on_ray(e_sh: np.ndarray, u_t: np.ndarray, tight: float, loose: float, along_only: bool) -> bool:
    """The shadow on the target shadow for a light-ray sample: |e_sh| ≤ ``tight`` px; with ``along_only``,
    its along-line part ≤ ``tight`` and its across-line part ≤ ``loose`` (the across part is the keypoints'
    inconsistency once the tip is on the light line: no motion removes it, and it carries no depth)."""
    if along_only:
        return abs(float(e_sh @ u_t)) <= tight and abs(float(e_sh @ _perp(u_t))) <= loose
    return float(np.hypot(*e_sh)) <= tight


def _mat(t) -> np.ndarray | None:
    return None if t is None else np.array(t, dtype=float).reshape(2, 3)


def _along_ray(S: np.ndarray) -> np.ndarray:
    """The light-ray samples (rows of ``S``) taken along the ray, not in the endgame (the 11th column's flag)."""
    return S[:, 10] == 0.0 if S.shape[1] > 10 else np.ones(len(S), bool)


def _ray_fit(cfg: ServoConfig, th: _Px, samples: tuple, noisy: bool = False, tip_fit=None,
             target=None, perspective_mm: float = 0.0) -> tuple[depth.RayFit | None, float]:
    """The light ray's fitted end and an uncertainty of its height (mm): the linear and quadratic
    models' disagreement, or ``linear_unc_frac`` of the extrapolated height for a linear fit alone,
    and at least ``unc_sigmas`` standard errors of the end (the samples' noise). ``noisy``: a linear
    fit only (a d² term fitted to noisy samples extrapolates their noise), and with the tip's projective
    model ``tip_fit`` the end is where the 3-D light ray (the samples as points) meets the camera ray
    through ``target`` (exact perspective, no extrapolation in d), with its propagated uncertainty.
    ``perspective_mm`` > 0: every fit in the exact perspective of a straight line seen from that far above its end
    (:func:`eyels.control.depth.fit_ray_end`), no d² term, and the uncertainty as a linear fit's."""
    if len(samples) < 2:
        return None, math.inf
    S = np.array(samples)
    w = 1.0 / (np.abs(S[:, 3]) + th.wfit) ** 2
    dmax = float(np.abs(S[:, 3]).max())
    beta0 = float(np.mean(S[:, 7]))
    kw = dict(offsets=S[:, 4:7], beta_prior=beta0, beta_prior_weight=cfg.beta_prior_weight)
    # the d² term only once the samples cover most of the way to the end (else it extrapolates wildly)
    if perspective_mm > 0.0:  # the exact image of a straight line: no d² term to extrapolate the noise with
        qkw = dict(quadratic_min_n=10**9, perspective_mm=perspective_mm)
    else:
        qkw = dict(quadratic_min_n=10**9) if noisy else dict(quadratic_min_span_px=max(th.wfit, 0.6 * dmax))
    fit = depth.fit_ray_end(S[:, :3], S[:, 3], w, **qkw, **kw)
    # usable only if the samples spread along the ray and its end lies below them (the ray descends to the goal)
    # (the endgame's samples, ``endgame_samples``, lie at the end itself, d ≈ 0: not counted in that test)
    along_ray = _along_ray(S)
    if not along_ray.any():  # (only endgame samples left in the window: judge the end by them all)
        along_ray = np.ones(len(S), bool)
    if fit is None or fit.span_px < 0.25 * dmax or fit.end[2] >= (S[:, 2] - fit.beta * S[:, 6])[along_ray].min():
        return None, math.inf
    stat = cfg.unc_sigmas * float(fit.end_se[2]) if fit.n >= 4 else 0.0  # noise: a few standard errors
    if noisy and cfg.correction_unc > 0.0:
        # careful (noisy or rough): the off-ray corrections β·o carry β's error (B's k_z): this fraction of each, propagated to the end
        sig_c = cfg.correction_unc * S[:, 7] * np.linalg.norm(S[:, 4:7], axis=1)
        sig_c = np.where(along_ray, sig_c, 0.0)  # (at the end, β·o is the depth measured, β fitted: end_se has its error)
        if float(sig_c.max()) > 0.0:
            fit_c = depth.fit_ray_end(S[:, :3], S[:, 3], w, sample_sigma=np.maximum(sig_c, 1e-9), **qkw, **kw)
            stat = max(stat, cfg.unc_sigmas * float(fit_c.end_se_noise[2]))
    if S.shape[1] >= 10 and float(S[:, 8:10].max()) > 0.0:
        # measured noise: each sample's std (mm) from its shadow and tip estimates, and d's std (px) × the
        # ray's height per px, propagated through the fit
        sig = np.hypot(S[:, 8], S[:, 9] * float(np.linalg.norm(fit.w1)))
        fit_n = depth.fit_ray_end(S[:, :3], S[:, 3], w, sample_sigma=sig, **qkw, **kw)
        stat = max(stat, cfg.unc_sigmas * float(fit_n.end_se_noise[2]))
    if cfg.noise_px > 0.0:  # expected noise: σ of d (px) × height per px, amplified by the extrapolation
        d_near = float(np.abs(S[:, 3]).min())
        sigma = scale_px(cfg.noise_px, th.size) * abs(float(fit.w1[2]))
        stat = max(stat, cfg.unc_sigmas * sigma * (1.0 + 2.0 * d_near / max(fit.span_px, 1e-9)))
    res = None
    if tip_fit is not None and target is not None and fit.n >= 3:
        ray = projective.camera_ray(tip_fit, target)
        if ray is not None:
            pts = S[:, :3] - S[:, 7:8] * S[:, 4:7]  # the samples moved onto the ray (β = 1/k_z of each)
            sig = np.hypot(np.hypot(S[:, 8], 0.3 * S[:, 7] * np.linalg.norm(S[:, 4:7], axis=1)), cfg.sample_floor_mm)
            J = tip_fit.jacobian(fit.end)
            s_min = float(np.linalg.svd(J, compute_uv=False)[-1])
            ray_sigma = tip_fit.se(fit.end) / max(s_min, 1e-9)
            res = projective.line_ray_end(pts, sig, ray, ray_sigma)
            if res is not None and res[0][2] >= pts[:, 2].min():
                res = None
    if noisy and res is not None:
        return replace(fit, end=res[0], sin_cross=float(res[2])), cfg.unc_sigmas * float(res[1][2])
    if fit.quadratic:
        lin = depth.fit_ray_end(S[:, :3], S[:, 3], w, quadratic_min_n=10**9, **kw)
        unc = max(abs(float(fit.end[2] - lin.end[2])), stat)
    else:
        unc = max(cfg.linear_unc_frac * max(float((S[:, 2] - fit.beta * S[:, 6]).min() - fit.end[2]), 0.0), stat)
    if res is not None and cfg.second_opinion:
        # a second opinion, exact in perspective: the light ray × the camera ray through the target; where it
        # ends higher than the d-extrapolation, the extrapolation may be too low (a long, steep ray)
        unc = max(unc, float(res[0][2] - fit.end[2]))
    return fit, unc


def extrapolation_unc(cfg: ServoConfig, samples: tuple, fit: depth.RayFit) -> float:
    """The retinal floor's least uncertainty (mm) for ``fit``: ``extrap_unc_frac`` × the height it extrapolates
    below its lowest light-ray sample (on the ray: z − β·o_z), scaled down where the nearest sample lies within half
    the samples' span of the end (× min(1, 2·d_near / span), d in px: a fit that nearly reaches its end is hardly
    extrapolated). Endgame samples (the 11th column) are left out; 0 when off or when the end lies above them."""
    if cfg.extrap_unc_frac <= 0.0:
        return 0.0
    S = np.array(samples)
    along_ray = _along_ray(S)
    if not along_ray.any():
        return 0.0
    height = float((S[along_ray, 2] - fit.beta * S[along_ray, 6]).min() - fit.end[2])
    ramp = min(1.0, 2.0 * float(np.abs(S[along_ray, 3]).min()) / max(fit.span_px, 1e-9))
    return cfg.extrap_unc_frac * max(height, 0.0) * ramp


def _two_fits_unc(cfg: ServoConfig, th: _Px, samples: tuple, careful: bool, fit, unc: float, sigma: float,
                  tip_fit=None, target=None, perspective_mm: float = 0.0) -> float:
    """The height uncertainty (mm) the retinal floor adds to ``fit``'s end: ``unc``, or — with measured
    keypoint noise ``sigma`` (px) above ``two_fits_sigma_px`` and not above ``two_fits_max_sigma_px`` — enough
    to lie above the other light-ray fit too (its end + its uncertainty). The careful (linear) and the plain
    fit can disagree by more than either's uncertainty (a biased shadow tip, a curved ray); the floor then
    lies above both. An other fit more uncertain than ``two_fits_max_alt_unc_mm`` (when > 0) says nothing
    and is not used (with three samples its uncertainty can reach metres)."""
    if (fit is None or not cfg.floor_two_fits or sigma <= scale_px(cfg.two_fits_sigma_px, th.size)
            or sigma > scale_px(cfg.two_fits_max_sigma_px, th.size)):
        return unc
    alt, alt_unc = _ray_fit(cfg, th, samples, not careful, tip_fit, target, perspective_mm)
    if alt is None or not math.isfinite(alt_unc) or 0.0 < cfg.two_fits_max_alt_unc_mm < alt_unc:
        return unc
    return max(unc, float(alt.end[2]) + alt_unc - float(fit.end[2]))


def noise_floor_px(cfg: ServoConfig, retinal: bool) -> float:
    """The keypoint σ (px at 1024) above which servo is noisy: ``retinal_noise_floor_px`` for a retinal target when
    set, else ``noise_floor_px``. (σ measures the tip alone; a retinal target's floor rests on its shadow tip too.)"""
    return cfg.retinal_noise_floor_px if retinal and cfg.retinal_noise_floor_px > 0.0 else cfg.noise_floor_px


def _bounded(dv: np.ndarray, max_step: float) -> np.ndarray:
    n = float(np.linalg.norm(dv))
    return dv if n <= max_step else dv * (max_step / n)


def _limit_descent(dv: np.ndarray, max_down: float) -> np.ndarray:
    """Scale ``dv`` so it descends at most ``max_down`` mm (direction kept)."""
    if dv[2] < -max_down:
        return dv * (max(max_down, 0.0) / -dv[2])
    return dv


def keeps_stub_shadow(cfg: ServoConfig, obs: Observation) -> bool:
    """Does servo take a rim stub's shadow tip (``obs.info["shadow_stub"]``) as seen: with
    ``floating_stub_shadow`` for a floating target (its marks apart); for a retinal one with
    ``retinal_stub_px`` > 0, a rim stub (its cap's fit) while it lies within that distance of the target shadow
    and at least that far from the cannula tip."""
    if obs.target is None or obs.target_shadow is None:
        return False
    if not marks_retinal(obs.target, obs.target_shadow, obs.size, cfg.retinal_px):
        return cfg.floating_stub_shadow
    if cfg.retinal_stub_px <= 0.0 or obs.tip is None or obs.shadow_tip is None:
        return False
    if obs.info.get("shadow_stub_kind") != "rim":
        return False  # placed on the light line, not from its cap: 12–16 px off on benchmark 301
    r = scale_px(cfg.retinal_stub_px, obs.size)
    sh = obs.shadow_tip
    return (math.hypot(sh[0] - obs.target_shadow[0], sh[1] - obs.target_shadow[1]) <= r
            and math.hypot(sh[0] - obs.tip[0], sh[1] - obs.tip[1]) >= r)


def decide(cfg: ServoConfig, obs: Observation, mem: ServoMemory) -> tuple[Command, ServoMemory]:
    """One frame of the servo controller (the pure function behind :class:`ServoController`)."""
    if not keeps_stub_shadow(cfg, obs):
        obs = without_stub_shadow(obs)  # a rim stub's shadow tip is no depth measurement
    th = _thresholds(cfg, obs.size)
    mem = replace(mem, frame=mem.frame + 1)
    if obs.joints is None:
        return Command(abort="servo needs the robot's joint readings (obs.joints is None)", phase="lost"), mem
    if not obs.cannula_visible:
        n = mem.lost_frames + 1
        mem = replace(mem, lost_frames=n, prev=None, prev_dv=None)
        if n >= cfg.lost_patience:
            return Command(abort=f"cannula not visible for {n} frames", phase="lost"), mem
        return Command(phase="hold"), mem
    joints = tuple(float(q) for q in obs.joints)
    v = rcm.tip_offset(joints)
    tip_raw = np.asarray(obs.tip, dtype=float)
    target = np.asarray(obs.target, dtype=float)
    ts = np.asarray(obs.target_shadow, dtype=float)
    light = np.asarray(obs.light_tip, dtype=float)
    sh_raw = np.asarray(obs.shadow_tip, dtype=float) if obs.shadow_visible else None

    # --- latency: a frame that cannot show the last move yet (the joints have not made it since it was
    # commanded) is a frame of the old pose: average it in, hold, and decide nothing on it. Latency is
    # measured on the first move; a robot without it never waits (a clamped move is the stall check's)
    moved = mem.prev is not None and mem.prev_dv is not None and any(q != 0.0 for q in mem.prev_dv)
    if moved and (mem.latency is None or mem.latency > 0):
        ref = mem.wait_ref if mem.wait_ref is not None else mem.prev[3]
        if not _shows(joints, ref, mem.prev_dv) and mem.waits < cfg.max_latency_frames:
            # (joints that moved otherwise — an older command still in the queue — become the new reference)
            mem = _still_frame(cfg, mem, v, tip_raw, sh_raw)
            return Command(phase="wait"), replace(mem, waits=mem.waits + 1, lost_frames=0, wait_ref=joints)
    if moved and mem.latency is None:
        mem = replace(mem, latency=mem.waits)  # the first move showed after this many frames
    mem = replace(mem, waits=0, wait_ref=None, lost_frames=0,
                  shadow_gone=0 if sh_raw is not None else mem.shadow_gone + 1)

    # --- keypoint noise: the tip's projective model gives σ (0 for oracle keypoints), a denoised tip and A
    mem = _add_tip_sample(cfg, mem, v, tip_raw)
    fit_tip = _tip_fit(cfg, mem)
    sigma = max(scale_px(cfg.noise_px, obs.size), fit_tip.sigma_px if fit_tip is not None else 0.0)
    retinal = marks_retinal(target, ts, obs.size, cfg.retinal_px)  # (hand marks: fixed for the episode)
    noisy = sigma > scale_px(noise_floor_px(cfg, retinal), obs.size)
    model_ok = fit_tip is not None and fit_tip.span_mm * math.sqrt(fit_tip.n) >= cfg.tip_model_span_mm
    use_model = noisy and model_ok
    act = math.sqrt(mem.act_sq / mem.act_n) if mem.act_n >= 6 else 0.0
    careful = noisy or act > cfg.rough_frac  # noisy keypoints or a rough robot: tight light-ray samples
    mem = replace(mem, sigma=sigma)

    # --- a joint that stops following its commands: a limit (or a jam); never push on blindly
    A, B = _mat(mem.A), _mat(mem.B)
    if mem.prev is not None:
        dv_done = v - np.asarray(mem.prev[2])
        # per joint (r, polar: the ones with limits): a sizeable command of which < 20 % was executed
        asked = mem.prev_dv if mem.prev_dv is not None else (0.0, 0.0, 0.0)
        done = (joints[0] - mem.prev[3][0], joints[2] - mem.prev[3][2])
        stalled = any(abs(a) > tol and d * a < 0.2 * a * a
                      for a, d, tol in ((asked[0], done[0], 1e-4), (asked[1], done[1], 1e-4)))
        mem = replace(mem, stalled_frames=mem.stalled_frames + 1 if stalled else 0)
        # actuation noise, measured: the executed steps' relative deviation from the commanded ones
        dz_az = (joints[1] - mem.prev[3][1] + 180.0) % 360.0 - 180.0
        rel = [min(abs(d - a) / abs(a), 1.0) for a, d in ((asked[0], done[0]), (asked[1], done[1]), (asked[2], dz_az))
               if abs(a) > 1e-3]
        if rel:
            mem = replace(mem, act_sq=mem.act_sq + sum(r * r for r in rel), act_n=mem.act_n + len(rel))
        if mem.stalled_frames >= cfg.limit_patience:
            return Command(abort=f"the robot did not follow {mem.stalled_frames} commands in a row "
                                 "(joint limit: target out of reach?)", phase="lost"), mem
        # --- Jacobians: probes, then Broyden on every move (with noise: gains that weigh the move's
        # expected image motion against the noise of a difference of two frames)
        dpx = tip_raw - np.asarray(mem.prev[0])
        ms = cfg.broyden_min_step_mm
        if A is None:
            mem = replace(mem, probes_a=mem.probes_a + ((tuple(dv_done), tuple(dpx)),))
        else:
            if not use_model:
                A = _broyden(A, dv_done, dpx, ms, sigma if noisy else 0.0, cfg.broyden_noise_k)
            if sh_raw is not None and mem.prev[1] is not None:
                dsh = sh_raw - np.asarray(mem.prev[1])
                if B is None:
                    mem = replace(mem, probes_b=mem.probes_b + ((tuple(dv_done), tuple(dsh)),))
                elif not noisy:
                    B = jacobian.broyden_update(B, dv_done, dsh, min_step=ms)
    if use_model and A is not None:
        A = fit_tip.jacobian(v)
    # --- the features: noise-free, the measurements (or the legacy α filter); noisy, the tip from its model
    # and the shadow from a Kalman filter on the joint readings (motion predicted by B)
    tip, sh = tip_raw, sh_raw
    se_tip = se_sh = 0.0
    a = cfg.filter_gain
    if noisy:
        if use_model:
            tip, se_tip = fit_tip.predict(v), min(fit_tip.se(v), sigma)
        else:
            se_tip = sigma
        mem = _add_shadow_sample(cfg, mem, v, sh_raw)
        if sh_raw is not None:
            est = _shadow_fit(cfg, mem, v, B, sigma, obs.size)
            if est is not None:
                sh, B_loc, se_sh = est
                B = B_loc if B is not None else None
            else:
                se_sh = sigma
    elif a < 1.0 and mem.filt is not None and mem.prev is not None and A is not None:
        dv_done = v - np.asarray(mem.prev[2])
        pred = np.asarray(mem.filt[0]) + A @ dv_done
        tip = pred + a * (tip_raw - pred)
        if sh_raw is not None and mem.filt[1] is not None and B is not None:
            pred_s = np.asarray(mem.filt[1]) + B @ dv_done
            sh = pred_s + a * (sh_raw - pred_s)
    mem = replace(mem, filt=(tuple(tip), None if sh is None else tuple(sh)))
    settle_px = on_ray_loose = th.on_ray
    # (only where the tight threshold applies; with exact keypoints, tight_samples bounds the along-line error alone)
    along = (cfg.along_line_samples and careful) or (cfg.tight_samples and not careful)
    if careful or cfg.tight_samples:
        samp = cfg.sample_px if noisy or not careful else cfg.rough_sample_px
        th = replace(th, on_ray=min(th.on_ray, max(scale_px(samp, obs.size), cfg.noise_sigmas * se_sh)))
    if noisy:
        # noise-aware tolerances: a few standard errors of the estimates. A light-ray sample needs the shadow
        # on the target shadow within ``sample_px`` (+ its errors); within a few raw σ, first hold still
        settle_px = max(th.on_ray, cfg.noise_sigmas * sigma)
        th = replace(th, tol=max(th.tol, cfg.noise_sigmas * max(se_tip, se_sh)),
                     on_ray=min(th.on_ray, max(scale_px(cfg.sample_px, obs.size), cfg.noise_sigmas * se_sh)))
    e_tip = tip - target
    if A is None and len(mem.probes_a) >= 3:
        try:
            A = jacobian.jacobian_from_moves([p[0] for p in mem.probes_a], [p[1] for p in mem.probes_a])
        except ValueError:
            mem = replace(mem, probes_a=())
    if B is None and len(mem.probes_b) >= 3:
        try:
            B = jacobian.jacobian_from_moves([p[0] for p in mem.probes_b], [p[1] for p in mem.probes_b])
        except ValueError:
            mem = replace(mem, probes_b=mem.probes_b[-6:] if cfg.probe_missing_axes else ())
    mem = replace(mem, A=None if A is None else tuple(A.ravel()), B=None if B is None else tuple(B.ravel()))
    sx = 1.0 if e_tip[0] < 0 else -1.0  # image column grows with +x, row with −y (DESIGN §2): a first guess only
    sy = -1.0 if e_tip[1] < 0 else 1.0
    if A is None:
        k = len(mem.probes_a)
        dv = cfg.probe_mm * (np.array([0.0, 0.0, -1.0]), np.array([sx, 0.0, 0.0]), np.array([0.0, sy, 0.0]))[k % 3]
        mem = replace(mem, blind_descent_mm=mem.blind_descent_mm + max(0.0, -float(dv[2])))
        return _move(mem, joints, tip_raw, sh_raw, v, dv, "probe")

    u = unit_2d(tip - light)  # the light line through the tip, pointing away from the light
    if u is None:
        return Command(abort="the light tip coincides with the cannula tip in the image", phase="lost"), mem
    # the across-line bound of a sample: the keypoints' inconsistency a target's shadow may show (0: on_ray_px)
    across_px = cfg.retinal_across_px if retinal else cfg.floating_across_px
    across = scale_px(across_px, obs.size) if across_px else on_ray_loose
    u_t = unit_2d(target - light)
    if u_t is None:
        return Command(abort="the light tip coincides with the target in the image", phase="lost"), mem
    gap = None if sh is None else float((sh - tip) @ u)
    if sh is not None:
        mem = replace(mem, shadow_seen=True, shadow_lost_frames=0)

    # --- light-ray samples and the extrapolated goal
    frame = None
    if B is not None:
        frame = _plane_frame(A, B, u_t)
        if frame is None:  # the shadow's height sensitivity has the wrong sign: probe the shadow again
            B, frame = None, None
            mem = replace(mem, B=None, probes_b=(), probes_b_issued=0)
    in_endgame = mem.phase == "endgame"
    if sh is not None and frame is not None and (not in_endgame or (cfg.endgame_samples and retinal)):
        c, m, p, k_z, k_d = frame
        f3 = float((sh - ts) @ u_t)
        f1 = float(e_tip @ _perp(u_t))
        if (not in_endgame and noisy and _on_ray(sh - ts, u_t, settle_px, across, along) and se_sh > cfg.settle_mm * k_z
                and mem.settle < cfg.settle_max_frames):
            # a light-ray sample is only as good as its shadow: hold still and average a few frames first
            return _hold_still(mem, joints, tip_raw, sh_raw, v)
        if in_endgame:
            # the tip's image on the target, its shadow beyond the target shadow along the light line: a
            # sample at d ≈ 0 whose offset along the camera ray is f3 / k_z (β fitted with the ray)
            take = (_on_ray(sh - ts, u_t, math.inf, on_ray_loose, along_only=True)
                    and float(np.hypot(*e_tip)) <= on_ray_loose)
        else:
            take = _on_ray(sh - ts, u_t, th.on_ray, across, along)
        if take:
            # the light-ray point seen at the same d lies ≈ −f3/k_z along the camera ray c; k_z is refitted
            # with the ray (β), since B's estimate of it lags. With noise, the sample's std (mm) from the
            # shadow's and the tip's standard errors, and the std of d (px)
            P = v + p * (-f1)
            o = c * f3  # P = ray point + β·o with β = 1/k_z
            s_mm = math.hypot(se_sh / k_z * float(np.linalg.norm(c)), se_tip * float(np.linalg.norm(p)))
            row = (*P, float(e_tip @ u_t), *o, 1.0 / k_z, s_mm, se_tip, float(in_endgame))
            mem = replace(mem, samples=(mem.samples + (row,))[-cfg.max_samples:])
    if cfg.sample_patience and mem.shadow_seen and mem.phase != "endgame":
        # the shadow seen, and frame after frame no new light-ray sample: a slide held off the ray (the net's shadow
        # tip across the light line, held-out 2028 episode 117) or a limit cycle of slide, shadow lost and search
        # (benchmark 200 on exact masks) — the shadow's way onto the target shadow is not seen in this light
        last = mem.samples[-1] if mem.samples else None
        n = mem.unsampled + 1 if last == mem.unsampled_ref else 0
        mem = replace(mem, unsampled=n, unsampled_ref=last)
        if n >= cfg.sample_patience:
            return Command(abort=f"no new light-ray sample for {n} frames with the cannula shadow seen (degenerate "
                                 "light for this approach: the shadow's way onto the target shadow is not seen)",
                           phase="lost"), mem
    persp = cfg.retinal_perspective_mm if retinal else 0.0
    fit, unc = _ray_fit(cfg, th, mem.samples, careful, fit_tip if model_ok else None, target, persp)
    goal = None
    floor = -math.inf
    unc_bad = careful and unc > cfg.noisy_max_unc_mm  # noisy: too few samples yet for the fit to guard or aim
    if fit is not None and fit.n >= 3 and not unc_bad:
        # retinal: never below the ray's end + min clearance + its uncertainty; floating: not far below the goal
        if retinal:
            unc_floor = _two_fits_unc(cfg, th, mem.samples, careful, fit, unc, sigma,
                                      fit_tip if model_ok else None, target, persp)
            unc_floor = max(unc_floor, extrapolation_unc(cfg, mem.samples, fit))
            floor = float(fit.end[2]) + cfg.min_clearance_mm + unc_floor
        else:
            floor = float(fit.end[2]) - cfg.standoff_mm
    if fit is not None and not unc_bad:
        goal = fit.end + (np.array([0.0, 0.0, cfg.standoff_mm]) if retinal else 0.0)
        if retinal and goal[2] < floor + cfg.tol_mm:
            goal[2] = floor + cfg.tol_mm
        mem = replace(mem, goal=tuple(goal))

    # --- the height the tip is certified to have at least (mm), from the visible gap
    h_cert = None
    if sh is not None:
        k_loc = mem.k_local
        if mem.last_vis is not None:
            g0, z0, t0 = mem.last_vis
            dzv = v[2] - z0
            if abs(dzv) >= 0.02 and float(np.hypot(*(tip - np.asarray(t0)))) <= th.on_ray and (gap - g0) / dzv > 0:
                k_loc = (gap - g0) / dzv  # a secant of a convex g(h): gap / k_loc ≤ h when descending
        h_cert = max(gap, 0.0) / th.k_max
        if k_loc is not None:
            h_cert = max(h_cert, max(gap, 0.0) / (1.25 * k_loc))
        mem = replace(mem, last_vis=(gap, float(v[2]), tuple(tip)), k_local=k_loc, h_vis=(h_cert, float(v[2])))

    if (cfg.retinal_cert_check and retinal and fit is not None and h_cert is not None and gap > 3.0 * th.occ
            and float(fit.end[2]) > float(v[2]) - h_cert):
        # the visible gap certifies the retina at least h_cert below the tip: a fit ending above that is wrong (a few
        # samples far from the end, extrapolated): no goal and no floor from it; the slide goes on, on the certificate.
        # (Only with the shadow far from the tip: near its end the fit is what lands, and without it the slide cycles
        # between the shadow hiding and retreats, benchmark 129)
        fit, goal, floor = None, None, -math.inf
        mem = replace(mem, goal=None, phase="slide" if mem.phase == "endgame" else mem.phase)

    # --- the endgame (sticky): the shadow hid near the end of the light ray; descend on the joint readings
    d_min = min((abs(q[3]) for q in mem.samples), default=math.inf)  # the closest sample to the end (px)
    too_uncertain = unc_bad
    if (sh is None and mem.phase == "slide" and mem.near_end and fit is not None and fit.n >= 3
            and (fit.span_px < cfg.widen_ratio * d_min or too_uncertain) and mem.widen < cfg.max_widen):
        # extrapolating further than sampled (or, with noise, too uncertain): back up the ray for more samples
        mem = replace(mem, widen=mem.widen + 1, phase="widen")
    if sh is None and mem.phase == "widen" and fit is not None:
        # back along the fitted ray to where the shadow showed, (1 + widen_ratio) × the closest sample's distance
        back = fit.at(-(1.0 + cfg.widen_ratio) * d_min)
        z_top = max(q[2] for q in mem.samples)
        if back[2] > z_top:  # never above the highest sample (steep rays: a few px of d are mm of height)
            back = fit.at(max(float(np.abs(np.array(mem.samples)[:, 3]).max()), d_min) * -1.0)
        dv = _bounded(back - v, cfg.max_step_mm)
        return _move(mem, joints, tip_raw, sh_raw, v, dv, "widen")
    if mem.phase == "endgame" or (sh is None and mem.shadow_seen and mem.near_end and fit is not None
                                  and fit.n >= 3 and mem.phase != "widen"):
        if unc_bad:  # (also mid-endgame: never descend on an end that cannot be certified)
            sin = getattr(fit, "sin_cross", None) if fit is not None else None
            why = "" if sin is None or sin >= cfg.parallel_sin else (
                f"degenerate light: the light ray meets the microscope's view ray at {math.degrees(math.asin(sin)):.1f}°; ")
            return Command(abort=f"{why}the light ray's end is too uncertain (±{unc:.2f} mm after {mem.widen} passes; "
                                 f"keypoint σ = {sigma:.1f} px, actuation noise {act:.2f})", phase="lost"), mem
        if not retinal and cfg.floating_endgame_shadow_px > 0.0 and goal is not None:
            goal, mem = _shadow_lowered_goal(cfg, obs, mem, sh, ts, u_t, e_tip, frame, v, goal, on_ray_loose, across)
        return _endgame(cfg, th, mem, joints, tip_raw, sh_raw, v, e_tip, goal, floor, retinal)

    # --- shadow visible: probe it, then the two-task servo along the light ray
    if sh is not None:
        if B is None:
            # the probe count advances per issued probe (a probe that loses the shadow is not repeated as is;
            # its direction comes back reversed on the next round)
            k = mem.probes_b_issued
            if k >= 9:
                return Command(abort="could not probe the cannula shadow's image Jacobian (it leaves the view)",
                               phase="lost"), mem
            down = cfg.descent_frac * h_cert > cfg.shadow_probe_mm
            dirs = (np.array([0.0, 0.0, -1.0 if down else 1.0]), np.array([sx, 0.0, 0.0]), np.array([0.0, sy, 0.0]))
            axis = _probe_axis(mem.probes_b, k, cfg.shadow_probe_mm) if cfg.probe_missing_axes else k % 3
            step = cfg.shadow_probe_mm * dirs[axis] * (1.0 if axis == 0 or (k // 3) % 2 == 0 else -1.0)
            mem = replace(mem, probes_b_issued=k + 1)
            return _move(mem, joints, tip_raw, sh_raw, v, step, "probe_shadow")
        e_sh = sh - ts
        f3 = float(e_sh @ u_t)  # shadow beyond (+) or short of (−) the target shadow along the light line
        # arrival: the tip on the target and the shadow on the target shadow *along the light line* (its depth
        # cue). Across the line the shadow error is no task of the servo: with the tip on the target it is zero
        # for exact keypoints, and for measured ones it is their inconsistency (a segmenter's bias), which no
        # motion removes — required within ``on_ray_px`` only
        if (not retinal and float(np.hypot(*e_tip)) <= th.tol and abs(f3) <= th.tol
                and abs(float(e_sh @ _perp(u_t))) <= (across if along else th.on_ray)):
            return Command(arrive=True, phase="arrive"), replace(mem, phase="arrive")
        f1 = float(e_tip @ _perp(u_t))  # tip off the light line (px)
        d = float(e_tip @ u_t)  # tip short of (−) the target along the light line (px)
        on_ray = _on_ray(e_sh, u_t, th.on_ray, across, along)
        # (near the end: on the ray within the loose threshold; the tight one only decides the samples)
        # (a floating target's shadow stays far from the tip: with ``floating_endgame`` on the ray is near enough)
        close = gap <= 3.0 * th.occ or (cfg.floating_endgame and not retinal)
        mem = replace(mem, near_end=float(np.hypot(*e_sh)) <= max(on_ray_loose, across) and close, last_gap=gap)
        # progress along the line only once the shadow is on the target shadow (the tip on the light ray)
        # (at most ``slide_frac`` of the remaining image distance per frame, so the ray is sampled densely near its end)
        # before that (acquiring the ray), hold the tip's image at the waypoint's distance along the line
        z_top = max((q[2] for q in mem.samples), default=-math.inf)
        widening = mem.phase == "widen" and abs(d) < (1.0 + cfg.widen_ratio) * d_min and v[2] < z_top
        if widening:
            dd = 0.5 * d if on_ray else 0.0  # back up the ray to twice the distance, sampling on the way
        elif on_ray:
            dd = -cfg.slide_frac * d
        elif not mem.samples:
            dd = -_waypoint_reach(cfg, obs.size, target, light) - d
        else:
            dd = 0.0  # knocked off the ray mid-slide: back onto it where we are
        if floor > -math.inf and retinal and on_ray and v[2] - floor < 0.02:
            # the slide reached the floor before its shadow hid (a large standoff): finish on the joints
            return _endgame(cfg, th, replace(mem, phase="endgame"), joints, tip_raw, sh_raw, v, e_tip, goal, floor,
                            retinal)
        if not retinal and cfg.floating_guard_patience and floor > -math.inf:
            # a floating target's floor (the fit's end less the standoff) that the shadow keeps asking to pass:
            # the fit is wrong, not the image (the retina lies far below). Set aside until the next sample
            last = mem.samples[-1] if mem.samples else None
            if last != mem.guard_ref:
                mem = replace(mem, guarded=0, guard_ref=last)
            if mem.guarded >= cfg.floating_guard_patience:  # (no guard fires then: the count stays until a sample)
                floor = -math.inf
        if floor > -math.inf:
            max_down = cfg.descent_frac * max(v[2] - floor, 0.0)
        elif fit is not None and fit.n >= 3 and not unc_bad:  # (too uncertain to guard: the gap's certificate)
            max_down = math.inf
        else:
            max_down = cfg.descent_frac * h_cert
        dv, guarded = _slide_step(cfg, frame, f1, f3, dd, max_down, floor, v)
        if guarded and cfg.floating_guard_patience and not retinal:
            mem = replace(mem, guarded=mem.guarded + 1)
        if guarded:
            return _move(mem, joints, tip_raw, sh_raw, v, dv, "guard")
        return _move(mem, joints, tip_raw, sh_raw, v, dv, "widen" if widening else "slide")

    # --- no shadow: before it ever showed (enabling shadow), or lost mid-approach
    if mem.shadow_seen and 0 < mem.shadow_gone <= cfg.dropout_frames:
        return Command(phase="hold"), replace(mem, prev=None, prev_dv=None)  # perhaps one dropped frame: wait
    if mem.shadow_seen:
        mem = replace(mem, shadow_lost_frames=mem.shadow_lost_frames + 1)
        if mem.shadow_lost_frames >= cfg.shadow_patience:
            return Command(abort=f"cannula shadow lost for {mem.shadow_lost_frames} frames away from the target "
                                 "(hidden under the cannula: degenerate light?)", phase="lost"), mem
    d_exit = ray_exit_distance(tip, u, (obs.size - 1) / 2.0, th.fov)
    hidden_max = hidden_below_px(tip, u, np.asarray(obs.trocar, dtype=float), th.occ)
    h_cert = d_exit / th.k_max if d_exit > 2.0 * hidden_max else 0.0
    if mem.shadow_seen and mem.h_vis is not None and cfg.dead_reckoning:
        # a shadow seen before and gone now may have left the lit part of the retina (a light cone narrower than
        # the view): the rim certificate no longer holds; what does is the last visible certificate, less what
        # the joints have descended since
        h_cert = min(h_cert, max(mem.h_vis[0] - (mem.h_vis[1] - float(v[2])), 0.0))
    gap_px = obs.info.get("shadow_gap_px")  # shadow pixels without a measurable tip (the masks' share of the shadow)
    merged = gap_px is not None and float(gap_px) < scale_px(cfg.shadow_gap_px, obs.size)
    if merged or (mem.last_gap is not None and mem.last_gap < 3.0 * hidden_max):
        # last seen close to the tip, or its pixels next to the tip now: hidden under (merged with) the cannula,
        # so low — back up along the camera ray until it shows
        if mem.phase != "retreat":
            # by the last sample, not their count: that stops changing at max_samples
            last = mem.samples[-1] if mem.samples else None
            n_ret = mem.retreats + 1 if last == mem.retreat_ref else 1
            mem = replace(mem, retreats=n_ret, retreat_ref=last)
            if n_ret > cfg.max_retreats:
                return Command(abort=f"the cannula shadow hid under the cannula {n_ret} times without a usable "
                                     "light-ray sample (degenerate light: light, tip and shadow aligned with the "
                                     "shaft)", phase="lost"), mem
        rise = 0.5 * cfg.max_step_mm
        dxy = _lateral(A, np.zeros(2), rise)
        if cfg.retreat_lateral_frac > 0.0:
            # the vertical is the microscope's axis (the paper's assumption 3): a camera ray leaves it by a few percent,
            # and a larger sideways part is a tip Jacobian gone wrong (a net's tip that stood still: benchmark 393 with
            # four light moves, 6 mm sideways and out of the eye)
            dxy = _bounded(dxy, cfg.retreat_lateral_frac * rise)
        return _move(mem, joints, tip_raw, sh_raw, v, np.array([dxy[0], dxy[1], rise]), "retreat")
    if mem.blind_descent_mm >= cfg.max_blind_descent_mm:
        h_cert = 0.0
    if not mem.shadow_seen and float(np.hypot(*(tip - light))) < scale_px(cfg.near_light_px, obs.size):
        # the tip's image next to the light's: its shadow falls next to the tip at any height (and the light
        # line's direction is ill-defined), so an unseen shadow certifies nothing — move sideways first
        h_cert = 0.0
    dz = -min(cfg.max_step_mm, cfg.descent_frac * h_cert)
    # aim at the image of a point of the light ray above the target (image fraction ``waypoint_frac`` of the
    # way from the target to the light): descending there, the shadow sweeps onto the target shadow
    to_light = light - target
    waypoint = target + to_light * (_waypoint_reach(cfg, obs.size, target, light) / max(float(np.hypot(*to_light)), 1e-9))
    dxy = _lateral(A, tip - waypoint, dz)
    dv = _bounded(np.array([dxy[0], dxy[1], dz]), cfg.max_step_mm)
    idle = mem.idle_frames + 1 if float(np.linalg.norm(dv)) < 1e-3 else 0
    mem = replace(mem, idle_frames=idle)
    if idle >= cfg.shadow_patience // 3:
        return Command(abort="no cannula shadow and no certified way down: a shadow here could hide under the "
                             "cannula shaft (degenerate light)", phase="lost"), mem
    if not mem.shadow_seen:
        mem = replace(mem, blind_descent_mm=mem.blind_descent_mm + max(0.0, -float(dv[2])))
    return _move(mem, joints, tip_raw, sh_raw, v, dv, "enable_shadow" if not mem.shadow_seen else "shadow_lost")


def _slide_step(cfg: ServoConfig, frame, f1: float, f3: float, dd: float, max_down: float, floor: float,
                v: np.ndarray) -> tuple[np.ndarray, bool]:
    """The slide's tip displacement (mm) for the image errors ``f1`` (tip off the light line, px), ``f3``
    (shadow beyond the target shadow along it, px) and the wanted progress ``dd`` (px along the line), with at
    most ``max_down`` mm of descent (less progress then) and never below ``floor``; (dv, guard fired)."""
    c, m, p, k_z, k_d = frame
    dzc = -(f3 + k_d * dd) / k_z  # height change along the camera ray that keeps the shadow on target
    if dzc < -max_down:
        dd_lim = (max_down * k_z - f3) / k_d if abs(k_d) > 1e-9 else 0.0
        dd = dd_lim if dd_lim * dd > 0.0 and abs(dd_lim) < abs(dd) else 0.0
        dzc = max(-(f3 + k_d * dd) / k_z, -max_down)
    dv = _bounded(m * dd + p * (-cfg.gain * f1) + c * dzc, cfg.max_step_mm)
    if floor > -math.inf and v[2] + dv[2] < floor:  # the guard
        dv[2] = floor - v[2]
        return dv, True
    return dv, False


def _waypoint_reach(cfg: ServoConfig, size: int, target: np.ndarray, light: np.ndarray) -> float:
    """Image distance (px) from the target, towards the light, at which the light ray is acquired."""
    dist = float(np.hypot(*(light - target)))
    return min(max(cfg.waypoint_frac * dist, scale_px(cfg.waypoint_min_px, size)), cfg.waypoint_max_frac * dist)


def _probe_axis(moves: tuple, k: int, probe_mm: float) -> int:
    """The next shadow probe's axis (0: z, 1: x, 2: y, the order of the probes): the first one that no
    recorded move (``moves``: (dv, dpx) pairs, dv in mm as x, y, z) covers by half a probe, else ``k`` mod 3."""
    covered = [any(abs(m[0][(2, 0, 1)[a]]) >= 0.5 * probe_mm for m in moves) for a in range(3)]
    return next((a for a in range(3) if not covered[a]), k % 3)


def _perp(u: np.ndarray) -> np.ndarray:
    return np.array([-u[1], u[0]])


def _plane_frame(A: np.ndarray, B: np.ndarray, u_t: np.ndarray):
    """Tip displacements (mm, trocar frame) for the light-line servo, and the shadow's sensitivities.

    c: along the camera ray per mm of height (the tip's image fixed); m / p: horizontal, per px of image
    motion along / across the light line u_t. k_z = ∂f3/∂z along c and k_d = ∂f3/∂d along m, with
    f3 the shadow's along-line error (px). None when k_z ≤ 0 (a descent must move the shadow towards
    the light) — B is then not to be trusted.
    """
    Axy, Az = A[:, :2], A[:, 2]
    try:
        inv = np.linalg.inv(Axy)
    except np.linalg.LinAlgError:
        return None
    c = np.array([*(-inv @ Az), 1.0])
    m = np.array([*(inv @ u_t), 0.0])
    p = np.array([*(inv @ _perp(u_t)), 0.0])
    k_z = float(u_t @ (B @ c))
    k_d = float(u_t @ (B @ m))
    if k_z <= 1e-6:
        return None
    return c, m, p, k_z, k_d


def _endgame(cfg: ServoConfig, th: _Px, mem: ServoMemory, joints, tip, sh, v, e_tip, goal, floor: float,
             retinal: bool) -> tuple[Command, ServoMemory]:
    """Descend on the joint readings to the extrapolated goal while the tip's image stays on the target."""
    if not retinal:
        floor = float(goal[2]) - 0.5 * cfg.standoff_mm - cfg.tol_mm  # a floating goal: no need to go below it
    dz = float(goal[2]) - v[2]
    if dz < 0:
        dz = max(dz, -cfg.descent_frac * max(v[2] - floor, 0.0))
    dz = max(-cfg.max_step_mm, min(cfg.max_step_mm, dz))
    if v[2] + dz < floor:
        dz = floor - v[2]
    A = _mat(mem.A)
    if float(np.hypot(*e_tip)) <= th.tol:
        e_tip = np.zeros(2)  # inside the (noise-aware) tolerance: no lateral dithering
    dxy = _lateral(A, e_tip, dz)
    if dz < 0 and v[2] - float(goal[2]) < cfg.low_mm and float(np.hypot(*dxy)) > cfg.lateral_slack_mm:
        dz = 0.0
        dxy = _lateral(A, e_tip, 0.0)
    if float(np.hypot(*e_tip)) <= th.tol and abs(v[2] - float(goal[2])) <= cfg.tol_mm:
        return Command(arrive=True, phase="arrive"), replace(mem, phase="arrive")
    dv = np.array([dxy[0], dxy[1], dz])
    return _move(mem, joints, tip, sh, v, _bounded(dv, cfg.max_step_mm), "endgame")


def _shadow_lowered_goal(cfg: ServoConfig, obs: Observation, mem: ServoMemory, sh, ts: np.ndarray, u_t: np.ndarray,
                         e_tip: np.ndarray, frame, v: np.ndarray, goal: np.ndarray, on_tip_px: float,
                         across_px: float) -> tuple[np.ndarray, ServoMemory]:
    """A floating target's endgame goal (mm), lowered where its shadow says the tip is still above it
    (``floating_endgame_shadow_px``): with the tip's image on the target (within ``on_tip_px``) and its shadow's
    full cap (no stub) seen ``floating_endgame_shadow_px`` or more beyond the target shadow along the light line
    (across it within ``across_px``), the tip lies f3 / k_z above the target along the camera ray, so the goal's
    height becomes v_z − f3 / k_z when that is lower. Kept for the rest of the endgame (``endgame_goal_z``, the
    latest such frame's: the nearest the target), as the shadow hides again by the target shadow. Never raised: a
    shadow seen short of the target shadow there is, on the benchmark, the net's cap merged with the target shadow
    more often than a low tip."""
    if (sh is not None and frame is not None and float(np.hypot(*e_tip)) <= on_tip_px
            and not obs.info.get("shadow_stub_kind")):
        e_sh = sh - ts
        f3 = float(e_sh @ u_t)
        z_new = float(v[2]) - f3 / frame[3]
        if (f3 >= scale_px(cfg.floating_endgame_shadow_px, obs.size) and z_new < float(goal[2])
                and _on_ray(e_sh, u_t, math.inf, across_px, along_only=True)):  # (across the line: as endgame_samples)
            mem = replace(mem, endgame_goal_z=z_new)  # (the latest such frame: the nearest the target)
    if mem.endgame_goal_z is not None:
        goal = np.array([goal[0], goal[1], mem.endgame_goal_z])
        mem = replace(mem, goal=tuple(goal))
    return goal, mem


def _lateral(A: np.ndarray, e_tip: np.ndarray, dz: float) -> np.ndarray:
    """Horizontal tip displacement (mm) that puts the tip's image on the target after a vertical dz."""
    rhs = -(e_tip + A[:, 2] * dz)
    try:
        return np.linalg.solve(A[:, :2], rhs)
    except np.linalg.LinAlgError:
        return jacobian.damped_solve(A[:, :2], rhs, damping=1e-3)


def _shows(joints, ref, asked) -> bool:
    """Do ``joints`` show the step ``asked`` = (Δr, Δpolar, Δazimuth) taken from ``ref``, within half
    of it (actuation noise)? Joints are (r, azimuth, polar)."""
    dq = np.array([joints[0] - ref[0], joints[2] - ref[2], (joints[1] - ref[1] + 180.0) % 360.0 - 180.0])
    a = np.asarray(asked, dtype=float)
    return float(np.linalg.norm(dq - a)) <= 0.5 * float(np.linalg.norm(a)) + 1e-12


def _appended(samples: tuple, v, p, cap: int) -> tuple:
    """``samples`` plus the row (joints v (mm), image point p (px)), keeping the last ``cap`` rows."""
    return (samples + ((*map(float, v), float(p[0]), float(p[1])),))[-cap:]


def _add_tip_sample(cfg: ServoConfig, mem: ServoMemory, v: np.ndarray, tip: np.ndarray) -> ServoMemory:
    return replace(mem, tip_samples=_appended(mem.tip_samples, v, tip, cfg.max_tip_samples))


def _tip_fit(cfg: ServoConfig, mem: ServoMemory) -> projective.ProjectiveFit | None:
    """The tip's projective model from the samples so far (None before ``tip_model_min_n`` of them)."""
    n = len(mem.tip_samples)
    if n < cfg.tip_model_min_n:
        return None
    S = np.array(mem.tip_samples)
    return projective.fit_projective(S[:, :3], S[:, 3:5])


def _still_frame(cfg: ServoConfig, mem: ServoMemory, v, tip_raw, sh_raw) -> ServoMemory:
    """A frame of the same pose as the last one (the robot's latency): one more sample of each keypoint."""
    return _add_shadow_sample(cfg, _add_tip_sample(cfg, mem, v, tip_raw), v, sh_raw)


def _add_shadow_sample(cfg: ServoConfig, mem: ServoMemory, v, sh_raw) -> ServoMemory:
    if sh_raw is None:
        return mem
    return replace(mem, sh_samples=_appended(mem.sh_samples, v, sh_raw, cfg.max_shadow_samples))


def _shadow_fit(cfg: ServoConfig, mem: ServoMemory, v, B, sigma: float, size: int):
    """Noisy: the shadow tip at the current readings and its Jacobian from a locally weighted affine fit
    of the recent shadow samples (:func:`eyels.control.jacobian.local_affine_fit`); B regularises it."""
    S = np.array(mem.sh_samples)
    prior_std = cfg.shadow_prior_frac * float(np.sqrt(np.mean(B * B))) if B is not None else math.inf
    if B is None and len(S) < 4:
        return None
    return jacobian.local_affine_fit(S[:, :3], S[:, 3:5], v, sigma, scale_px(cfg.shadow_curvature_px, size),
                                     B, prior_std)


def _broyden(J: np.ndarray, dv: np.ndarray, df: np.ndarray, min_step: float, sigma: float, k: float) -> np.ndarray:
    """Broyden's update; with noise σ > 0 its gain is |J dv|² / (|J dv|² + k·2σ²) (small moves carry mostly noise)."""
    if sigma <= 0.0:
        return jacobian.broyden_update(J, dv, df, min_step=min_step)
    pred = J @ dv
    s2 = float(pred @ pred)
    return jacobian.broyden_update(J, dv, df, gain=s2 / (s2 + 2.0 * k * sigma * sigma + 1e-12), min_step=min_step)


def _hold_still(mem: ServoMemory, joints, tip, sh, v) -> tuple[Command, ServoMemory]:
    """No motion this frame, so the next one is a still frame of the same pose (noise averaging)."""
    mem = replace(mem, prev=(tuple(tip), None if sh is None else tuple(sh), tuple(v), tuple(joints)),
                  prev_dv=(0.0, 0.0, 0.0), settle=mem.settle + 1)
    return Command(phase="settle"), mem


def _move(mem: ServoMemory, joints, tip, sh, v, dv: np.ndarray, phase: str) -> tuple[Command, ServoMemory]:
    dr, dp, dh = rcm.joint_step(joints, dv)
    mem = replace(mem, prev=(tuple(tip), None if sh is None else tuple(sh), tuple(v), tuple(joints)),
                  prev_dv=(float(dr), float(dp), float(dh)), phase=phase, settle=0)
    return Command(d_r_mm=float(dr), d_polar_deg=float(dp), d_azimuth_deg=float(dh), phase=phase), mem


class ServoController:
    """The servo controller built from config (``controller/servo.yaml``)."""

    name = "servo"
    own_retina_guard = True  # the robust wrapper's shadow guard leaves it alone (it tracks its commands)

    def __init__(self, cfg: ServoConfig | None = None):
        self.cfg = (cfg or ServoConfig()).validate()

    @classmethod
    def from_config(cls, mapping) -> "ServoController":
        return cls(config_from_mapping(ServoConfig, mapping))

    def init_memory(self, obs: Observation) -> ServoMemory:
        return ServoMemory()

    def keeps_stub_shadow(self, obs: Observation) -> bool:
        return keeps_stub_shadow(self.cfg, obs)

    def decide(self, obs: Observation, memory: ServoMemory) -> tuple[Command, ServoMemory]:
        return decide(self.cfg, obs, memory)
