"""The cannula shadow's image direction from the cannula's and the light-probe tip's (the *sector* model).

The shadow of the shaft point P(s) = tip − s·u cast by a point light L onto a flat retina, seen from above
(the microscope is close to orthographic), has the image direction at its tip

    d ∝ t + ρ·w,   t = the cannula's image direction (trocar → tip),  w = unit(light tip − cannula tip),

with ρ = tan(shaft elevation) / tan(light ray's elevation at the tip) ≥ 0: the shadow's direction lies in
the angular sector between the shaft's image and the direction to the light tip, and ρ changes slowly as
the cannula moves. On the paper controller's oracle frames (benchmark targets 0–39, 4000+ frames) ρ lies in
0.57–1.32 (median 0.97) and a constant 0.95 predicts the direction within a median 4.4° (p90 10.4°).

A shadow entering the view at the rim is a cap with no band behind it (a *stub*), whose own direction
(from the cap's arc) is off by 10–30°, and the paper's p_esp = l_cs ∩ l_lp→t moves some 3 px per degree.
So :class:`SectorMemory` takes ρ from the last band-measured direction inside the sector and gives a stub,
or a band direction outside the sector, the direction t + ρ·w (ρ: the last one measured, or a prior).
All points in px, (col, row); directions unit 2-vectors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from eyels.geometry import unit_2d

# a measured direction counts as inside the sector, and sets ρ, for ρ in this range (oracle: 0.57–1.32)
RHO_RANGE = (0.3, 3.0)
# t and w closer than this (sine of their angle) span no sector: the light is degenerate, nothing is changed
MIN_SECTOR_SINE = 0.05


def sector_basis(tip_dir, tip, light_tip) -> tuple[np.ndarray, np.ndarray] | None:
    """(t, w): the cannula's unit image direction and the unit vector from its tip to the light tip; None
    when either is undefined or they are within ``MIN_SECTOR_SINE`` of parallel."""
    t = unit_2d(tip_dir)
    w = unit_2d(np.asarray(light_tip, float) - np.asarray(tip, float))
    if t is None or w is None or abs(t[0] * w[1] - t[1] * w[0]) < MIN_SECTOR_SINE:
        return None
    return t, w


def _rho_of(t: np.ndarray, w: np.ndarray, shadow_dir) -> float | None:
    """:func:`sector_rho` on a sector's basis."""
    a, b = np.linalg.solve(np.stack([t, w], 1), np.asarray(shadow_dir, float))
    if a <= 0.0:
        return None
    rho = float(b / a)
    return rho if RHO_RANGE[0] < rho < RHO_RANGE[1] else None


def sector_rho(tip_dir, tip, light_tip, shadow_dir) -> float | None:
    """ρ with ``shadow_dir`` ∝ t + ρ·w, or None when the direction lies outside the sector (ρ outside
    ``RHO_RANGE``, or pointing away from t) or the sector is undefined."""
    basis = sector_basis(tip_dir, tip, light_tip)
    return None if basis is None else _rho_of(*basis, shadow_dir)


def sector_direction(tip_dir, tip, light_tip, rho: float) -> np.ndarray | None:
    """The unit direction t + ρ·w (None when the sector is undefined)."""
    basis = sector_basis(tip_dir, tip, light_tip)
    return None if basis is None else unit_2d(basis[0] + float(rho) * basis[1])


@dataclass
class SectorMemory:
    """One episode's ρ: the last band-measured one, ``prior`` until one is measured."""

    prior: float
    rho: float | None = None

    def direction(self, tip_dir, tip, light_tip, shadow_dir, stub: bool) -> np.ndarray:
        """The shadow direction to report: a band's own when inside the sector (its ρ remembered), else
        t + ρ·w with the remembered ρ; ``shadow_dir`` unchanged when the sector is undefined."""
        basis = sector_basis(tip_dir, tip, light_tip)  # once a frame: both branches share it
        if basis is None:
            return np.asarray(shadow_dir, float)
        t, w = basis
        if not stub:
            rho = _rho_of(t, w, shadow_dir)
            if rho is not None:
                self.rho = rho
                return np.asarray(shadow_dir, float)
        return unit_2d(t + (self.prior if self.rho is None else self.rho) * w)


__all__ = ["MIN_SECTOR_SINE", "RHO_RANGE", "SectorMemory", "sector_basis", "sector_direction", "sector_rho"]
