"""The light probe as a second simulated RCM instrument, and ``light_control=auto`` (paper Fig. 9).

The light probe's tip ``scene.light.position`` pivots about its own trocar ``scene.light.trocar``
with the cannula's RCM kinematics (joints r mm, azimuth deg, polar deg; :func:`eyels.geometry.
pose_from_tip`). Its beam stays aimed at a fixed retina point (where the original axis met the
retina), so it keeps lighting the visible retina.

**Separability** (image measurements only): at an image point p (the cannula tip, or the target the
tip is going to) the cannula's shadow lies on the line from the light tip's image ``lp`` through p,
and the cannula's image runs from p towards the trocar's image. ``light_sine(p, lp, trocar)`` is the
|sine| of the angle between the two lines (and the cosine's sign: > 0 when the shadow falls back
*under* the shaft). Near zero the light, tip and shadow are collinear with the cannula (Fig. 9): the
shadow hides under the cannula, or (light behind the trocar) p_esp is ill-defined.

:func:`reposition` moves the light step by step (``step_deg`` about its trocar, one frame a step;
a trial that does not improve is undone) by hill climbing on min(separability at the tip, at the
target, and the approach room: :func:`approach_room`) until all clear their thresholds, subject to: the light tip ``margin_mm`` inside the eye
and ``cannula_clearance_mm`` from the cannula's shaft, the target's shadow inside the field of view,
the target's shadow, the shadows of the points ``approach_mm`` above the retina at the target and
below the cannula tip (visible too: a controller descending until the shadow shows must see it) and
(where visible) the cannula tip's own, all inside the light cone (``lit_margin_deg`` in), and, with ``probe_clear_px``,
the light probe's image (:func:`probe_image_distance`) that far from the target mark: a probe crossing the target's
neighbourhood cuts the arriving cannula and its shadow in two. The caller then re-takes the hand marks on the new scene
(:func:`eyels.perception.marks.hand_marks`, through ``perception.reset``) and goes on.

:func:`make_room` (``start_room_px`` > 0, asked for by the wrapper on the first frame, before the cannula moves):
the same walks scored on ``start_room_px`` of approach room, when the light tip's image leaves less than that
beyond the target (at the view's rim, the cannula tip acquiring the light ray there meets the light's glow).
With ``start_shadow_sep_px`` > 0 they are also scored, for a floating target, on the image distance between the
target's mark and its shadow's (:func:`shadow_separation`), asked for when it is shorter: at arrival the cannula's
shadow lies there, and within the cannula tip's image radius it hides under the cannula, so the last of the
approach is blind. With ``start_rim_px`` > 0 likewise on the floating target shadow's distance from the view's rim
(:func:`shadow_rim_room`): the cannula shadow's cap must stand there, and by the rim the net misses it.

:func:`degenerate_scene` builds the test cases: the light moved into the vertical plane of the
cannula's approach (trocar → target), ``ahead`` of the target (its shadow falls back under the
shaft) or ``behind`` it over the shaft (the shadow falls along the shaft's line: p_esp ill-defined).
``python -m eyels.light`` runs that set for ``paper`` and ``servo`` with and without light control.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np

from eyels import geometry as g
from eyels.perception.marks import hand_marks
from eyels.perception.observation import marks_retinal
from eyels.scene import LightProbe, Scene, SceneError, sphere_point
from eyels.config_keys import known_fields

LIGHT_MODES = ("off", "auto")


class LightControlConfigError(ValueError):
    """A light-control config value out of range."""


@dataclass(frozen=True)
class LightControlConfig:
    """``light_control`` settings (group ``light_control``: ``off`` | ``auto``)."""

    mode: str = "off"  # off: a degenerate light stops the episode (lost) | auto: move the light probe, go on
    step_deg: float = 2.0  # light-probe pivot step about its trocar (deg per frame)
    max_steps: int = 120  # light-probe frames per repositioning
    max_moves: int = 2  # repositionings per episode
    separable_sin: float = 0.5  # stop once |sin| at the target reaches this (30°) ...
    separable_tip_sin: float = 0.35  # ... and at the cannula tip this (20.5°; it is on its way to the target)
    margin_mm: float = 1.0  # the light tip stays this far inside the eye
    cannula_clearance_mm: float = 1.0  # ... and this far from the cannula's shaft
    fov_margin_px: float = 20.0  # the target shadow this far inside the field-of-view circle (px at 1024)
    fov_radius_frac: float = 0.95  # field-of-view circle radius / half frame
    approach_room_px: float = 100.0  # ... and from the target towards the light tip's image, this much view (px at 1024)
    start_room_px: float = 0.0  # auto: at the first frame, move the light for this much approach room if short (px at 1024; 0: never)
    start_shadow_sep_px: float = 0.0  # auto: ... and, for a floating target, for this much image between it and its shadow (px at 1024; 0: never)
    start_rim_px: float = 0.0  # auto: ... and, for a floating target, for its shadow this far inside the view's rim (px at 1024; 0: never)
    walk_through_steps: int = 0  # a walk goes on through this many forbidden placements in a row (0: it ends at the first)
    probe_clear_px: float = 0.0  # a placement needs the light probe's image (its trocar's mark to its tip's) this far from the target mark (px at 1024; 0: no bound)
    lit_margin_deg: float = 5.0  # the target's and the tip's shadows this far inside the light cone
    approach_mm: float = 1.0  # shadows of the points this far above the target / below the tip: visible and lit
    retract_mm: float = 2.0  # before a repositioning mid-approach, back the cannula out this far (ΔR out)
    retract_step_mm: float = 0.25  # ... in steps of this

    @property
    def start_moves(self) -> bool:
        """Does any first-frame option (``start_room_px``, ``start_shadow_sep_px``, ``start_rim_px``) ask for moves?"""
        return self.start_room_px > 0.0 or self.start_shadow_sep_px > 0.0 or self.start_rim_px > 0.0

    def validate(self) -> "LightControlConfig":
        def chk(cond, name, allowed):
            if not cond:
                raise LightControlConfigError(f"light_control.{name} = {getattr(self, name)!r} is out of range: "
                                              f"{allowed}")

        chk(self.mode in LIGHT_MODES, "mode", f"one of {list(LIGHT_MODES)}")
        chk(0.1 <= self.step_deg <= 20.0, "step_deg", "[0.1, 20] deg")
        chk(isinstance(self.max_steps, int) and 1 <= self.max_steps <= 10_000, "max_steps", "integer [1, 10000]")
        chk(isinstance(self.max_moves, int) and 0 <= self.max_moves <= 100, "max_moves", "integer [0, 100]")
        chk(0.05 <= self.separable_sin <= 1.0, "separable_sin", "[0.05, 1]")
        chk(0.05 <= self.separable_tip_sin <= 1.0, "separable_tip_sin", "[0.05, 1]")
        chk(0.5 <= self.margin_mm <= 6.0, "margin_mm", "[0.5, 6] mm")
        chk(0.0 <= self.cannula_clearance_mm <= 6.0, "cannula_clearance_mm", "[0, 6] mm")
        chk(0.0 <= self.fov_margin_px <= 200.0, "fov_margin_px", "[0, 200] px at 1024")
        chk(0.1 <= self.fov_radius_frac <= 1.5, "fov_radius_frac", "[0.1, 1.5]")
        chk(0.0 <= self.approach_room_px <= 500.0, "approach_room_px", "[0, 500] px at 1024")
        chk(0.0 <= self.start_room_px <= 500.0, "start_room_px", "[0, 500] px at 1024")
        chk(0.0 <= self.start_shadow_sep_px <= 300.0, "start_shadow_sep_px", "[0, 300] px at 1024")
        chk(0.0 <= self.start_rim_px <= 300.0, "start_rim_px", "[0, 300] px at 1024")
        chk(isinstance(self.walk_through_steps, int) and 0 <= self.walk_through_steps <= 100, "walk_through_steps",
            "integer [0, 100]")
        chk(0.0 <= self.probe_clear_px <= 500.0, "probe_clear_px", "[0, 500] px at 1024")
        chk(0.0 <= self.lit_margin_deg <= 45.0, "lit_margin_deg", "[0, 45] deg")
        chk(0.0 <= self.approach_mm <= 10.0, "approach_mm", "[0, 10] mm")
        chk(0.0 <= self.retract_mm <= 5.0, "retract_mm", "[0, 5] mm")
        chk(0.01 <= self.retract_step_mm <= 1.0, "retract_step_mm", "[0.01, 1] mm")
        return self


def light_control_config_from(mapping: Mapping | None) -> LightControlConfig:
    """:class:`LightControlConfig` from a mapping; unknown keys fail by name."""
    d, known = known_fields(LightControlConfig, mapping, "light_control", LightControlConfigError)
    out = {}
    for k, v in d.items():
        default = known[k].default
        if isinstance(default, str):
            out[k] = str(v) if v is not False else "off"  # YAML reads a bare off as false
        elif isinstance(default, int):
            if isinstance(v, bool) or float(v) != int(v):
                raise LightControlConfigError(f"light_control.{k} = {v!r}: expected an integer")
            out[k] = int(v)
        else:
            out[k] = float(v)
    return LightControlConfig(**out).validate()


# --------------------------------------------------------------------------- image-space separability


def light_sine(p, light_tip, trocar) -> tuple[float, float]:
    """(|sin|, cos) of the angle at image point ``p`` between the shadow's direction (p − light tip)
    and the cannula's image direction (trocar − p). cos > 0: the shadow falls back under the shaft.
    (0, 1) when a direction is undefined (points coincide): treated as fully degenerate."""
    ux, uy = p[0] - light_tip[0], p[1] - light_tip[1]
    vx, vy = trocar[0] - p[0], trocar[1] - p[1]
    nu, nv = math.hypot(ux, uy), math.hypot(vx, vy)
    if nu < 1e-9 or nv < 1e-9:
        return 0.0, 1.0
    return abs(ux * vy - uy * vx) / (nu * nv), (ux * vx + uy * vy) / (nu * nv)


def separability(tip_px, target_px, light_tip_px, trocar_px, tip_sin: float = 1.0, target_sin: float = 1.0) -> float:
    """min(|sin| at the tip / ``tip_sin``, |sin| at the target / ``target_sin``): ≥ 1 when both clear
    their thresholds (the default 1, 1: the plain worse of now and where the tip is going)."""
    return min(light_sine(tip_px, light_tip_px, trocar_px)[0] / tip_sin,
               light_sine(target_px, light_tip_px, trocar_px)[0] / target_sin)


# --------------------------------------------------------------------------- the light probe's kinematics


def aim_point(light: LightProbe, radius: float = g.EYE_RADIUS_MM) -> np.ndarray:
    """Where the light's beam axis meets the retina (mm): the point its re-aimed beam keeps lighting."""
    L, ax = np.asarray(light.position, float), np.asarray(light.axis, float)
    t = g.ray_sphere(L, ax, radius)[1]
    return L + float(t) * ax


