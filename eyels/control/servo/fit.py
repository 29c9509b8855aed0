"""The light ray's fitted end and its uncertainty: the servo's estimate of the target, and of the retina below a
target the surgeon stated retinal.

A light-ray sample (a row): the tip's position on the ray (x, y, z mm, trocar frame, moved onto the ray across the
light line), its image distance d to the target along the light line (px), the offset o (3, mm per unit β) along the
camera ray that the shadow's along-line error calls for, β = 1/k_z, the sample's std (mm), the tip's std (px), and
the tip–shadow gap along the light line (px).
The fit P(d) = end + w1·d (+ w2·d² once the samples cover most of the way) is affine in d along a straight line seen
from afar (:func:`eyels.control.depth.fit_ray_end`); its end is the target.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from eyels.control import depth, projective
from eyels.control.servo.config import ServoConfig


def ray_fit(cfg: ServoConfig, wfit: float, samples: tuple, careful: bool = False, tip_fit=None,
            target=None) -> tuple[depth.RayFit | None, float]:
    """The light ray's fitted end and an uncertainty of its height (mm).

    The uncertainty: the linear and quadratic models' disagreement, or ``linear_unc_frac`` of the extrapolated
    height for a linear fit alone, and at least ``unc_sigmas`` standard errors of the end. ``careful`` (measured
    keypoint noise or a rough robot): a linear fit only (a d² term fitted to noisy samples extrapolates their
    noise), the samples' off-ray corrections and stds propagated, and with the tip's projective model ``tip_fit``
    the end where the 3-D light ray meets the camera ray through ``target`` (exact perspective). Otherwise that
    crossing is a second opinion: where it ends higher, the extrapolation may be too low (a long, steep ray)."""
    if len(samples) < 2:
        return None, math.inf
    S = np.array(samples)
    w = 1.0 / (np.abs(S[:, 3]) + wfit) ** 2
    dmax = float(np.abs(S[:, 3]).max())
    kw = dict(offsets=S[:, 4:7], beta_prior=float(np.mean(S[:, 7])), beta_prior_weight=cfg.beta_prior_weight)
    # the d² term only once the samples cover most of the way to the end (else it extrapolates wildly)
    qkw = dict(quadratic_min_n=10**9) if careful else dict(quadratic_min_span_px=max(wfit, 0.6 * dmax))
    fit = depth.fit_ray_end(S[:, :3], S[:, 3], w, **qkw, **kw)
    # usable only if the samples spread along the ray and its end lies below them (the ray descends to the goal)
    if fit is None or fit.span_px < 0.25 * dmax or fit.end[2] >= (S[:, 2] - fit.beta * S[:, 6]).min():
        return None, math.inf
    stat = cfg.unc_sigmas * float(fit.end_se[2]) if fit.n >= 4 else 0.0
    if careful and cfg.correction_unc > 0.0:
        # the off-ray corrections β·o carry β's error (B's k_z): this fraction of each, propagated to the end
        sig_c = cfg.correction_unc * S[:, 7] * np.linalg.norm(S[:, 4:7], axis=1)
        if float(sig_c.max()) > 0.0:
            fit_c = depth.fit_ray_end(S[:, :3], S[:, 3], w, sample_sigma=np.maximum(sig_c, 1e-9), **qkw, **kw)
            stat = max(stat, cfg.unc_sigmas * float(fit_c.end_se_noise[2]))
    if float(S[:, 8:10].max()) > 0.0:
        # measured noise: each sample's std (mm) from its shadow and tip, and d's std (px) × the ray's height per px
        sig = np.hypot(S[:, 8], S[:, 9] * float(np.linalg.norm(fit.w1)))
        fit_n = depth.fit_ray_end(S[:, :3], S[:, 3], w, sample_sigma=sig, **qkw, **kw)
        stat = max(stat, cfg.unc_sigmas * float(fit_n.end_se_noise[2]))
    cross = _camera_ray_crossing(cfg, S, fit, tip_fit, target)
    if careful and cross is not None:
        return replace(fit, end=cross[0], sin_cross=float(cross[2])), cfg.unc_sigmas * float(cross[1][2])
    if fit.quadratic:
        lin = depth.fit_ray_end(S[:, :3], S[:, 3], w, quadratic_min_n=10**9, **kw)
        unc = max(abs(float(fit.end[2] - lin.end[2])), stat)
    else:
        unc = max(cfg.linear_unc_frac * max(float((S[:, 2] - fit.beta * S[:, 6]).min() - fit.end[2]), 0.0), stat)
    if cross is not None:
        unc = max(unc, float(cross[0][2] - fit.end[2]))
    return fit, unc


def _camera_ray_crossing(cfg: ServoConfig, S: np.ndarray, fit, tip_fit, target):
    """Where the light ray (the samples as 3-D points, moved onto it) meets the camera ray through ``target`` (the
    tip's projective model): (end, its std, the rays' sine), or None."""
    if tip_fit is None or target is None or fit.n < 3:
        return None
    ray = projective.camera_ray(tip_fit, target)
    if ray is None:
        return None
    pts = S[:, :3] - S[:, 7:8] * S[:, 4:7]  # the samples moved onto the ray (β = 1/k_z of each)
    sig = np.hypot(np.hypot(S[:, 8], 0.3 * S[:, 7] * np.linalg.norm(S[:, 4:7], axis=1)), cfg.sample_floor_mm)
    s_min = float(np.linalg.svd(tip_fit.jacobian(fit.end), compute_uv=False)[-1])
    res = projective.line_ray_end(pts, sig, ray, tip_fit.se(fit.end) / max(s_min, 1e-9))
    return None if res is None or res[0][2] >= pts[:, 2].min() else res


def extrapolation_unc(cfg: ServoConfig, samples: tuple, fit: depth.RayFit) -> float:
    """The retinal floor's least uncertainty (mm): ``extrap_unc_frac`` × the height the fit extrapolates below its
    lowest sample (on the ray: z − β·o_z), less where the nearest sample lies within half the samples' span of the
    end (× min(1, 2·d_near / span)). With learned keypoints the end's error grows with that height."""
    S = np.array(samples)
    height = float((S[:, 2] - fit.beta * S[:, 6]).min() - fit.end[2])
    ramp = min(1.0, 2.0 * float(np.abs(S[:, 3]).min()) / max(fit.span_px, 1e-9))
    return cfg.extrap_unc_frac * max(height, 0.0) * ramp


