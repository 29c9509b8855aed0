"""Depth from the tip–shadow gap history: fit gap(z) and extrapolate where it reaches a given gap.

Over a plane at height z0, a point light at height b casts the shadow of a tip at height z a
distance ∝ (z − z0)/(b − z) away from the tip, so the image gap along the light line follows

    g(z) = a · (z − z0) / (b − z)            (px; z the tip's relative height from the joints, mm)

exactly for a planar retina and a distant camera, and closely for the eye's sphere. The fit is
linear in (a, a·z0) for a fixed pole b; b is chosen on a grid by the pixel residual plus a weak
prior on the light's height above the samples (it only matters when the samples span little height).
The retina under the tip is where g = 0; a floating target's height is where g = the target's gap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_POLE_GRID = np.geomspace(2.0, 200.0, 64)  # light height above the lowest sample, mm


@dataclass(frozen=True)
class GapFit:
    """The fitted g(z) = a (z − z0)/(b − z): ``a`` px, ``z0`` and ``b`` mm (relative heights).

    ``n`` samples spanning ``span_mm`` of height; ``rms_px`` the weighted pixel residual.
    """

    a: float
    z0: float
    b: float
    n: int
    span_mm: float
    rms_px: float

    def gap_at(self, z: float) -> float:
        """Predicted gap (px) at tip height z (mm)."""
        return self.a * (z - self.z0) / (self.b - z)

    def z_at(self, gap: float) -> float:
        """Tip height (mm) where the gap equals ``gap`` (px); ``gap = 0`` is the surface below."""
        return (gap * self.b + self.a * self.z0) / (self.a + gap)

    def slope_at(self, z: float) -> float:
        """dg/dz (px per mm) at height z."""
        return self.a * (self.b - self.z0) / (self.b - z) ** 2


def fit_gap_height(z, gap, weights=None, pole_prior_mm: float = 10.0, pole_prior_sd_mm: float = 5.0,
                   noise_px: float = 0.5) -> GapFit | None:
    """Fit g(z) to samples (z mm, gap px) with optional weights; None if under-determined or unphysical.

    Needs ≥ 2 samples at distinct heights. With two, the pole comes from the prior (the light sits
    ``pole_prior_mm`` above the samples); with more, the data decide. ``noise_px`` sets how strongly the
    prior is held against the residual. The result must have a > 0 and z0 below every sample.
    """
    z = np.asarray(z, dtype=float)
    g = np.asarray(gap, dtype=float)
    if z.shape != g.shape or z.ndim != 1:
        raise ValueError(f"fit_gap_height: z {z.shape} and gap {g.shape} must be equal 1-D shapes")
    w = np.ones_like(z) if weights is None else np.asarray(weights, dtype=float)
    ok = np.isfinite(z) & np.isfinite(g) & (w > 0)
    z, g, w = z[ok], g[ok], w[ok]
    if z.size < 2 or float(z.max() - z.min()) < 1e-4:
        return None
    X = np.stack([z, -np.ones_like(z)], axis=1)
    XtW = X.T * w
    M = XtW @ X
    try:
        beta1 = np.linalg.solve(M, XtW @ g)  # (a, c) = b·beta1 − beta2, c = a·z0
        beta2 = np.linalg.solve(M, XtW @ (g * z))
    except np.linalg.LinAlgError:
        return None
    zmin = float(z.min())
    b = zmin + _POLE_GRID  # (G,)
    a = b * beta1[0] - beta2[0]
    c = b * beta1[1] - beta2[1]
    with np.errstate(divide="ignore", invalid="ignore"):
        pred = (a[:, None] * z[None, :] - c[:, None]) / (b[:, None] - z[None, :])
    sse = np.sum(w[None, :] * (g[None, :] - pred) ** 2, axis=1) / float(w.sum()) * z.size
    prior = (noise_px * (_POLE_GRID - pole_prior_mm) / pole_prior_sd_mm) ** 2
    cost = np.where((a > 0) & np.isfinite(sse), sse + prior, np.inf)
    k = int(np.argmin(cost))
    if not math.isfinite(float(cost[k])):
        return None
    z0 = float(c[k] / a[k])
    if z0 >= zmin:
        return None
    rms = math.sqrt(float(sse[k]) / z.size)
    return GapFit(float(a[k]), z0, float(b[k]), int(z.size), float(z.max() - zmin), rms)


@dataclass(frozen=True)
class RayFit:
    """A 3-D path fitted against an image coordinate: P(d) = end + d·w1 + d²·w2 (mm, d in px).

    ``end`` is the point the path reaches at d = 0 (mm); ``n`` samples spanning ``span_px``;
    ``rms_mm`` the weighted residual; ``quadratic`` whether the d² term was fitted.
    """

    end: np.ndarray
    w1: np.ndarray
    w2: np.ndarray
    n: int
    span_px: float
    rms_mm: float
    quadratic: bool
    beta: float = 0.0

    def at(self, d: float) -> np.ndarray:
        return self.end + d * self.w1 + d * d * self.w2


def fit_ray_end(points, d, weights=None, quadratic_min_n: int = 4, quadratic_min_span_px: float = 20.0,
                offsets=None, beta_prior: float = 0.0, beta_prior_weight: float = 0.0) -> RayFit | None:
    """Fit tip positions ``points`` (n×3, mm) against their image distance ``d`` (px) to the goal.

    Along the light ray through a target, the tip's 3-D position is an affine function of its image
    distance to the target (exactly, for a distant camera; a d² term absorbs the perspective), so the
    intercept is the target's position in the frame of ``points`` — even where d < the distance at
    which the shadow hides under the cannula. ``offsets`` (n×3, optional) are per-sample directions
    of a known shape but unknown common scale β (how far off the ray a sample lies per unit of its
    measured shadow error): the model is points = end + d·w1 + d²·w2 + β·offsets, β fitted with a
    ridge towards ``beta_prior`` of weight ``beta_prior_weight``. None with fewer than 2 samples or
    no spread in d.
    """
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
    return RayFit(C[0].copy(), C[1].copy(), np.asarray(w2).copy(), int(n), span, rms, quad, float(coef[-1]))