def light_joints(light: LightProbe) -> g.Pose:
    """The light probe's RCM joints (r, azimuth, polar) about its own trocar."""
    return g.pose_from_tip(np.asarray(light.trocar, float), np.asarray(light.position, float))


def moved_light(light: LightProbe, pose: g.Pose, aim: np.ndarray) -> LightProbe:
    """The light probe at joints ``pose`` about its trocar, its beam re-aimed at ``aim`` (mm)."""
    L = g.tip_position(np.asarray(light.trocar, float), pose)
    axis = np.asarray(aim, float) - L
    axis = axis / np.linalg.norm(axis)
    return LightProbe(tuple(float(v) for v in L), tuple(light.trocar), tuple(float(v) for v in axis),
                      light.half_angle_deg)


@dataclass(frozen=True)
class LightMove:
    """The result of :func:`reposition`: the new scene, light frames spent, separability before/after."""

    scene: Scene
    steps: int
    before: float
    after: float


def _fov_px(cfg: LightControlConfig, size: int) -> float:
    """Radius (px) of the field-of-view circle, less ``fov_margin_px``, in a ``size``-px frame."""
    return cfg.fov_radius_frac * size / 2.0 - cfg.fov_margin_px * g.px_scale(size)


def _feasible(scene: Scene, light: LightProbe, cfg: LightControlConfig) -> tuple[bool, np.ndarray | None]:
    """Is the light placement allowed; and the target shadow's image point if so."""
    R = scene.eye_radius
    L = np.asarray(light.position, float)
    if np.linalg.norm(L) > R - cfg.margin_mm:
        return False, None
    rcm, tip = np.asarray(scene.rcm, float), np.asarray(scene.tip, float)
    if float(g.segment_points_distance(rcm, tip, L[None])[0]) < cfg.cannula_clearance_mm:
        return False, None
    s = replace(scene, light=light)
    marks = hand_marks(s)
    cam = scene.camera
    fov = _fov_px(cfg, cam.size)
    ts = np.asarray(marks.target_shadow, float)
    if math.hypot(ts[0] - cam.center, ts[1] - cam.center) > fov:
        return False, None
    if cfg.probe_clear_px > 0.0 and probe_image_distance(marks.target, marks.light_tip, g.project(cam, np.asarray(
            light.trocar, float))) < cfg.probe_clear_px * g.px_scale(cam.size):
        return False, None
    t = np.asarray(scene.target.xyz, float)
    ts3 = t if scene.target.kind == "retinal" else g.shadow_point(L, t, R)
    cos_lit = math.cos(math.radians(max(light.half_angle_deg - cfg.lit_margin_deg, 1.0)))
    cs3 = g.shadow_point(L, tip, R)
    # the tip's shadow near arrival, and below the tip once it has descended to approach_mm above the
    # retina (a controller that descends until the shadow shows, the paper's enabling shadow, must see it)
    below = np.array([tip[0], tip[1], float(g.retina_z(tip[0], tip[1], R)) + cfg.approach_mm])
    checks = [ts3, cs3]
    for q in (t + np.array([0.0, 0.0, cfg.approach_mm]), below):
        sq = g.shadow_point(L, q, R)
        if q[2] < tip[2] or q is not below:
            if sq[0] ** 2 + sq[1] ** 2 > scene.visible_radius ** 2:
                return False, None
            checks.append(sq)
    for p in checks:  # these shadows must be lit (the cannula tip's only where it is visible)
        if p is cs3 and p[0] ** 2 + p[1] ** 2 > scene.visible_radius ** 2:
            continue
        v = p - L
        if float(v @ np.asarray(light.axis)) < cos_lit * float(np.linalg.norm(v)):
            return False, None
    return True, marks


