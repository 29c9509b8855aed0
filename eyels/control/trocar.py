"""The trocar's image point estimated by least squares from several cannula lines (paper §II-A).

Every cannula line passes through the RCM in 3-D, so every image of it passes through the image of
the RCM: the point nearest (in the least-squares sense) to ≥ 3 lines at different azimuths is the
trocar. The closed loop's probing routine (:func:`eyels.runner.run_episode`, ``perception.trocar=estimated``)
turns the cannula through :func:`probe_offsets` at an episode's start and fits the lines it saw.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np



class TrocarEstimateError(ValueError):
    """Too few lines, or lines too close to parallel, to locate the trocar."""


def fit_trocar(points: Sequence, directions: Sequence, min_lines: int = 3,
               min_sin: float = 1e-4) -> np.ndarray:
    """Least-squares intersection (px) of image lines ``points[i] + s·directions[i]``.

    Minimises Σ (n_i · (p − a_i))² with n_i the unit normal of line i. Raises
    :class:`TrocarEstimateError` for fewer than ``min_lines`` lines or a near-singular system
    (smallest eigenvalue / largest < ``min_sin``², i.e. the lines are nearly parallel).
    """
    a = np.asarray(points, dtype=float).reshape(-1, 2)
    d = np.asarray(directions, dtype=float).reshape(-1, 2)
    if len(a) != len(d):
        raise TrocarEstimateError(f"fit_trocar: {len(a)} points but {len(d)} directions")
    if len(a) < min_lines:
        raise TrocarEstimateError(f"fit_trocar: {len(a)} lines given, need at least {min_lines}")
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    if np.any(norm == 0) or not np.all(np.isfinite(a)) or not np.all(np.isfinite(d)):
        raise TrocarEstimateError("fit_trocar: a line has a zero or non-finite direction or point")
    n = np.stack([-d[:, 1], d[:, 0]], axis=1) / norm
    A = n.T @ n
    b = n.T @ np.sum(n * a, axis=1)
    ev = np.linalg.eigvalsh(A)
    if ev[0] <= (min_sin**2) * ev[-1]:
        raise TrocarEstimateError(f"fit_trocar: lines nearly parallel (eigenvalue ratio {ev[0] / ev[-1]:.2e})")
    return np.linalg.solve(A, b)


def probe_offsets(span_deg: float, step_deg: float) -> list[float]:
    """The azimuth step sequence of the probing routine: out to +span, over to −span, back to 0 (deg).

    E.g. span 1°, step 0.5° → [+.5, +.5, −.5, −.5, −.5, −.5, +.5, +.5] (8 steps, 5 distinct azimuths).
    """
    k = int(round(span_deg / step_deg))
    if k < 1 or abs(k * step_deg - span_deg) > 1e-9:
        raise TrocarEstimateError(f"trocar probing: span_deg {span_deg} must be a positive multiple of "
                                  f"step_deg {step_deg}")
    return [step_deg] * k + [-step_deg] * (2 * k) + [step_deg] * k


def unique_lines(points: Sequence, directions: Sequence) -> tuple[list, list]:
    """The distinct lines among (point, direction) pairs: identical ones add nothing to a fit but weight."""
    uniq = {}
    for p, dd in zip(points, directions):
        uniq.setdefault((round(math.atan2(dd[1], dd[0]), 9), round(p[0], 6), round(p[1], 6)), (p, dd))
    return [v[0] for v in uniq.values()], [v[1] for v in uniq.values()]
