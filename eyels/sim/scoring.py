"""Episode scoring against the scene's 3-D truth (docs/ARCHITECTURE.md, Metrics): clearances, final errors.

Per episode, at the arrival step (or the last step): ``dz`` = tip_z − target_z (signed mm),
``clearance`` = tip_z − retina_z(tip_x, tip_y), ``dxy`` lateral and ``d3`` 3-D tip–target distance;
``min_clearance`` and ``min_shaft_clearance`` over every step. Scalar float versions of the geometry
functions keep the per-step cost in microseconds (tests check them against :mod:`eyels.geometry`).
Only the simulator scores; nothing here reaches a controller.
"""

from __future__ import annotations

import math

from eyels import geometry as g


def tip_clearance_f(x: float, y: float, z: float, radius: float = g.EYE_RADIUS_MM) -> float:
    """Scalar :func:`eyels.geometry.tip_clearance` (mm); −inf outside the sphere's footprint."""
    h = radius * radius - x * x - y * y
    return z + math.sqrt(h) if h >= 0.0 else -math.inf


def shaft_clearance_f(rcm, tip, radius: float = g.EYE_RADIUS_MM,
                      shaft_radius: float = g.CANNULA_RADIUS_MM) -> float:
    """Scalar :func:`eyels.geometry.shaft_clearance` (mm): cannula surface to the lower hemisphere."""
    m = radius - math.sqrt(tip[0] * tip[0] + tip[1] * tip[1] + tip[2] * tip[2])
    if rcm[2] > 0.0 > tip[2]:
        s = rcm[2] / (rcm[2] - tip[2])
        e = [rcm[i] + s * (tip[i] - rcm[i]) for i in range(3)]
        m = min(m, radius - math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]))
    return m - shaft_radius


def final_metrics(tip, target, radius: float = g.EYE_RADIUS_MM) -> dict:
    """dz, dxy, d3 and clearance of a tip (mm) against a target (mm)."""
    dx, dy, dz = tip[0] - target[0], tip[1] - target[1], tip[2] - target[2]
    return {"dz": dz, "dxy": math.hypot(dx, dy), "d3": math.sqrt(dx * dx + dy * dy + dz * dz),
            "clearance": tip_clearance_f(tip[0], tip[1], tip[2], radius)}


def rim_distance_mm(target_xyz, visible_radius: float = g.VISIBLE_RADIUS_MM) -> float:
    """How far inside the rim of the visible disk a target lies, in x-y (mm): ``visible_radius`` − |(x, y)|."""
    return float(visible_radius) - math.hypot(float(target_xyz[0]), float(target_xyz[1]))
