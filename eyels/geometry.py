"""Pure geometry of the eye: sphere, rays, shadows, pinhole projection, RCM kinematics, triangulation.

Conventions (docs/ARCHITECTURE.md, Frames): millimetres; world origin at the eye centre, +z towards the microscope;
the retina is the sphere |p| = radius; image pixels are (col, row) with integer values at pixel
centres; column grows with +x, row grows with -y. Angles are radians inside this module; the
``deg``/``rad`` helpers are the one place that converts.

Every function takes explicit inputs and broadcasts over leading axes of ``(..., 3)`` points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

EYE_RADIUS_MM = 12.0
VISIBLE_RADIUS_MM = 6.0
CANNULA_RADIUS_MM = 0.32  # 23 G
REFERENCE_SIZE_PX = 1024  # pixel thresholds in configs are given at this frame size


def rad(deg: float | np.ndarray) -> float | np.ndarray:
    """Degrees → radians (the one conversion point)."""
    return np.deg2rad(deg) if isinstance(deg, np.ndarray) else math.radians(deg)


def deg(r: float | np.ndarray) -> float | np.ndarray:
    """Radians → degrees (the one conversion point)."""
    return np.rad2deg(r) if isinstance(r, np.ndarray) else math.degrees(r)


def px_scale(size: int) -> float:
    """Factor that turns a pixel threshold given at 1024 px into one for a ``size``-px frame."""
    return size / REFERENCE_SIZE_PX


# --------------------------------------------------------------------------- sphere and rays


def ray_sphere(origin: np.ndarray, direction: np.ndarray, radius: float = EYE_RADIUS_MM):
    """Parameters (t_near, t_far) where origin + t·direction meets the sphere |p| = radius.

    ``direction`` need not be unit length. Returns NaN for both where the ray misses.
    """
    o = np.asarray(origin, dtype=float)
    d = np.asarray(direction, dtype=float)
    a = np.sum(d * d, axis=-1)
    b = 2.0 * np.sum(o * d, axis=-1)
    c = np.sum(o * o, axis=-1) - radius * radius
    disc = b * b - 4.0 * a * c
    with np.errstate(invalid="ignore"):
        sq = np.sqrt(np.where(disc >= 0, disc, np.nan))
    return (-b - sq) / (2.0 * a), (-b + sq) / (2.0 * a)


def shadow_point(light: np.ndarray, point: np.ndarray, radius: float = EYE_RADIUS_MM) -> np.ndarray:
    """Shadow of ``point`` cast from the point light ``light`` (paper Eq. 1), mm.

    The far intersection of the ray from L through P with the sphere. Both must be inside the eye,
    so the exit lies beyond P (t ≥ 1).
    """
    L = np.asarray(light, dtype=float)
    P = np.asarray(point, dtype=float)
    d = P - L
    _, t = ray_sphere(L, d, radius)
    return L + np.asarray(t)[..., None] * d


def retina_z(x: float | np.ndarray, y: float | np.ndarray, radius: float = EYE_RADIUS_MM):
    """z of the retina (lower hemisphere) below (x, y), mm; NaN outside the sphere."""
    with np.errstate(invalid="ignore"):
        return -np.sqrt(radius * radius - np.asarray(x) ** 2 - np.asarray(y) ** 2)


def in_visible_range(p: np.ndarray, visible_radius: float = VISIBLE_RADIUS_MM) -> np.ndarray:
    """True where a point's (x, y) lies in the visible disk x² + y² ≤ visible_radius²."""
    p = np.asarray(p, dtype=float)
    return p[..., 0] ** 2 + p[..., 1] ** 2 <= visible_radius**2


def inside_eye(p: np.ndarray, radius: float = EYE_RADIUS_MM) -> np.ndarray:
    """True where |p| < radius."""
    return np.linalg.norm(np.asarray(p, dtype=float), axis=-1) < radius


# --------------------------------------------------------------------------- camera


@dataclass(frozen=True)
class Camera:
    """Pinhole camera on the +z axis at height ``z_mm`` looking along -z.

    ``focal_px`` is in pixels; ``size`` is the side of the square frame in pixels.
    """

    z_mm: float
    focal_px: float
    size: int

    @property
    def center(self) -> float:
        """Principal point coordinate (col = row), px."""
        return (self.size - 1) / 2.0

    @property
    def position(self) -> np.ndarray:
        return np.array([0.0, 0.0, self.z_mm])

    @staticmethod
    def fitting(size: int, z_mm: float = 100.0, fill: float = 0.95,
                visible_radius: float = VISIBLE_RADIUS_MM, radius: float = EYE_RADIUS_MM) -> "Camera":
        """Camera whose visible-disk rim spans ``fill`` of the frame width."""
        rim_z = -math.sqrt(radius**2 - visible_radius**2)
        focal = fill * (size / 2.0) * (z_mm - rim_z) / visible_radius
        return Camera(z_mm=z_mm, focal_px=focal, size=size)

    def to_dict(self) -> dict:
        return {"z_mm": float(self.z_mm), "focal_px": float(self.focal_px), "size": int(self.size)}


