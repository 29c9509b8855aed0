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