def retinal_floor(cfg: ServoConfig, wfit: float, samples: tuple, careful: bool, fit, unc: float, sigma: float,
                  noise_px: float, tip_fit=None, target=None) -> float:
    """The height (mm, trocar frame) a retinal target's tip must stay above: the fit's end + ``min_clearance_mm`` +
    its uncertainty. With measured keypoint noise (``sigma`` above ``noise_px``, px; exact keypoints fit the end
    within microns) the uncertainty is at least the extrapolation's (:func:`extrapolation_unc`) and high enough to lie
    above the other fit too (the careful and the plain fit can disagree by more than either's uncertainty: a biased
    shadow tip, a curved ray), unless that one is less certain than ``two_fits_max_alt_unc_mm``."""
    u = unc
    if sigma > noise_px:
        alt, alt_unc = ray_fit(cfg, wfit, samples, not careful, tip_fit, target)
        if alt is not None and math.isfinite(alt_unc) and not (0.0 < cfg.two_fits_max_alt_unc_mm < alt_unc):
            u = max(u, float(alt.end[2]) + alt_unc - float(fit.end[2]))
        u = max(u, extrapolation_unc(cfg, samples, fit))
    return float(fit.end[2]) + cfg.min_clearance_mm + u


def gap_floor(cfg: ServoConfig, wfit: float, samples: tuple) -> float:
    """The retina's floor from the tip and its shadow alone (mm, trocar frame; −inf: not enough samples): along the
    approach the tip's height is affine in its gap to its own shadow, which closes where the tip would meet the
    retina; the samples' heights against their gaps, extrapolated to a zero gap, plus ``min_clearance_mm`` and an
    uncertainty (``unc_sigmas`` standard errors, at least ``extrap_unc_frac`` of the extrapolated height). No hand
    mark enters: the guard of a floating target, whose retina lies below the target's light ray."""
    if len(samples) < 3:
        return -math.inf
    S = np.array(samples)
    z, gap = S[:, 2], S[:, 10]
    if float(gap.max() - gap.min()) < wfit:
        return -math.inf
    w = 1.0 / (np.abs(gap) + wfit) ** 2
    X = np.stack([np.ones_like(gap), gap], 1)
    W = np.sqrt(w)
    coef, *_ = np.linalg.lstsq(X * W[:, None], z * W, rcond=None)
    z0, slope = float(coef[0]), float(coef[1])
    if slope <= 0.0:  # the gap must grow with the height
        return -math.inf
    r = z - X @ coef
    dof = max(len(z) - 2, 1)
    cov = np.linalg.pinv((X * w[:, None]).T @ X) * float((w * r * r).sum()) / dof
    se = math.sqrt(max(float(cov[0, 0]), 0.0))
    height = max(float(z.min()) - z0, 0.0)
    return z0 + cfg.min_clearance_mm + max(cfg.unc_sigmas * se, cfg.extrap_unc_frac * height)
