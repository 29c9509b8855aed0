"""Oracle perception (privileged): the Observation built from the scene's exact projections (the paper's simulator).

It lives on the simulator's side of the boundary and reads the 3-D truth from the environment explicitly
(:meth:`eyels.sim.env.EyeEnv.truth`): for oracle ablations only. Every other perception reads frames.

- cannula: tip = project(tip); tip_dir = image direction of the shaft towards the tip; visible while
  the tip's image lies inside the circular field of view.
- cannula shadow: shadow tip = project(shadow_point(L, tip)); shadow_dir = image direction of the
  shadow curve at its tip (from the shadow of the point ``shadow_dir_back_mm`` back along the shaft).
  Visible only if the shadow tip lies on the visible retina (x² + y² ≤ visible_radius²), inside the
  light cone and — with ``occlusion`` — its camera ray does not pass behind the cannula capsule.
- hand marks (target, target shadow, light tip, trocar): passed in, as the environment took them.

Only pixels go into the Observation; the 3-D truth stays in the scene. Hot path in plain floats (≈ 10 µs per frame).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from eyels import geometry as g
from eyels.config_keys import check_ranges, known_fields, num
from eyels.contracts import HandMarks, Observation, ShadowQuality, TaskSpec
from eyels.sim.marks import hand_marks


class OraclePerceptionError(ValueError):
    """An oracle-perception option out of range."""


def _sub(a, b):
    return a[0] - b[0], a[1] - b[1], a[2] - b[2]


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def shadow_point_f(L, P, radius: float) -> tuple[float, float, float]:
    """Scalar :func:`eyels.geometry.shadow_point`: far exit of the ray L→P from the sphere (mm)."""
    d = _sub(P, L)
    a = _dot(d, d)
    b = 2.0 * _dot(L, d)
    c = _dot(L, L) - radius * radius
    t = (-b + math.sqrt(max(b * b - 4.0 * a * c, 0.0))) / (2.0 * a)
    return L[0] + t * d[0], L[1] + t * d[1], L[2] + t * d[2]


def segment_segment_distance_f(p0, p1, q0, q1) -> float:
    """Scalar :func:`eyels.geometry.segment_segment_distance` (Ericson §5.1.9), mm."""
    d1, d2, r = _sub(p1, p0), _sub(q1, q0), _sub(p0, q0)
    a, e, f = _dot(d1, d1), _dot(d2, d2), _dot(d2, r)
    c, b = _dot(d1, r), _dot(d1, d2)
    denom = a * e - b * b
    s = min(max((b * f - c * e) / denom, 0.0), 1.0) if denom > 1e-12 else 0.0
    t = (b * s + f) / e
    if t < 0.0:
        t, s = 0.0, min(max(-c / a, 0.0), 1.0)
    elif t > 1.0:
        t, s = 1.0, min(max((b - c) / a, 0.0), 1.0)
    dx = p0[0] + s * d1[0] - q0[0] - t * d2[0]
    dy = p0[1] + s * d1[1] - q0[1] - t * d2[1]
    dz = p0[2] + s * d1[2] - q0[2] - t * d2[2]
    return math.sqrt(dx * dx + dy * dy + dz * dz)


@dataclass(frozen=True)
class OracleConfig:
    """``perception=oracle``: mm."""

    occlusion: bool = True  # hide the shadow tip when the cannula capsule is in front of it
    shadow_dir_back_mm: float = num(0.5, 1e-3, 5.0, "mm")  # the shadow's direction from the point this far back
    tip_dir_back_mm: float = num(1.0, 1e-3, 5.0, "mm")  # the cannula's direction from the point this far back
    cannula_radius_mm: float = num(g.CANNULA_RADIUS_MM, 0.0, 1.0, "mm")  # the capsule of the occlusion test


class OraclePerception:
    """Exact image-space measurements of the environment's scene (privileged; see the module doc).

    :meth:`bind` gives it the environment whose truth it reads; ``observe`` ignores the frame.
    """

    privileged = True

    def __init__(self, **settings):
        d, _ = known_fields(OracleConfig, settings, "perception", OraclePerceptionError)
        try:
            cfg = OracleConfig(**d)
        except TypeError as e:
            raise OraclePerceptionError(f"perception: {e}") from None
        check_ranges(cfg, "perception", OraclePerceptionError)
        self.cfg = cfg
        self.occlusion = bool(cfg.occlusion)
        self.shadow_dir_back_mm = float(cfg.shadow_dir_back_mm)
        self.tip_dir_back_mm = float(cfg.tip_dir_back_mm)
        self.cannula_radius_mm = float(cfg.cannula_radius_mm)
        self._env = None
        self._scene_key = None
        self._shift = (0.0, 0.0)  # the eye's image motion (px; the env's eye_shift_px)

    def bind(self, env) -> None:
        """Read the truth of ``env`` (an :class:`~eyels.sim.env.EyeEnv`) from now on."""
        self._env = env

    # ------------------------------------------------------------------ episode set-up
    def reset(self, task: TaskSpec | None = None, marks: HandMarks | None = None, rng=None) -> None:
        """Cache the episode's constants (camera, light, trocar) from the environment's scene."""
        if self._env is None:
            raise OraclePerceptionError("OraclePerception: bind(env) first (it reads the environment's truth)")
        self._constants(self._env.truth())

    def _constants(self, scene) -> None:
        cam = scene.camera
        self._cam = (float(cam.z_mm), float(cam.focal_px), float(cam.center), int(cam.size))
        self._fov2 = g.fov_radius_px(cam, scene.visible_radius, scene.eye_radius) ** 2
        self._L = tuple(float(v) for v in scene.light.position)
        ax = scene.light.axis
        n = math.sqrt(_dot(ax, ax))
        self._axis = tuple(float(v) / n for v in ax)
        self._cos_cone = math.cos(math.radians(scene.light.half_angle_deg))
        self._R = float(scene.eye_radius)
        self._vis2 = float(scene.visible_radius) ** 2
        self._rcm = tuple(float(v) for v in scene.rcm)
        self._scene_key = (scene.camera, scene.light, scene.rcm, scene.target)

    # ------------------------------------------------------------------ per frame
    def _project(self, p) -> tuple[float, float]:
        zc, f, c, _ = self._cam
        depth = zc - p[2]
        return c + f * p[0] / depth + self._shift[0], c - f * p[1] / depth + self._shift[1]

    def observe(self, frame, joints, marks: HandMarks) -> Observation:
        """The Observation at the environment's current cannula pose (``frame`` is not read)."""
        scene = self._env.truth()
        self._shift = getattr(self._env, "eye_shift_px", (0.0, 0.0))
        k = self._scene_key
        if k is None or not (scene.camera is k[0] and scene.light is k[1] and scene.rcm is k[2]
                             and scene.target is k[3]):
            self._constants(scene)
        pose = scene.pose
        th, ph = math.radians(pose.azimuth_deg), math.radians(pose.polar_deg)
        cp = math.cos(ph)
        u = (cp * math.cos(th), cp * math.sin(th), -math.sin(ph))
        rcm, r = self._rcm, pose.r_mm
        tip = (rcm[0] + r * u[0], rcm[1] + r * u[1], rcm[2] + r * u[2])
        return self.observe_tip(tip, u, marks, joints)

    def observe_tip(self, tip, u, marks: HandMarks, joints=None) -> Observation:
        """The Observation for a cannula tip (mm) with unit shaft direction ``u`` (trocar → tip)."""
        size = self._cam[3]
        c = self._cam[2]
        tp = self._project(tip)
        t_vis = (tp[0] - c) ** 2 + (tp[1] - c) ** 2 <= self._fov2
        tip_px = tip_dir = None
        if t_vis:
            b = self.tip_dir_back_mm
            bp = self._project((tip[0] - b * u[0], tip[1] - b * u[1], tip[2] - b * u[2]))
            dx, dy = tp[0] - bp[0], tp[1] - bp[1]
            n = math.hypot(dx, dy)
            if n > 1e-9:
                tip_px, tip_dir = np.array(tp), np.array((dx / n, dy / n))
        L = self._L
        S = shadow_point_f(L, tip, self._R)
        reason = self._shadow_hidden(S, tip)
        s_px = s_dir = None
        if reason is None:
            b = self.shadow_dir_back_mm
            Sb = shadow_point_f(L, (tip[0] - b * u[0], tip[1] - b * u[1], tip[2] - b * u[2]), self._R)
            sp, sbp = self._project(S), self._project(Sb)
            dx, dy = sp[0] - sbp[0], sp[1] - sbp[1]
            n = math.hypot(dx, dy)
            if n > 1e-9:
                s_px, s_dir = np.array(sp), np.array((dx / n, dy / n))
            else:
                reason = "degenerate"  # shaft points at the light: its shadow is a point
        return Observation(size=size, tip=tip_px, tip_dir=tip_dir, shadow_tip=s_px, shadow_dir=s_dir,
                           target=marks.target, target_shadow=marks.target_shadow, light_tip=marks.light_tip,
                           trocar=marks.trocar, joints=joints, info={"shadow_hidden": reason} if reason else {},
                           shadow_quality=ShadowQuality.FULL if s_px is not None else None,
                           light_trocar=marks.light_trocar)

    def _shadow_hidden(self, S, tip) -> str | None:
        """Why the shadow tip at S (mm) is not visible, or None when it is."""
        if S[0] * S[0] + S[1] * S[1] > self._vis2:
            return "outside visible range"
        v = _sub(S, self._L)
        if _dot(v, self._axis) < self._cos_cone * math.sqrt(_dot(v, v)):
            return "outside light cone"
        if self.occlusion and self.cannula_radius_mm > 0.0:
            cam = (0.0, 0.0, self._cam[0])
            if segment_segment_distance_f(cam, S, self._rcm, tip) <= self.cannula_radius_mm:
                return "occluded by cannula"
        return None


class _Fixed:
    """A stand-in environment holding one scene (for :func:`observe_scene`)."""

    def __init__(self, scene):
        self.scene = scene

    def truth(self):
        return self.scene


def observe_scene(scene, marks: HandMarks | None = None, joints=None, **oracle_kw) -> Observation:
    """The oracle's Observation of ``scene`` at its pose, with ``marks`` (default: the exact hand marks) — for tests,
    studies and figures (privileged, as the oracle is)."""
    per = OraclePerception(**oracle_kw)
    per.bind(_Fixed(scene))
    per.reset()
    return per.observe(None, joints, marks if marks is not None else hand_marks(scene))