def probe_image_distance(p, light_tip_px, light_trocar_px) -> float:
    """Image distance (px) from ``p`` to the light probe's image, the segment from its trocar's mark to its tip's
    (a straight shaft images onto the segment between its ends' images)."""
    return float(g.segment_points_distance(light_trocar_px, light_tip_px, p))


def approach_room(target_px, light_tip_px, size: int, cfg: LightControlConfig) -> float:
    """Image room (px) at the target towards the light tip's image: the shorter of the distance to the
    light tip and to the field-of-view circle (less ``fov_margin_px``). The light rays above the target
    image onto that segment; a controller acquiring one must find its tip there, inside the view."""
    t, lp = np.asarray(target_px, float), np.asarray(light_tip_px, float)
    d = float(np.hypot(*(lp - t)))
    if d < 1e-9:
        return 0.0
    return min(d, g.ray_exit_distance(t, (lp - t) / d, (size - 1) / 2.0, _fov_px(cfg, size)))


def shadow_separation(target_px, target_shadow_px, size: int) -> float | None:
    """Image distance (px) between a floating target's mark and its shadow's; None for a retinal target (the marks
    coincide: :func:`eyels.perception.observation.marks_retinal`)."""
    if marks_retinal(target_px, target_shadow_px, size):
        return None
    return float(np.hypot(*(np.asarray(target_shadow_px, float) - np.asarray(target_px, float))))