def project(camera: Camera, p: np.ndarray) -> np.ndarray:
    """World points (..., 3) mm → pixel (..., 2) as (col, row)."""
    p = np.asarray(p, dtype=float)
    depth = camera.z_mm - p[..., 2]
    col = camera.center + camera.focal_px * p[..., 0] / depth
    row = camera.center - camera.focal_px * p[..., 1] / depth
    return np.stack([col, row], axis=-1)


def light_ray_gain(camera: Camera, target: np.ndarray, light: np.ndarray, h_mm: float = 0.5) -> float:
    """The light's gain at ``target`` (px of ``camera``'s frame per mm of height): the image distance from the target
    to a point ``h_mm`` above it on the light ray, over ``h_mm`` — a tip there has its shadow on the target's, so
    this is the tip–shadow gap per mm of height on that ray. 0 for a light on the camera ray through the target (for
    scoring and docs only: the controllers never see the light's position)."""
    t, lt = np.asarray(target, dtype=float), np.asarray(light, dtype=float)
    if not lt[2] > t[2] or not h_mm > 0.0:
        raise ValueError(f"light_ray_gain: needs the light above the target and h_mm > 0 (light z {lt[2]}, "
                         f"target z {t[2]}, h_mm {h_mm})")
    w = (lt - t) / (lt[2] - t[2])
    return float(np.linalg.norm(project(camera, t + h_mm * w) - project(camera, t)) / h_mm)


