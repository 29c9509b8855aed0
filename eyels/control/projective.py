"""The cannula tip's image as a projective function of its joint-measured offset: a denoiser.

The tip's keypoint is the pinhole projection of ``trocar + v``, with ``v`` the tip's offset from the
trocar (mm) that the robot's own joint readings give exactly (:func:`eyels.control.rcm.tip_offset`).
The trocar is fixed, so ``tip_px = π(v)`` for one unknown 3×4 projective map π (a DLT camera in the
trocar frame): 11 numbers, learned from every frame's (v, measured tip) pair. Nothing is calibrated
beforehand; no camera, light or scene value is read.

With noisy keypoints (learned perception) the fit does three things at once:

- ``sigma_px``: the keypoint noise (px, per coordinate), from the residuals (exactly 0 for oracle
  keypoints, so a noise-free run can tell it is one);
- ``predict(v)``: the tip's image at the current readings, averaged over all frames (error ≈ σ·√(11/n)
  instead of σ);
- ``jacobian(v)``: the tip's exact image Jacobian (px per mm), with no Broyden noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

N_PARAMS = 11


@dataclass(frozen=True)
class ProjectiveFit:
    """π(v) = (a·V + a0, b·V + b0) / (1 + c·V) with V = v − ``center`` (mm → px).

    ``x`` = (a, a0, b, b0, c) (11 numbers); ``cov`` their covariance (px² units, from ``sigma_px``);
    ``n`` samples, ``sigma_px`` the residual std per coordinate, ``span_mm`` the smallest standard
    deviation of the samples over the directions of 3-D space (0: they lie in a plane or on a line).
    """

    x: np.ndarray
    center: np.ndarray
    cov: np.ndarray
    n: int
    sigma_px: float
    span_mm: float

    def _row(self, v) -> tuple[np.ndarray, float]:
        V = np.asarray(v, dtype=float) - self.center
        return V, 1.0 + float(self.x[8:11] @ V)

    def predict(self, v) -> np.ndarray:
        """The tip's image (px) at offset ``v`` (mm)."""
        V, den = self._row(v)
        x = self.x
        return np.array([float(x[0:3] @ V) + x[3], float(x[4:7] @ V) + x[7]]) / den

    def jacobian(self, v) -> np.ndarray:
        """∂π/∂v at ``v`` (2×3, px per mm)."""
        V, den = self._row(v)
        x = self.x
        p = self.predict(v)
        return (np.vstack([x[0:3], x[4:7]]) - np.outer(p, x[8:11])) / den

    def se(self, v) -> float:
        """Standard error (px, per coordinate, the larger of the two) of :meth:`predict` at ``v``."""
        V, den = self._row(v)
        p = self.predict(v)
        out = 0.0
        for k in range(2):
            g = np.zeros(N_PARAMS)
            g[4 * k:4 * k + 3] = V / den
            g[4 * k + 3] = 1.0 / den
            g[8:11] = -p[k] * V / den
            out = max(out, float(g @ self.cov @ g))
        return math.sqrt(max(out, 0.0))