def shadow_rim_room(target_px, target_shadow_px, size: int, cfg: LightControlConfig) -> float | None:
    """Image distance (px) from a floating target's shadow mark in to the field-of-view circle (``fov_radius_frac``
    of the half frame); None for a retinal target (the light does not move its shadow)."""
    if marks_retinal(target_px, target_shadow_px, size):
        return None
    return g.fov_rim_distance(target_shadow_px, size, cfg.fov_radius_frac)


def _score(tip, target, light_tip, trocar, target_shadow, size: int, cfg: LightControlConfig) -> float:
    """:func:`separability` against the thresholds, the approach room against ``approach_room_px`` and, with
    ``start_shadow_sep_px`` / ``start_rim_px``, a floating target's :func:`shadow_separation` /
    :func:`shadow_rim_room` against those: ≥ 1 when the light placement is good enough to go on."""
    sc = separability(tip, target, light_tip, trocar, cfg.separable_tip_sin, cfg.separable_sin)
    if cfg.approach_room_px > 0.0:
        sc = min(sc, approach_room(target, light_tip, size, cfg) / (cfg.approach_room_px * g.px_scale(size)))
    sep = shadow_separation(target, target_shadow, size) if cfg.start_shadow_sep_px > 0.0 else None
    if sep is not None:
        sc = min(sc, sep / (cfg.start_shadow_sep_px * g.px_scale(size)))
    rim = shadow_rim_room(target, target_shadow, size, cfg) if cfg.start_rim_px > 0.0 else None
    if rim is not None:
        sc = min(sc, rim / (cfg.start_rim_px * g.px_scale(size)))
    return sc


