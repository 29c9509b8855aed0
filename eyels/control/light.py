"""Light control: moving the light probe (a second RCM instrument) off a degenerate light, from image measurements
and joint readings only.

At an image point p (the cannula tip, or the target the tip is going to) the cannula's shadow lies on the line from
the light tip's image ``lp`` through p, and the cannula's image runs from p towards the trocar's image.
``light_sine(p, lp, trocar)`` is the |sine| of the angle between the two lines (and the cosine's sign: > 0 when the
shadow falls back *under* the shaft). Near zero the light, tip and shadow are collinear with the cannula (paper
Fig. 9): the shadow hides under the cannula, or (light behind the trocar) p_esp is ill-defined. :func:`score` rates
the light's placement from the hand marks and the tip's image: ≥ 1 when it is good enough to go on.

The walk (:func:`walk_step`) moves the light probe one ``step_deg`` per frame about its own trocar — in azimuth, then
in polar, each way in turn, the first way the one that moves the light tip's image away from the cannula's image
line — and reads each placement off the next frame: the marks the light moved (its tip, a floating target's
shadow), taken again, and the joint readings. A leg ends at a placement that scores ≥ 1 and is allowed (the target
shadow inside the view, the light probe's image clear of the target, the light tip clear of the cannula's shaft by
both instruments' joint readings and their registration), at a forbidden one (after ``walk_through_steps`` of them
in a row), or once the score has fallen for 3 frames; the probe then walks back before the next leg. No 3-D
position of the target, the tip or a shadow is read.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np

from eyels import geometry as g
from eyels.config_keys import check_ranges, known_fields, num
from eyels.contracts import Command, Observation, TaskSpec
from eyels.control import rcm

LIGHT_MODES = ("off", "auto")
CRAMPED = "light with no approach room"  # a first-frame request to move the light, never final


class LightControlConfigError(ValueError):
    """A light-control config value out of range."""


@dataclass(frozen=True)
class LightControlConfig:
    """``controller.robust.light_control`` (group ``light_control``: ``auto`` | ``off``). px at 1024 px."""

    mode: str = "auto"  # auto: move the light probe off a degenerate light | off: a degenerate light stops (lost)
    step_deg: float = num(2.0, 0.1, 20.0, "deg")  # light-probe pivot step about its trocar, per frame
    max_steps: int = num(120, 1, 10_000, integer=True)  # light-probe frames per repositioning
    max_moves: int = num(2, 0, 100, integer=True)  # repositionings per episode
    separable_sin: float = num(0.5, 0.05, 1.0)  # stop once |sin| at the target reaches this (30°) ...
    separable_tip_sin: float = num(0.35, 0.05, 1.0)  # ... and at the cannula tip this (20.5°)
    cannula_clearance_mm: float = num(1.0, 0.0, 6.0, "mm")  # the light tip this far from the cannula's shaft
    fov_margin_px: float = num(20.0, 0.0, 200.0, "px at 1024")  # the target shadow this far inside the view
    fov_radius_frac: float = num(0.95, 0.1, 1.5)  # field-of-view circle radius / half frame
    approach_room_px: float = num(100.0, 0.0, 500.0, "px at 1024")  # view from the target towards the light tip
    start_room_px: float = num(100.0, 0.0, 500.0, "px at 1024")  # first frame: move the light if the room is short
    start_rim_px: float = num(50.0, 0.0, 300.0, "px at 1024")  # ... or a floating target's shadow is this near the rim
    walk_through_steps: int = num(5, 0, 100, integer=True)  # a walk goes on through this many forbidden placements
    probe_clear_px: float = num(60.0, 0.0, 500.0, "px at 1024")  # the light probe's image this far from the target
    retract_mm: float = num(2.0, 0.0, 5.0, "mm")  # mid-approach: back the cannula out this far first ...
    retract_step_mm: float = num(0.25, 0.01, 1.0, "mm")  # ... in steps of this

    def validate(self) -> "LightControlConfig":
        if self.mode not in LIGHT_MODES:
            raise LightControlConfigError(f"light_control.mode = {self.mode!r} is out of range: one of "
                                          f"{list(LIGHT_MODES)}")
        check_ranges(self, "light_control", LightControlConfigError)
        return self


def light_control_config_from(mapping: Mapping | None) -> LightControlConfig:
    """:class:`LightControlConfig` from a mapping; unknown keys fail by name."""
    d, known = known_fields(LightControlConfig, mapping, "light_control", LightControlConfigError)
    if "mode" in d and d["mode"] is False:
        d["mode"] = "off"  # YAML reads a bare off as false
    try:
        return LightControlConfig(**d).validate()
    except TypeError as e:
        raise LightControlConfigError(f"light_control: {e}") from None


# --------------------------------------------------------------------------- image-space separability


def light_sine(p, light_tip, trocar) -> tuple[float, float]:
    """(|sin|, cos) of the angle at image point ``p`` between the shadow's direction (p − light tip) and the
    cannula's image direction (trocar − p). cos > 0: the shadow falls back under the shaft. (0, 1) when a direction
    is undefined (points coincide): treated as fully degenerate."""
    ux, uy = p[0] - light_tip[0], p[1] - light_tip[1]
    vx, vy = trocar[0] - p[0], trocar[1] - p[1]
    nu, nv = math.hypot(ux, uy), math.hypot(vx, vy)
    if nu < 1e-9 or nv < 1e-9:
        return 0.0, 1.0
    return abs(ux * vy - uy * vx) / (nu * nv), (ux * vx + uy * vy) / (nu * nv)


def separability(tip_px, target_px, light_tip_px, trocar_px, tip_sin: float = 1.0, target_sin: float = 1.0) -> float:
    """min(|sin| at the tip / ``tip_sin``, |sin| at the target / ``target_sin``): ≥ 1 when both clear."""
    return min(light_sine(tip_px, light_tip_px, trocar_px)[0] / tip_sin,
               light_sine(target_px, light_tip_px, trocar_px)[0] / target_sin)


def fov_px(cfg: LightControlConfig, size: int) -> float:
    """Radius (px) of the field-of-view circle, less ``fov_margin_px``, in a ``size``-px frame."""
    return cfg.fov_radius_frac * size / 2.0 - cfg.fov_margin_px * g.px_scale(size)


def probe_image_distance(p, light_tip_px, light_trocar_px) -> float:
    """Image distance (px) from ``p`` to the light probe's image, the segment from its trocar's mark to its tip's."""
    return float(g.segment_points_distance(light_trocar_px, light_tip_px, p))


