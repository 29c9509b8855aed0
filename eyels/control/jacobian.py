"""Online image-Jacobian estimation for uncalibrated visual servoing: probes, Broyden, damped solves.

The Jacobian maps a tip displacement (mm, in the trocar frame of the robot's joint readings) to an
image-feature displacement (px). Working in the tip's Cartesian offset rather than in joint space
keeps the matrix nearly constant over the workspace (it is the microscope's local affine projection),
so a few probes plus rank-one Broyden corrections track it well.
"""

from __future__ import annotations

import math

import numpy as np


def jacobian_from_moves(dvs: np.ndarray, dfs: np.ndarray, rcond: float = 1e-6) -> np.ndarray:
    """Least-squares Jacobian J (m×n) with ``df ≈ J dv`` from k ≥ n moves ``dvs`` (k×n) and ``dfs`` (k×m).

    Raises ``ValueError`` when the moves do not span the n directions.
    """
    dvs = np.atleast_2d(np.asarray(dvs, dtype=float))
    dfs = np.atleast_2d(np.asarray(dfs, dtype=float))
    if dvs.shape[0] != dfs.shape[0]:
        raise ValueError(f"jacobian_from_moves: {dvs.shape[0]} moves but {dfs.shape[0]} feature changes")
    if np.linalg.matrix_rank(dvs, tol=rcond * max(1.0, float(np.abs(dvs).max()))) < dvs.shape[1]:
        raise ValueError(f"jacobian_from_moves: the {dvs.shape[0]} moves do not span {dvs.shape[1]} directions")
    sol, *_ = np.linalg.lstsq(dvs, dfs, rcond=None)
    return sol.T


def broyden_update(J: np.ndarray, dv: np.ndarray, df: np.ndarray, gain: float = 1.0,
                   min_step: float = 1e-6) -> np.ndarray:
    """Broyden's rank-one correction: the new J satisfies ``df = J dv`` along ``dv`` (``gain`` = 1).

    Moves shorter than ``min_step`` leave J unchanged (they carry mostly noise).
    """
    dv = np.asarray(dv, dtype=float)
    n2 = float(dv @ dv)
    if n2 < min_step * min_step:
        return J
    r = np.asarray(df, dtype=float) - J @ dv
    return J + gain * np.outer(r, dv) / n2


def damped_solve(J: np.ndarray, rhs: np.ndarray, damping: float = 0.0) -> np.ndarray:
    """Damped least squares x = argmin ‖J x − rhs‖² + damping²‖x‖² (Levenberg–Marquardt step)."""
    J = np.asarray(J, dtype=float)
    n = J.shape[1]
    return np.linalg.solve(J.T @ J + damping * damping * np.eye(n), J.T @ np.asarray(rhs, dtype=float))


def null_direction(B: np.ndarray) -> np.ndarray:
    """Unit vector spanning the null space of a rank-2 2×3 matrix (the cross product of its rows)."""
    n = np.cross(np.asarray(B[0], dtype=float), np.asarray(B[1], dtype=float))
    norm = float(np.linalg.norm(n))
    if norm < 1e-12:
        raise ValueError("null_direction: the rows are parallel (rank < 2)")
    return n / norm


def pinv_solve(J: np.ndarray, rhs: np.ndarray, rcond: float = 1e-6) -> np.ndarray:
    """Minimum-norm least-squares solution of J x = rhs."""
    return np.linalg.lstsq(np.asarray(J, dtype=float), np.asarray(rhs, dtype=float), rcond=rcond)[0]


def local_affine_fit(V, F, v_now, sigma: float, curvature: float, J_prior=None, prior_std: float = math.inf):
    """Locally weighted affine fit of image points ``F`` (n×m, px) at offsets ``V`` (n×3, mm) around ``v_now``.

    Model F_i ≈ f + J (V_i − v_now); sample weights 1 / (σ² + (curvature·|V_i − v_now|²)²): the
    noise (σ px) plus the affine model's own error (``curvature`` px/mm²). ``J_prior`` (m×3) with
    ``prior_std`` (px/mm per entry) regularises directions the samples do not explore. Returns
    (f (m,), J (m×3), se_f (px, per coordinate)) or None when under-determined.
    """
    V = np.asarray(V, dtype=float)
    F = np.asarray(F, dtype=float)
    D = V - np.asarray(v_now, dtype=float)
    r2 = np.sum(D * D, axis=1)
    w = 1.0 / (sigma * sigma + (curvature * r2) ** 2)
    X = np.hstack([np.ones((len(D), 1)), D])
    N = (X * w[:, None]).T @ X
    rhs = (X * w[:, None]).T @ F
    if J_prior is not None and math.isfinite(prior_std) and prior_std > 0:
        lam = 1.0 / (prior_std * prior_std)
        N[1:, 1:] += lam * np.eye(3)
        rhs[1:, :] += lam * np.asarray(J_prior, dtype=float).T
    try:
        cov = np.linalg.inv(N)
    except np.linalg.LinAlgError:
        return None
    sol = cov @ rhs
    if not np.all(np.isfinite(sol)):
        return None
    return sol[0], sol[1:].T, math.sqrt(max(float(cov[0, 0]), 0.0))