def _signed_sine(p, lp, trocar) -> float:
    """Signed sine of the angle at p between (trocar − p) and (lp − p): which side of the line p–trocar lp is on."""
    vx, vy = trocar[0] - p[0], trocar[1] - p[1]
    wx, wy = lp[0] - p[0], lp[1] - p[1]
    nv, nw = math.hypot(vx, vy), math.hypot(wx, wy)
    return 0.0 if nv < 1e-9 or nw < 1e-9 else (vx * wy - vy * wx) / (nv * nw)


def reposition(scene: Scene, tip_px, cfg: LightControlConfig, trocar_px=None) -> LightMove | None:
    """Move the light probe until the shadows separate at the cannula tip ``tip_px`` and at the target.

    A walk of the light probe about its trocar, watching the light tip's image (the light robot knows
    its joints, not the camera): first in azimuth (the light tip keeps its height), in the direction
    whose first step moves the light tip's image away from the cannula's image line (trocar → target)
    on the side it already leans to, then the other way, then in polar. Each frame is one
    ``step_deg`` step; a walk ends once :func:`separability` clears ``separable_sin`` at the target and
    ``separable_tip_sin`` at the tip (success), at a placement the constraints forbid (after
    ``walk_through_steps`` of them in a row), or once the score has fallen for 3 frames (past its best);
    the probe walks back before the next try (those frames count too). Returns None when no walk
    succeeds within ``max_steps`` frames. The walks score the ``approach_room_px`` too; when none then
    succeeds, they are walked again on separability alone (the frames of both count). The target shadow's
    separation and rim room (``start_shadow_sep_px``, ``start_rim_px``: :func:`make_room`'s) are not scored here.
    """
    cfg = replace(cfg, start_shadow_sep_px=0.0, start_rim_px=0.0)
    move, steps = _walk(scene, tip_px, cfg, trocar_px)
    if move is None and cfg.approach_room_px > 0.0:
        move, _ = _walk(scene, tip_px, replace(cfg, approach_room_px=0.0), trocar_px)
        if move is not None:
            move = replace(move, steps=steps + move.steps)
    return move


def make_room(scene: Scene, tip_px, cfg: LightControlConfig, trocar_px=None) -> LightMove | None:
    """Move the light probe until the approach room at the target reaches ``start_room_px``, a floating
    target's :func:`shadow_separation` ``start_shadow_sep_px`` and its :func:`shadow_rim_room` ``start_rim_px``
    (with the shadows still separable): :func:`reposition`'s walks scored on those, without their fallback on
    separability alone. None when no walk gets there within ``max_steps`` frames (the light then stays)."""
    if not cfg.start_moves:
        return None
    return _walk(scene, tip_px, replace(cfg, approach_room_px=cfg.start_room_px), trocar_px)[0]