def approach_room(target_px, light_tip_px, size: int, cfg: LightControlConfig) -> float:
    """Image room (px) at the target towards the light tip's image: the shorter of the distance to the light tip and
    to the field-of-view circle (less ``fov_margin_px``), where a controller acquiring a light ray finds its tip."""
    t, lp = np.asarray(target_px, float), np.asarray(light_tip_px, float)
    d = float(np.hypot(*(lp - t)))
    if d < 1e-9:
        return 0.0
    return min(d, g.ray_exit_distance(t, (lp - t) / d, (size - 1) / 2.0, fov_px(cfg, size)))


def shadow_rim_room(target_shadow_px, size: int, cfg: LightControlConfig) -> float:
    """Image distance (px) from a floating target's shadow mark in to the field-of-view circle."""
    return g.fov_rim_distance(target_shadow_px, size, cfg.fov_radius_frac)


def score(obs: Observation, tip, task: TaskSpec, cfg: LightControlConfig, start: bool = False) -> float:
    """The placement's score, ≥ 1 when it is good enough: :func:`separability` against the thresholds, the approach
    room against ``approach_room_px`` (``start``: ``start_room_px``) and, ``start`` with a floating target, its shadow's
    rim room against ``start_rim_px``."""
    size = obs.size
    sc = separability(tip, obs.target, obs.light_tip, obs.trocar, cfg.separable_tip_sin, cfg.separable_sin)
    room = cfg.start_room_px if start else cfg.approach_room_px
    if room > 0.0:
        sc = min(sc, approach_room(obs.target, obs.light_tip, size, cfg) / (room * g.px_scale(size)))
    if start and not task.retinal and cfg.start_rim_px > 0.0:
        sc = min(sc, shadow_rim_room(obs.target_shadow, size, cfg) / (cfg.start_rim_px * g.px_scale(size)))
    return sc