def fit_projective(V, U, c_prior_mm: float = 0.02, iterations: int = 2) -> ProjectiveFit | None:
    """Fit π to offsets ``V`` (n×3, mm) and image points ``U`` (n×2, px); None with n < 8.

    Linear DLT least squares (``u·(1 + c·V) = a·V + a0``), re-weighted ``iterations`` times by the
    fitted denominators so the residuals are image residuals. The perspective terms c get a prior
    std of ``c_prior_mm`` (1/mm; ≈ 1/camera distance is typical) worth one px of residual, so a
    cluster of samples (small moves near the goal) is fitted as an affine map; directions never
    explored stay at zero (a tiny ridge) instead of arbitrary.
    """
    V = np.asarray(V, dtype=float)
    U = np.asarray(U, dtype=float)
    if V.ndim != 2 or V.shape[1] != 3 or U.shape != (V.shape[0], 2):
        raise ValueError(f"fit_projective: V {V.shape} must be (n, 3) and U {U.shape} must be (n, 2)")
    n = V.shape[0]
    if n < 8:
        return None
    center = V.mean(axis=0)
    W = V - center
    ones = np.ones((n, 1))
    zeros = np.zeros((n, 4))
    X = np.vstack([np.hstack([W, ones, zeros, -U[:, :1] * W]),
                   np.hstack([zeros, W, ones, -U[:, 1:] * W])])
    y = np.concatenate([U[:, 0], U[:, 1]])
    scale = np.sqrt(np.maximum(np.sum(X * X, axis=0), 1e-300))
    lam = 1e-6 * scale
    lam[8:11] = np.maximum(lam[8:11], 1.0 / c_prior_mm)
    den = np.ones(n)
    for _ in range(max(1, iterations)):
        sw = np.concatenate([1.0 / den, 1.0 / den])
        Xw = X * sw[:, None]
        M = np.vstack([Xw, np.diag(lam)])
        rhs = np.concatenate([y * sw, np.zeros(N_PARAMS)])
        x, *_ = np.linalg.lstsq(M, rhs, rcond=None)
        den = 1.0 + W @ x[8:11]
        if np.any(den <= 0.05):
            return None
    pred_u = (W @ x[0:3] + x[3]) / den
    pred_v = (W @ x[4:7] + x[7]) / den
    rss = float(np.sum((pred_u - U[:, 0]) ** 2 + (pred_v - U[:, 1]) ** 2))
    dof = 2 * n - N_PARAMS
    sigma = math.sqrt(rss / dof) if dof > 0 else math.inf
    sw = np.concatenate([1.0 / den, 1.0 / den])
    Xw = X * sw[:, None]
    try:
        cov = (sigma * sigma if math.isfinite(sigma) else 1e6) * np.linalg.inv(Xw.T @ Xw + np.diag(lam * lam))
    except np.linalg.LinAlgError:
        return None
    ev = np.linalg.eigvalsh(np.cov(W.T)) if n > 1 else np.zeros(3)
    span = math.sqrt(max(float(ev.min()), 0.0))
    return ProjectiveFit(x, center, cov, n, sigma, span)


def camera_ray(fit: ProjectiveFit, px) -> tuple[np.ndarray, np.ndarray] | None:
    """The 3-D line of offsets v (mm) that π maps to the image point ``px``: (a point on it, unit direction)."""
    x = fit.x
    u, w = float(px[0]), float(px[1])
    n1 = x[0:3] - u * x[8:11]
    n2 = x[4:7] - w * x[8:11]
    d = np.cross(n1, n2)
    nd = float(np.linalg.norm(d))
    if nd < 1e-12:
        return None
    N = np.vstack([n1, n2])
    rhs = np.array([u - x[3], w - x[7]])
    p0, *_ = np.linalg.lstsq(N, rhs, rcond=None)  # the minimum-norm point (V frame) on both planes
    return p0 + fit.center, d / nd


def line_ray_end(points, sigmas, ray: tuple[np.ndarray, np.ndarray], ray_sigma_mm: float = 0.0):
    """Where a 3-D line fitted to ``points`` (n×3, mm; stds ``sigmas``) meets the camera ray ``ray``.

    The line: weighted centroid and principal direction. The end: the midpoint of the two lines'
    closest approach. Its standard error (mm, per coordinate, a first-order bound): the line's lateral
    error at the end (centroid and direction errors) and the ray's own lateral error ``ray_sigma_mm``,
    both divided by the sine of the angle between the lines (near-parallel lines meet uncertainly).
    Returns (end (3,), se (3,), sin angle) or None with fewer than 2 points.
    """
    P = np.asarray(points, dtype=float)
    s = np.maximum(np.asarray(sigmas, dtype=float), 1e-6)
    if P.shape[0] < 2:
        return None
    w = 1.0 / (s * s)
    c = (P * w[:, None]).sum(axis=0) / w.sum()
    D = P - c
    ev, evec = np.linalg.eigh((D * w[:, None]).T @ D)
    u = evec[:, -1]
    q0, n = ray
    # closest approach of c + a·u and q0 + b·n
    r = c - q0
    un = float(u @ n)
    den = 1.0 - un * un
    if den < 1e-12:
        return None
    a = (un * float(n @ r) - float(u @ r)) / den
    b = (float(n @ r) - un * float(u @ r)) / den
    end = 0.5 * ((c + a * u) + (q0 + b * n))
    t = D @ u
    lat2 = 1.0 / w.sum() + a * a / max(float((w * t * t).sum()), 1e-12)
    n_pts = P.shape[0]
    if n_pts > 2:  # the points scatter more about the line than their stds say: scale up (χ² per dof)
        perp = D - np.outer(t, u)
        chi2 = float((w * np.sum(perp * perp, axis=1)).sum()) / (2 * (n_pts - 2))
        lat2 *= max(1.0, chi2)
    sin = math.sqrt(den)
    se_along = math.sqrt(lat2 + ray_sigma_mm ** 2) / sin
    se = np.sqrt(lat2 + (se_along * u) ** 2)
    return end, se, sin