def _walk(scene: Scene, tip_px, cfg: LightControlConfig, trocar_px) -> tuple[LightMove | None, int]:
    """:func:`reposition`'s walks under one scoring; the move (or None) and the light frames spent."""
    aim = aim_point(scene.light, scene.eye_radius)
    base = hand_marks(scene)
    trocar = np.asarray(trocar_px if trocar_px is not None else base.trocar, float)
    target = np.asarray(base.target, float)
    tip = np.asarray(tip_px, float)
    lp0 = np.asarray(base.light_tip, float)
    size = scene.camera.size
    before = _score(tip, target, lp0, trocar, base.target_shadow, size, cfg)
    if before >= 1.0 and _feasible(scene, scene.light, cfg)[0]:
        return LightMove(scene, 0, float(before), float(before)), 0
    line = target - trocar
    nrm = np.array([-line[1], line[0]]) / max(float(np.hypot(*line)), 1e-9)  # unit normal of the cannula's line
    lean = _signed_sine(tip, lp0, trocar) + _signed_sine(target, lp0, trocar)
    want = nrm * (1.0 if float((lp0 - trocar) @ nrm) * (1.0 if lean >= 0 else -1.0) >= 0 else -1.0)
    pose0 = light_joints(scene.light)
    steps = 0
    for axis in ("azimuth", "polar"):
        def at(k: int) -> LightProbe:
            d = k * cfg.step_deg
            return moved_light(scene.light, g.step_pose(pose0, d_azimuth_deg=d if axis == "azimuth" else 0.0,
                                                        d_polar_deg=d if axis == "polar" else 0.0), aim)

        ok, marks = _feasible(scene, at(1), cfg)
        first = 1 if not ok or float((np.asarray(marks.light_tip) - lp0) @ want) >= 0 else -1
        for sgn in (first, -first):
            best, falling, k, forbidden = before, 0, 0, 0
            while steps < cfg.max_steps:
                k += 1
                steps += 1
                ok, marks = _feasible(scene, at(sgn * k), cfg)
                if not ok:
                    forbidden += 1
                    if forbidden > cfg.walk_through_steps:
                        break
                    continue
                forbidden = 0
                sc = _score(tip, target, marks.light_tip, trocar, marks.target_shadow, size, cfg)
                if sc >= 1.0:
                    try:
                        new = replace(scene, light=at(sgn * k)).validated()
                    except SceneError:
                        break
                    return LightMove(new, steps, float(before), float(sc)), steps
                falling = falling + 1 if sc < best else 0
                best = max(best, sc)
                if falling >= 3:
                    break
            steps += k  # walk back to the start
            if steps >= cfg.max_steps:
                return None, steps
    return None, steps


# --------------------------------------------------------------------------- degenerate test scenes


