"""Depth past the point where the shadow hides: extrapolate the end of the light ray from its samples.

While the tip slides down the light ray through a target (its shadow held on the target's shadow),
each frame gives a sample: the tip's position from the joint readings (mm, trocar frame) and its image
distance d to the target (px). Along a straight 3-D line seen by a distant camera, position is affine
in d (a d² term absorbs the perspective), so the fit's value at d = 0 is the target itself — also
where the shadow has long hidden under the cannula (a retinal target's always does).

The perspective is known in form: a straight 3-D line P(s) = E + s·u, seen by a pinhole camera ``Z`` mm above E,
images at d = A·s / (Z − s·u_z) from E's image, so exactly P(d) = E + w1·d / (1 + w1_z·d / Z) (one line's 6 numbers
and the camera's distance, no free d² term). With ``perspective_mm`` = Z the fit uses that model: as few unknowns as
the affine one, without its bias (the height h climbed, relative h / Z, bends the line; extrapolated over the hidden
last stretch it shifts the end).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np


@dataclass(frozen=True)
class RayFit:
    """A 3-D path fitted against an image coordinate: P(d) = end + d·w1 + d²·w2 (mm, d in px).

    ``end`` is the point the path reaches at d = 0 (mm); ``n`` samples spanning ``span_px``;
    ``rms_mm`` the weighted residual; ``quadratic`` whether the d² term was fitted; ``beta`` the
    fitted offset scale; ``end_se`` the end's standard errors from the residuals.
    """

    end: np.ndarray
    w1: np.ndarray
    w2: np.ndarray
    n: int
    span_px: float
    rms_mm: float
    quadratic: bool
    beta: float = 0.0
    end_se: np.ndarray | None = None  # standard errors of ``end`` (mm) from the residuals
    end_se_noise: np.ndarray | None = None  # ... propagated from known per-sample stds (``sample_sigma``)
    sin_cross: float | None = None  # when the end is a light ray × camera ray crossing: the sine of their angle
    gamma: float = 0.0  # the perspective model's w1_z / Z (1/px; 0: affine or free d² term)

    def at(self, d: float) -> np.ndarray:
        return self.end + d / (1.0 + self.gamma * d) * self.w1 + d * d * self.w2


def fit_ray_end(points, d, weights=None, quadratic_min_n: int = 4, quadratic_min_span_px: float = 20.0,
                offsets=None, beta_prior: float = 0.0, beta_prior_weight: float = 0.0,
                sample_sigma=None, perspective_mm: float = 0.0, iterations: int = 5) -> RayFit | None:
    """Fit tip positions ``points`` (n×3, mm) against their image distance ``d`` (px) to the goal.

    Along the light ray through a target, the tip's 3-D position is an affine function of its image
    distance to the target (exactly, for a distant camera; a d² term absorbs the perspective), so the
    intercept is the target's position in the frame of ``points`` — even where d < the distance at
    which the shadow hides under the cannula. ``offsets`` (n×3, optional) are per-sample directions
    of a known shape but unknown common scale β (how far off the ray a sample lies per unit of its
    measured shadow error): the model is points = end + d·w1 + d²·w2 + β·offsets, β fitted with a
    ridge towards ``beta_prior`` of weight ``beta_prior_weight``. ``sample_sigma`` (n,, mm, optional):
    each sample's noise std (every coordinate), propagated through the weighted fit to ``end_se_noise``.
    ``perspective_mm`` > 0: the camera's distance above the end (mm), and the exact perspective model
    P = end + w1·d / (1 + γ·d), γ = w1_z / ``perspective_mm``, instead of the d² term: affine fits in d / (1 + γ·d),
    γ from the last one's w1, ``iterations`` times (the correction is h / Z, a few percent: it settles in two).
    None with fewer than 2 samples or no spread in d.
    """
    if perspective_mm > 0.0:
        dd = np.asarray(d, dtype=float)
        gamma, fit = 0.0, None
        for _ in range(max(int(iterations), 1)):
            den = 1.0 + gamma * dd
            if dd.size and float(den.min()) <= 0.1:  # (a line climbing past a tenth of the camera distance: not in the eye)
                return None
            fit = fit_ray_end(points, dd / den, weights, 10**9, quadratic_min_span_px, offsets, beta_prior,
                              beta_prior_weight, sample_sigma)
            if fit is None:
                return None
            used, gamma = gamma, float(fit.w1[2]) / perspective_mm
        return replace(fit, span_px=float(dd.max() - dd.min()), gamma=used)
    P = np.asarray(points, dtype=float)
    d = np.asarray(d, dtype=float)
    if P.ndim != 2 or P.shape[1] != 3 or d.shape != (P.shape[0],):
        raise ValueError(f"fit_ray_end: points {P.shape} must be (n, 3) and d {d.shape} must be (n,)")
    w = np.ones_like(d) if weights is None else np.asarray(weights, dtype=float)
    if d.size < 2 or float(d.max() - d.min()) < 1e-6:
        return None
    span = float(d.max() - d.min())
    quad = d.size >= quadratic_min_n and span >= quadratic_min_span_px
    basis = [np.ones_like(d), d] + ([d * d] if quad else [])
    k = len(basis)
    n = d.size
    # unknowns: k coefficient vectors (3 each), then β; rows: 3 per sample
    X = np.zeros((3 * n, 3 * k + 1))
    for j, b in enumerate(basis):
        for ax in range(3):
            X[ax::3, 3 * j + ax] = b
    y = P.reshape(-1).copy()
    if offsets is not None:
        O = np.asarray(offsets, dtype=float)
        if O.shape != P.shape:
            raise ValueError(f"fit_ray_end: offsets {O.shape} must match points {P.shape}")
        X[:, -1] = O.reshape(-1)
    sw = np.repeat(np.sqrt(w), 3)
    Xw, yw = X * sw[:, None], y * sw
    reg = np.zeros((1, X.shape[1]))
    reg[0, -1] = math.sqrt(beta_prior_weight * float(w.sum())) if offsets is not None else 1.0
    rhs = np.array([reg[0, -1] * beta_prior if offsets is not None else 0.0])
    coef, *_ = np.linalg.lstsq(np.vstack([Xw, reg]), np.concatenate([yw, rhs]), rcond=None)
    C = coef[:-1].reshape(k, 3)
    res = (y - X @ coef).reshape(n, 3)
    rms = math.sqrt(float(np.sum(w[:, None] * res**2)) / float(w.sum()))
    w2 = C[2] if quad else np.zeros(3)
    # standard errors of the end from the weighted residuals (the noise the samples carry)
    M = np.vstack([Xw, reg])
    dof = max(3 * n - (3 * k + (1 if offsets is not None else 0)), 1)
    s2 = float(np.sum((yw - Xw @ coef) ** 2)) / dof
    try:
        inv = np.linalg.inv(M.T @ M + 1e-12 * np.eye(M.shape[1]))
    except np.linalg.LinAlgError:
        inv = None
    se = np.full(3, np.inf) if inv is None else np.sqrt(np.maximum(np.diag(s2 * inv)[:3], 0.0))
    se_noise = None
    if sample_sigma is not None:
        sig = np.asarray(sample_sigma, dtype=float)
        if sig.shape != d.shape:
            raise ValueError(f"fit_ray_end: sample_sigma {sig.shape} must be (n,) like d {d.shape}")
        if inv is None:
            se_noise = np.full(3, np.inf)
        else:  # the sandwich (MᵀM)⁻¹ Xwᵀ diag(w σ²) Xw (MᵀM)⁻¹ of the weighted least squares
            XtD = Xw.T * np.repeat(w * sig * sig, 3)[None, :]
            cov_n = inv @ (XtD @ Xw) @ inv
            se_noise = np.sqrt(np.maximum(np.diag(cov_n)[:3], 0.0))
    return RayFit(C[0].copy(), C[1].copy(), np.asarray(w2).copy(), int(n), span, rms, quad, float(coef[-1]), se,
                  se_noise)