def cramped(obs: Observation, task: TaskSpec, cfg: LightControlConfig) -> str | None:
    """Before the first move: too little view from the target towards the light tip to acquire a light ray in, or a
    floating target's shadow by the view's rim (the cannula shadow's cap must stand there)? Why, or None."""
    size = obs.size
    room, want = approach_room(obs.target, obs.light_tip, size, cfg), cfg.start_room_px * g.px_scale(size)
    if cfg.start_room_px > 0.0 and room < want:
        return f"{CRAMPED}: from the target towards the light tip {room:.0f} px of view (< {want:.0f} px); move the light"
    rim, want = shadow_rim_room(obs.target_shadow, size, cfg), cfg.start_rim_px * g.px_scale(size)
    if cfg.start_rim_px > 0.0 and not task.retinal and rim < want:
        return (f"{CRAMPED}: the target's shadow {rim:.0f} px inside the view's rim (< {want:.0f} px: the cannula "
                "shadow's cap must stand there); move the light")
    return None


def allowed(obs: Observation, task: TaskSpec, cfg: LightControlConfig) -> bool:
    """Is the light's placement allowed: the target shadow inside the view, the light probe's image clear of the
    target, the light tip clear of the cannula's shaft (both joint readings and the robots' registration)?"""
    size = obs.size
    ts = obs.target_shadow
    c = (size - 1) / 2.0
    if math.hypot(ts[0] - c, ts[1] - c) > fov_px(cfg, size):
        return False
    if cfg.probe_clear_px > 0.0 and obs.light_trocar is not None and probe_image_distance(
            obs.target, obs.light_tip, obs.light_trocar) < cfg.probe_clear_px * g.px_scale(size):
        return False
    if task.light_trocar_mm is not None and obs.joints is not None and obs.light_joints is not None:
        light_tip = np.asarray(task.light_trocar_mm) + rcm.tip_offset(tuple(obs.light_joints))
        shaft = float(g.segment_points_distance(np.zeros(3), rcm.tip_offset(tuple(obs.joints)), light_tip[None])[0])
        if shaft < cfg.cannula_clearance_mm:
            return False
    return True


def signed_sine(p, lp, trocar) -> float:
    """Signed sine of the angle at p between (trocar − p) and (lp − p): which side of the line p–trocar lp is on."""
    vx, vy = trocar[0] - p[0], trocar[1] - p[1]
    wx, wy = lp[0] - p[0], lp[1] - p[1]
    nv, nw = math.hypot(vx, vy), math.hypot(wx, wy)
    return 0.0 if nv < 1e-9 or nw < 1e-9 else (vx * wy - vy * wx) / (nv * nw)


# --------------------------------------------------------------------------- the walk


@dataclass(frozen=True)
class Walk:
    """A repositioning in progress. Legs (axis 0: azimuth, 1: polar; sign ±1) are tried in turn, ``k`` steps out on
    the current one; ``back``: light steps (``back_axis``, ``back_sign``) still to take to return to the start;
    ``best`` / ``falling`` / ``forbidden``: the leg's best score, frames it fell and forbidden placements in a row;
    ``steps``: light frames spent; ``fallback``: a degenerate light's second pass, on separability alone."""

    start: bool  # a first-frame move for room (scored on it) or a degenerate light's
    reason: str
    tip: tuple
    want: tuple  # the image direction, away from the cannula's line, the first step should move the light tip in
    lp0: tuple
    legs: tuple = ((0, 1), (0, -1), (1, 1), (1, -1))
    leg: int = 0
    k: int = 0
    best: float = -math.inf
    falling: int = 0
    forbidden: int = 0
    back: int = 0
    back_axis: int = 0
    back_sign: int = 1
    steps: int = 0
    fallback: bool = False
    checked: bool = False  # the first step's direction was checked


