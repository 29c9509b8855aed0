"""RCM kinematics from the robot's own joint readings: tip offset, Jacobian, exact joint steps.

Joints are the robot's readings (r mm, azimuth deg, polar deg) about its trocar (docs/ARCHITECTURE.md, Frames). Every
quantity here is *relative to the trocar* (``v = tip − trocar``, mm), so no 3-D scene truth is needed:
the robot knows its own kinematics, not where the trocar sits in the eye. Assumption 3 of the paper
(the vertical is aligned) makes ``v[2]`` the exact relative height of the tip.
"""

from __future__ import annotations

import math

import numpy as np

Joints = tuple[float, float, float]


def tip_offset(joints: Joints) -> np.ndarray:
    """``v = tip − trocar`` (mm) for joint readings (r mm, azimuth deg, polar deg)."""
    r, az, polar = joints
    th, ph = math.radians(az), math.radians(polar)
    cp = math.cos(ph)
    return np.array([r * cp * math.cos(th), r * cp * math.sin(th), -r * math.sin(ph)])


def rcm_jacobian(joints: Joints) -> np.ndarray:
    """∂v/∂(r, azimuth, polar) as a 3×3 matrix; columns in mm per mm, mm per deg, mm per deg."""
    r, az, polar = joints
    th, ph = math.radians(az), math.radians(polar)
    ct, st, cp, sp = math.cos(th), math.sin(th), math.cos(ph), math.sin(ph)
    k = math.pi / 180.0
    return np.array([[cp * ct, -r * cp * st * k, -r * sp * ct * k],
                     [cp * st, r * cp * ct * k, -r * sp * st * k],
                     [-sp, 0.0, -r * cp * k]])


def joint_step(joints: Joints, dv: np.ndarray) -> tuple[float, float, float]:
    """The exact step (Δr mm, Δpolar deg, Δazimuth deg) that moves the tip by ``dv`` (mm).

    Inverse kinematics of ``v + dv`` (no linearisation error); the azimuth step is wrapped to
    (−180, 180]. Raises ``ValueError`` if the new tip would sit on the trocar.
    """
    v = tip_offset(joints) + np.asarray(dv, dtype=float)
    r = float(np.linalg.norm(v))
    if r < 1e-9:
        raise ValueError("joint_step: the requested tip position coincides with the trocar")
    polar = math.degrees(math.asin(max(-1.0, min(1.0, -v[2] / r))))
    az = math.degrees(math.atan2(v[1], v[0]))
    d_az = (az - joints[1] + 180.0) % 360.0 - 180.0
    return r - joints[0], polar - joints[2], d_az