def back_project(camera: Camera, px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (..., 2) → rays (origin (3,), unit direction (..., 3)) in the world frame."""
    px = np.asarray(px, dtype=float)
    dx = (px[..., 0] - camera.center) / camera.focal_px
    dy = -(px[..., 1] - camera.center) / camera.focal_px
    d = np.stack([dx, dy, -np.ones_like(dx)], axis=-1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return camera.position, d


def pixel_to_retina(camera: Camera, px: np.ndarray, radius: float = EYE_RADIUS_MM) -> np.ndarray:
    """The retina point (far sphere intersection) seen at pixel ``px``; NaN where the ray misses."""
    o, d = back_project(camera, px)
    _, t = ray_sphere(o, d, radius)
    return o + np.asarray(t)[..., None] * d


def fov_radius_px(camera: Camera, visible_radius: float = VISIBLE_RADIUS_MM,
                  radius: float = EYE_RADIUS_MM) -> float:
    """Radius in px of the image of the visible disk's rim (the circular field of view)."""
    rim_z = -math.sqrt(radius**2 - visible_radius**2)
    return camera.focal_px * visible_radius / (camera.z_mm - rim_z)


# --------------------------------------------------------------------------- RCM kinematics


@dataclass(frozen=True)
class Pose:
    """Cannula pose about its trocar: insertion ``r_mm``, azimuth and polar angles in degrees.

    tip = rcm + r·(cos φ cos θ, cos φ sin θ, −sin φ); θ about +z from +x, φ downward from horizontal.
    """

    r_mm: float
    azimuth_deg: float
    polar_deg: float

    def to_dict(self) -> dict:
        return {"r_mm": float(self.r_mm), "azimuth_deg": float(self.azimuth_deg),
                "polar_deg": float(self.polar_deg)}


def shaft_direction(azimuth_deg: float, polar_deg: float) -> np.ndarray:
    """Unit vector from the trocar towards the tip."""
    th, ph = rad(azimuth_deg), rad(polar_deg)
    return np.array([math.cos(ph) * math.cos(th), math.cos(ph) * math.sin(th), -math.sin(ph)])


def tip_position(rcm: np.ndarray, pose: Pose) -> np.ndarray:
    """Cannula tip in the world frame, mm."""
    return np.asarray(rcm, dtype=float) + pose.r_mm * shaft_direction(pose.azimuth_deg, pose.polar_deg)


def pose_from_tip(rcm: np.ndarray, tip: np.ndarray) -> Pose:
    """Inverse kinematics: the pose that puts the tip at ``tip``."""
    v = np.asarray(tip, dtype=float) - np.asarray(rcm, dtype=float)
    r = float(np.linalg.norm(v))
    if r == 0.0:
        raise ValueError("tip coincides with the trocar: the pose is undefined")
    polar = math.asin(max(-1.0, min(1.0, -v[2] / r)))
    az = math.atan2(v[1], v[0])
    return Pose(r, deg(az), deg(polar))


def step_pose(pose: Pose, d_r_mm: float = 0.0, d_polar_deg: float = 0.0, d_azimuth_deg: float = 0.0) -> Pose:
    """Apply one step motion (ΔR along the shaft, ΔV polar, ΔH azimuth); the trocar never moves."""
    return Pose(pose.r_mm + d_r_mm, pose.azimuth_deg + d_azimuth_deg, pose.polar_deg + d_polar_deg)


# --------------------------------------------------------------------------- distances


def segment_points_distance(a: np.ndarray, b: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Distance from points p (..., D) to the segment a–b (any dimension: mm in 3-D, px in the image)."""
    a = np.asarray(a, dtype=float)
    ab = np.asarray(b, dtype=float) - a
    ap = np.asarray(p, dtype=float) - a
    t = np.clip(np.sum(ap * ab, axis=-1) / max(float(ab @ ab), 1e-300), 0.0, 1.0)
    return np.linalg.norm(ap - t[..., None] * ab, axis=-1)


def tip_clearance(tip: np.ndarray, radius: float = EYE_RADIUS_MM) -> float:
    """``clearance`` = tip_z − retina_z(tip_x, tip_y), mm (docs/ARCHITECTURE.md, Metrics)."""
    tip = np.asarray(tip, dtype=float)
    return float(tip[2] - retina_z(tip[0], tip[1], radius))


def shaft_clearance(rcm: np.ndarray, tip: np.ndarray, radius: float = EYE_RADIUS_MM,
                    shaft_radius: float = CANNULA_RADIUS_MM) -> float:
    """Minimum distance from the cannula surface to the retina (the sphere's lower hemisphere), mm.

    |p| is convex along the shaft, so on the part with z ≤ 0 its maximum is at an end of that part:
    the tip or the shaft's crossing of the equator plane. Negative means the shaft pierces the retina.
    """
    rcm = np.asarray(rcm, dtype=float)
    tip = np.asarray(tip, dtype=float)
    ends = [tip]
    if rcm[2] > 0.0 > tip[2]:
        s = rcm[2] / (rcm[2] - tip[2])
        ends.append(rcm + s * (tip - rcm))
    return float(min(radius - np.linalg.norm(e) for e in ends) - shaft_radius)


def unit_2d(v) -> np.ndarray | None:
    """The unit image vector along v (px); None when v is (nearly) zero."""
    v = np.asarray(v, dtype=float)
    n = math.hypot(v[0], v[1])
    return v / n if n > 1e-9 else None


def point_line_distance_2d(p: np.ndarray, a: np.ndarray, direction: np.ndarray) -> float:
    """Distance (px) from image point p to the infinite line through a along ``direction``."""
    d = np.asarray(direction, dtype=float)
    n = math.hypot(d[0], d[1])
    if n == 0.0:
        return float("nan")
    v = np.asarray(p, dtype=float) - np.asarray(a, dtype=float)
    return abs(v[0] * d[1] - v[1] * d[0]) / n


def intersect_lines_2d(a1: np.ndarray, d1: np.ndarray, a2: np.ndarray, d2: np.ndarray,
                       min_sin: float = 1e-6) -> np.ndarray | None:
    """Intersection of two image lines (point + direction); None when they are (nearly) parallel."""
    d1 = np.asarray(d1, dtype=float)
    d2 = np.asarray(d2, dtype=float)
    cross = d1[0] * d2[1] - d1[1] * d2[0]
    if abs(cross) <= min_sin * math.hypot(*d1) * math.hypot(*d2):
        return None
    w = np.asarray(a2, dtype=float) - np.asarray(a1, dtype=float)
    t = (w[0] * d2[1] - w[1] * d2[0]) / cross
    return np.asarray(a1, dtype=float) + t * d1


def fov_rim_distance(p, size: int, radius_frac: float) -> float:
    """Distance (px) from image point ``p`` in to the field-of-view circle (``radius_frac`` of the half frame about
    the frame's centre) of a ``size`` px frame; negative outside it."""
    c = (size - 1) / 2.0
    return radius_frac * size / 2.0 - math.hypot(float(p[0]) - c, float(p[1]) - c)


def ray_exit_distance(p: np.ndarray, u: np.ndarray, center: float, radius: float) -> float:
    """Distance (px) from image point p along unit u to the circle about (center, center); 0 outside it."""
    w = p - center
    b = float(w @ u)
    c = float(w @ w) - radius * radius
    if c >= 0.0:
        return 0.0
    return -b + math.sqrt(b * b - c)


def ray_hits_capsule(origin: np.ndarray, target: np.ndarray, a: np.ndarray, b: np.ndarray,
                     capsule_radius: float) -> np.ndarray:
    """True where the open segment origin→target (targets (..., 3)) passes within ``capsule_radius``
    of the segment a–b before reaching its end. Used for occlusion and shadow tests."""
    return segment_segment_distance(origin, target, a, b) <= capsule_radius


def segment_segment_distance(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    """Minimum distance between segments p0–p1 (p1 may be (..., 3)) and q0–q1, mm.

    Clamped closest-point method (Ericson, Real-Time Collision Detection §5.1.9), vectorised.
    """
    p0 = np.asarray(p0, dtype=float)
    p1 = np.asarray(p1, dtype=float)
    q0 = np.asarray(q0, dtype=float)
    q1 = np.asarray(q1, dtype=float)
    d1 = p1 - p0
    d2 = q1 - q0
    r = p0 - q0
    a = np.sum(d1 * d1, axis=-1)
    e = float(d2 @ d2)
    f = np.sum(d2 * r, axis=-1)
    c = np.sum(d1 * r, axis=-1)
    b = np.sum(d1 * d2, axis=-1)
    e = max(e, 1e-300)
    a_safe = np.where(a > 1e-300, a, 1.0)  # a degenerate first segment is its start point (s = 0)
    denom = a * e - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(denom > 1e-12 * np.maximum(a * e, 1e-300), np.clip((b * f - c * e) / np.where(denom > 0, denom, 1.0), 0.0, 1.0), 0.0)
        t = (b * s + f) / e
        s = np.where(t < 0.0, np.clip(-c / a_safe, 0.0, 1.0), np.where(t > 1.0, np.clip((b - c) / a_safe, 0.0, 1.0), s))
        s = np.where(a > 1e-300, s, 0.0)
    t = np.clip((b * s + f) / e, 0.0, 1.0)
    cp = p0 + s[..., None] * d1
    cq = q0 + t[..., None] * d2
    return np.linalg.norm(cp - cq, axis=-1)


# --------------------------------------------------------------------------- triangulation


@dataclass(frozen=True)
class Triangulation:
    """Result of :func:`triangulate`: the 3-D point (mm), the shadow's retina point, and conditioning.

    ``sin_angle`` is the sine of the angle between the camera ray and the light ray (1 = ideal,
    0 = degenerate); ``gap_mm`` is the distance between the two rays at their closest points (0 for
    exact inputs); ``well_conditioned`` is False where the answer should not be trusted.
    """

    point: np.ndarray
    shadow: np.ndarray
    sin_angle: float
    gap_mm: float
    well_conditioned: bool


def triangulate(camera: Camera, image_point: np.ndarray, image_shadow: np.ndarray, light: np.ndarray,
                radius: float = EYE_RADIUS_MM, min_sin: float = 0.02) -> Triangulation:
    """The paper's theorem: an image point, the image of its shadow and the light fix the 3-D point.

    The shadow pixel back-projects onto the retina at S; the point lies on the light ray L→S and on
    the camera ray through ``image_point``; it is the midpoint of the two rays' closest points.
    """
    L = np.asarray(light, dtype=float)
    S = pixel_to_retina(camera, np.asarray(image_shadow, dtype=float), radius)
    o, dc = back_project(camera, np.asarray(image_point, dtype=float))
    if not np.all(np.isfinite(S)):
        return Triangulation(np.full(3, np.nan), S, 0.0, float("inf"), False)
    dl = S - L
    dl_n = dl / np.linalg.norm(dl)
    cross = np.cross(dc, dl_n)
    sin_angle = float(np.linalg.norm(cross))
    # closest points of o + u·dc and L + v·dl
    w = o - L
    a, b, c = float(dc @ dc), float(dc @ dl), float(dl @ dl)
    d, e = float(dc @ w), float(dl @ w)
    den = a * c - b * b
    if den <= 1e-18:
        return Triangulation(np.full(3, np.nan), S, sin_angle, float("inf"), False)
    u = (b * e - c * d) / den
    v = (a * e - b * d) / den
    pc = o + u * dc
    pl = L + v * dl
    point = 0.5 * (pc + pl)
    gap = float(np.linalg.norm(pc - pl))
    ok = sin_angle >= min_sin and bool(np.linalg.norm(point) < radius + 1e-9) and 0.0 <= v <= 1.0 + 1e-9
    return Triangulation(point, S, sin_angle, gap, ok)