def start_walk(obs: Observation, tip, reason: str, start: bool) -> Walk:
    """A walk from the current placement; its first way moves the light tip's image away from the cannula's line on
    the side it already leans to (checked on the first step, which is walked back if it went the other way)."""
    target, trocar, lp = (np.asarray(x, float) for x in (obs.target, obs.trocar, obs.light_tip))
    line = target - trocar
    nrm = np.array([-line[1], line[0]]) / max(float(np.hypot(*line)), 1e-9)
    side = float((lp - trocar) @ nrm)
    if abs(side) < 1e-6:  # on the line: the side the light leans to, seen from the tip and the target
        side = -(signed_sine(tip, lp, trocar) + signed_sine(target, lp, trocar))
    want = nrm * (1.0 if side >= 0 else -1.0)
    return Walk(start, reason, tuple(map(float, tip)), tuple(want), tuple(map(float, lp)))


def _step(axis: int, sign: int, cfg: LightControlConfig) -> Command:
    d = sign * cfg.step_deg
    return Command(phase="light_walk", light=(0.0, d, 0.0) if axis == 0 else (0.0, 0.0, d))


def _end_leg(w: Walk) -> Walk:
    """Walk back this leg's steps and go on with the next leg (the second pass, or none, after the last)."""
    axis, sign = w.legs[w.leg]
    w = replace(w, back=w.back + w.k, back_axis=axis, back_sign=-sign, k=0, best=-math.inf, falling=0, forbidden=0,
                leg=w.leg + 1)
    if w.leg >= len(w.legs) and not w.start and not w.fallback:
        w = replace(w, leg=0, fallback=True)
    return w


def walk_step(w: Walk, obs: Observation, task: TaskSpec, cfg: LightControlConfig) -> tuple[Walk, Command | str]:
    """One frame of a walk: the next light step (a Command), or its end — ``"found"`` (this placement scores ≥ 1 and is
    allowed) or ``"none"`` (no leg found one within ``max_steps`` frames; the probe is back where it started)."""
    if w.back > 0:
        return replace(w, back=w.back - 1, steps=w.steps + 1), _step(w.back_axis, w.back_sign, cfg)
    if w.leg >= len(w.legs):
        return w, "none"
    cfg_s = replace(cfg, approach_room_px=0.0) if w.fallback else cfg
    if w.k == 0 and w.steps == 0 and score(obs, w.tip, task, cfg_s, w.start) >= 1.0 and allowed(obs, task, cfg):
        return w, "found"
    axis, sign = w.legs[w.leg]
    if w.k > 0:
        if not w.checked:
            w = replace(w, checked=True)
            if float((np.asarray(obs.light_tip) - np.asarray(w.lp0)) @ np.asarray(w.want)) < 0:
                legs = ((0, -sign), (0, sign)) + w.legs[2:]  # the first step went the other way: that way second
                return walk_step(replace(w, legs=legs, back=1, back_axis=axis, back_sign=-sign, k=0), obs, task, cfg)
        ok = allowed(obs, task, cfg)
        sc = score(obs, w.tip, task, cfg_s, w.start)
        if ok and sc >= 1.0:
            return w, "found"
        if ok:
            w = replace(w, forbidden=0, falling=w.falling + 1 if sc < w.best else 0, best=max(w.best, sc))
        else:
            w = replace(w, forbidden=w.forbidden + 1)
        if w.forbidden > cfg.walk_through_steps or w.falling >= 3:
            return walk_step(_end_leg(w), obs, task, cfg)
    if w.steps >= cfg.max_steps:
        w = _end_leg(w)
        return walk_step(replace(w, leg=len(w.legs)), obs, task, cfg)
    return replace(w, k=w.k + 1, steps=w.steps + 1), _step(axis, sign, cfg)