def degenerate_scene(scene: Scene, kind: str = "ahead", distance_mm: float = 3.0, z_mm: float = -1.0,
                     height_mm: float = 3.0) -> Scene:
    """``scene`` with its light moved into the vertical plane of the cannula's approach (Fig. 9).

    ``ahead``: ``distance_mm`` beyond the target (seen from the trocar), at height ``z_mm`` (the
    default light's; the shadow falls back under the shaft). ``behind``: ``distance_mm`` short of the
    target towards the trocar, ``height_mm`` above the straight trocar–target line there (the shadow
    falls ahead along the shaft's line). The light's trocar is the sphere point at the light's azimuth,
    elevation 30°; its beam aims at the target's shadow (so it stays lit). Raises SceneError if the
    light or the target's shadow does not fit.
    """
    if kind not in ("ahead", "behind"):
        raise ValueError(f"degenerate_scene: kind = {kind!r}; allowed 'ahead', 'behind'")
    R = scene.eye_radius
    rcm, t = np.asarray(scene.rcm, float), np.asarray(scene.target.xyz, float)
    u = t[:2] - rcm[:2]
    u = u / np.linalg.norm(u)
    if kind == "ahead":
        xy = t[:2] + distance_mm * u
        z = z_mm
    else:
        xy = t[:2] - distance_mm * u
        s = float(np.linalg.norm(xy - rcm[:2]) / np.linalg.norm(t[:2] - rcm[:2]))
        z = rcm[2] + s * (t[2] - rcm[2]) + height_mm  # above the straight trocar → target line
    L = np.array([xy[0], xy[1], z])
    n = float(np.linalg.norm(L))
    if n > R - 1.5:
        L *= (R - 1.5) / n
    ts = t if scene.target.kind == "retinal" else g.shadow_point(L, t, R)
    axis = ts - L
    axis /= np.linalg.norm(axis)
    trocar = sphere_point(math.degrees(math.atan2(L[1], L[0])), 30.0, R)
    light = LightProbe(tuple(float(v) for v in L), tuple(float(v) for v in trocar), tuple(float(v) for v in axis),
                       scene.light.half_angle_deg)
    new = replace(scene, light=light).validated()
    if scene.target.kind == "floating" and np.hypot(*ts[:2]) > scene.visible_radius - 0.3:
        raise SceneError(f"degenerate_scene: the target's shadow {ts.round(2).tolist()} leaves the visible range")
    return new


def degenerate_set(n: int, seed: int = 1926, kinds=("ahead", "behind")) -> list[tuple[int, str, Scene]]:
    """(episode, kind, scene): benchmark scenes 0, 1, ... turned degenerate, alternating ``kinds``;
    scenes whose degenerate version does not fit are skipped (the next episode is taken)."""
    from eyels.scene import SceneConfig, episode_rng, sample_scene

    cfg = SceneConfig()
    out, k = [], 0
    while len(out) < n and k < 50 * n + 100:
        base = sample_scene(episode_rng(seed, k), cfg)
        kind = kinds[len(out) % len(kinds)]
        try:
            out.append((k, kind, degenerate_scene(base, kind)))
        except SceneError:
            pass
        k += 1
    return out


def _main(argv: list[str] | None = None) -> None:
    """``python -m eyels.light [n] [out.json]``: the degenerate set for paper and servo, light control off/auto."""
    import json
    import sys

    from eyels.closed_loop import EpisodeConfig, build_perception, compose_config, run_episode, run_rng
    from eyels.control import make_controller
    from eyels.io import write_json

    argv = sys.argv[1:] if argv is None else argv
    n = int(argv[0]) if argv else 20
    out_path = argv[1] if len(argv) > 1 else None
    scenes = degenerate_set(n)
    rows = []
    for ctrl in ("paper", "servo"):
        for robust, light in (("off", "off"), ("on", "off"), ("on", "auto")):
            cfg = compose_config([f"controller={ctrl}", f"robust={robust}", f"light_control={light}"])
            from eyels.closed_loop import make_payload

            payload, _ = make_payload(cfg)
            controller = make_controller(payload["controller"])
            perception = build_perception(payload["perception"], payload["render"])
            ep = EpisodeConfig.from_cfg(cfg)
            counts: dict = {}
            for k, kind, scene in scenes:
                res = run_episode(scene, controller, perception, ep, run_rng(1926, k), episode=k)
                rows.append({"controller": ctrl, "robust": robust, "light_control": light, "episode": k,
                             "kind": kind, "target": scene.target.kind, "outcome": res.outcome,
                             "reason": res.reason, "steps": res.steps, "dz": res.metrics["dz"],
                             "min_clearance": res.metrics["min_clearance"],
                             "light_moves": res.extra.get("light_moves", "")})
                key = (kind, res.outcome)
                counts[key] = counts.get(key, 0) + 1
            summary = ", ".join(f"{kd}/{o}: {c}" for (kd, o), c in sorted(counts.items()))
            print(f"{ctrl:6s} robust={robust:3s} light_control={light:4s}  {summary}", flush=True)
    if out_path:
        write_json(out_path, rows)


if __name__ == "__main__":
    _main()
