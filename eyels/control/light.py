"""Light control, image side: is the light probe placed well for this approach, from image measurements only.

At an image point p (the cannula tip, or the target the tip is going to) the cannula's shadow lies on the line
from the light tip's image ``lp`` through p, and the cannula's image runs from p towards the trocar's image.
``light_sine(p, lp, trocar)`` is the |sine| of the angle between the two lines (and the cosine's sign: > 0 when
the shadow falls back *under* the shaft). Near zero the light, tip and shadow are collinear with the cannula
(paper Fig. 9): the shadow hides under the cannula, or (light behind the trocar) p_esp is ill-defined.
:func:`score` rates a placement from the hand marks and the tip's image: ≥ 1 when it is good enough to go on.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from eyels import geometry as g
from eyels.config_keys import known_fields
from eyels.perception.observation import marks_retinal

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


def fov_px(cfg: LightControlConfig, size: int) -> float:
    """Radius (px) of the field-of-view circle, less ``fov_margin_px``, in a ``size``-px frame."""
    return cfg.fov_radius_frac * size / 2.0 - cfg.fov_margin_px * g.px_scale(size)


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
    return min(d, g.ray_exit_distance(t, (lp - t) / d, (size - 1) / 2.0, fov_px(cfg, size)))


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


def score(tip, target, light_tip, trocar, target_shadow, size: int, cfg: LightControlConfig) -> float:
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


def signed_sine(p, lp, trocar) -> float:
    """Signed sine of the angle at p between (trocar − p) and (lp − p): which side of the line p–trocar lp is on."""
    vx, vy = trocar[0] - p[0], trocar[1] - p[1]
    wx, wy = lp[0] - p[0], lp[1] - p[1]
    nv, nw = math.hypot(vx, vy), math.hypot(wx, wy)
    return 0.0 if nv < 1e-9 or nw < 1e-9 else (vx * wy - vy * wx) / (nv * nw)


