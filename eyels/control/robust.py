"""The robust controller: what every controller shares around its own estimator and law.

``RobustController(core, cfg, shield)`` is what :func:`eyels.control.registry.make_controller` returns. Per frame:

1. **Keypoints**: a stub shadow tip far from the tip right after the shadow lay at it is dropped (the gap follows
   the height, which one frame cannot change that much); the temporal gate (:mod:`eyels.perception.temporal`)
   treats a jump the last commands cannot explain as missing, and filters the keypoints on the joint readings.
2. **Holds** (no motion at all): the cannula missing, or a shadow the core needs now missing
   (``core.needs_shadow``); after ``hold_patience`` frames in a row, ``lost`` with the reason.
3. **Light control** (``light_control.mode=auto``): a degenerate light (paper Fig. 9: the light tip's image on the
   cannula's image line, from the target on the first frame, from the tip while a needed shadow is missing), or too
   little room at the first frame, backs the cannula out (mid-approach) and walks the light probe
   (:mod:`eyels.control.light`) from the frames' marks and the joint readings; the core then starts afresh. With it
   off, or its moves used up, a degenerate light ends the episode (``lost``, ``degenerate light: …``).
4. **The core** plans (its estimate and phase), reports its :class:`~eyels.control.shield.Safety`, and acts within
   the shield's limits; the **shield** (:mod:`eyels.control.shield`) then holds the motion to them.

A core offers ``init_memory(task)``, ``plan(obs, mem, cert)``, ``safety(mem, plan)``, ``act(obs, mem, plan, limits)``,
``needs_shadow(mem, obs)``, ``waits_for_shadow(mem)``, ``never_needs_shadow(task)``, ``commanded(mem, command)`` (the
command the shield let through, when it changed the core's) and the attributes ``uses_esp`` (it steers by p_esp) and
``moves_light`` (its light may be moved: not a calibrated one). The memory forwards unknown attributes to the core's.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from eyels.config_keys import check_ranges, known_fields, num
from eyels.contracts import HOLD, Command, Observation, TaskSpec
from eyels.control import rcm
from eyels.control.base import ControlConfigError, scale_px
from eyels.control.light import (CRAMPED, LightControlConfig, Walk, cramped, light_control_config_from, light_sine,
                                 start_walk, walk_step)
from eyels.control.shield import Certificate, Limits, ShieldConfig, ShieldMemory, apply, certify, limits
from eyels.geometry import fov_rim_distance
from eyels.perception.temporal import FilterState, TemporalConfig, filter_observation, record_command, \
    temporal_config_from

DEGENERATE = "degenerate light"
UNLIMITED = Limits(max_step=math.inf)  # what a core acts within with the shield off


@dataclass(frozen=True)
class DegenerateConfig:
    """The degenerate-light detector (Fig. 9): sines of image angles, frames, px at 1024."""

    min_sin: float = num(0.25, 0.0, 0.99)  # |sin| between the light line and the cannula's image line below this
    at_target: bool = True  # check the configuration at the target on the first frame (hand marks only)
    esp_min_deg: float = num(2.0, 0.0, 45.0, "deg")  # p_esp users: the shadow line this near l_lp→t: ill-defined
    patience: int = num(3, 1, 1000, integer=True)  # frames in a row before a runtime check fires
    beside_px: float = num(80.0, 0.0, 500.0, "px at 1024")  # waiting for the shadow: its pixels this near the tip with
    #                                                         no tip, the lines within beside_max_sin: it hides there
    beside_max_sin: float = num(0.5, 0.0, 1.0)


@dataclass(frozen=True)
class RobustConfig:
    """``controller.robust``: the gate (``temporal`` None: off), the holds, the detector, light control."""

    enabled: bool = True  # false: the core alone, as published — no gate, holds, light control or shield (the paper's
    #                       reproduction)
    temporal: TemporalConfig | None = field(default_factory=TemporalConfig)
    degenerate: DegenerateConfig = field(default_factory=DegenerateConfig)
    light_control: LightControlConfig = field(default_factory=LightControlConfig)
    hold_patience: int = num(24, 1, 10_000, integer=True)  # frames a needed keypoint may stay missing
    fov_radius_frac: float = num(0.95, 0.1, 1.5)  # the field-of-view circle, radius / half frame
    rim_margin_px: float = num(16.0, 0.0, 500.0, "px at 1024")  # a shadow last seen this near the rim may have left
    near_px: float = num(40.0, 0.0, 500.0, "px at 1024")  # a shadow (or its pixels) this near the tip: at it
    far_stub_px: float = num(80.0, 0.0, 1000.0, "px at 1024")  # a stub this far from the tip just after: none (0: off)

    def validate(self) -> "RobustConfig":
        check_ranges(self, "controller.robust", ControlConfigError)
        check_ranges(self.degenerate, "controller.robust.degenerate", ControlConfigError)
        if self.temporal is not None:
            self.temporal.validate()
        self.light_control.validate()
        return self


def robust_config_from(mapping: Mapping | None) -> RobustConfig:
    """:class:`RobustConfig` from the ``controller.robust`` mapping; unknown keys fail by name."""
    d, _ = known_fields(RobustConfig, mapping, "controller.robust", ControlConfigError)
    tmp = dict(d.pop("temporal", None) or {})
    if tmp.get("smooth") is None:  # unresolved (no perception known): the exact case, no filter
        tmp["smooth"] = False
    t_on = tmp.pop("enabled", True)
    if not isinstance(t_on, bool):
        raise ControlConfigError(f"controller.robust.temporal.enabled = {t_on!r}: allowed true, false")
    deg, _ = known_fields(DegenerateConfig, d.pop("degenerate", None), "controller.robust.degenerate",
                          ControlConfigError)
    try:
        return RobustConfig(temporal=temporal_config_from(tmp) if t_on else None, degenerate=DegenerateConfig(**deg),
                            light_control=light_control_config_from(d.pop("light_control", None)), **d).validate()
    except TypeError as e:
        raise ControlConfigError(f"controller.robust: {e}") from None


def resolve_smooth(controller_cfg: dict, exact: bool) -> dict:
    """``controller.robust.temporal.smooth`` unset (None) resolved: the keypoint filter on unless the perception gives
    exact keypoints (a filter could only add lag there). A new dict."""
    d = dict(controller_cfg)
    rb = dict(d.get("robust") or {})
    tmp = dict(rb.get("temporal") or {})
    if tmp.get("smooth") is None:
        tmp["smooth"] = not exact
        d["robust"] = {**rb, "temporal": tmp}
    return d


# --------------------------------------------------------------------------- the degenerate-light detector


def _angle_deg(a, b) -> float:
    na, nb = math.hypot(*a), math.hypot(*b)
    if na < 1e-12 or nb < 1e-12:
        return 0.0
    return math.degrees(math.acos(min(1.0, abs(a[0] * b[0] + a[1] * b[1]) / (na * nb))))


def target_degenerate(obs: Observation, cfg: DegenerateConfig, esp: bool) -> str | None:
    """From the hand marks: will the light be degenerate with the tip at the target?"""
    s, c = light_sine(obs.target, obs.light_tip, obs.trocar)
    if s < cfg.min_sin and (c > 0.0 or esp):
        where = "falls back under the cannula" if c > 0.0 else "falls along the cannula's line (p_esp ill-defined)"
        return (f"{DEGENERATE}: at the target the light tip is {math.degrees(math.asin(s)):.1f}° off the cannula's "
                f"image line (< {math.degrees(math.asin(cfg.min_sin)):.1f}°): the cannula shadow {where}")
    return None


def degenerate_reason(obs: Observation, cfg: DegenerateConfig, need: bool, esp: bool,
                      waiting: bool = False) -> str | None:
    """One frame's runtime check (cannula visible; ``need``: the core needs the missing shadow now; ``waiting``: it
    moves blindly until one shows): None, or why the light is degenerate now."""
    tip = obs.tip
    if not obs.shadow_visible:
        if not (need or waiting):
            return None
        s, c = light_sine(tip, obs.light_tip, obs.trocar)
        if s < cfg.min_sin and c > 0.0:
            d = s * math.hypot(tip[0] - obs.light_tip[0], tip[1] - obs.light_tip[1])
            return (f"{DEGENERATE}: the cannula shadow is missing and the light tip lies {d:.1f} px from the cannula's "
                    f"image line ({math.degrees(math.asin(s)):.1f}° seen from the tip): the shadow hides under the "
                    "cannula")
        gap = obs.shadow_gap_px
        if (waiting and cfg.beside_px > 0.0 and gap is not None and gap <= scale_px(cfg.beside_px, obs.size)
                and s < cfg.beside_max_sin and c > 0.0):
            return (f"{DEGENERATE}: the cannula shadow shows beside the cannula {gap:.1f} px from the tip without its "
                    f"tip ({math.degrees(math.asin(s)):.1f}° between the light line and the cannula's): it hides "
                    "under the cannula")
        return None
    if esp and cfg.esp_min_deg > 0.0:
        lp, t = obs.light_tip, obs.target
        a = _angle_deg(obs.shadow_dir, (t[0] - lp[0], t[1] - lp[1]))
        if a < cfg.esp_min_deg:
            return f"{DEGENERATE}: p_esp ill-defined, the shadow line is {a:.2f}° from l_lp→t (< {cfg.esp_min_deg}°)"
    return None


# --------------------------------------------------------------------------- the controller


@dataclass(frozen=True)
class RobustMemory:
    """The shared state around the core's memory ``inner``."""

    inner: Any
    task: TaskSpec | None = None
    shield: ShieldMemory = ShieldMemory()
    filt: FilterState = FilterState()
    frames: int = 0
    hold_frames: int = 0
    shadow_seen: bool = False
    degenerate_frames: int = 0
    rejections: int = 0
    last_tip: tuple[float, float] | None = None
    last_shadow: tuple[float, float] | None = None  # last visible (accepted) shadow tip, px
    shadow_step: float = 0.0  # its last frame-to-frame image motion (px)
    shadow_frame: int = -1
    shadow_near: bool = False  # the last frame's shadow (or its pixels) lay at the tip
    retract_left: int = 0  # light control: ΔR-out frames before the walk
    walk: Walk | None = None
    pending: str | None = None  # the reason a light move was asked for
    mid_approach: bool = False  # ... after the cannula had moved (it backs out first; the tip may be low)
    light_moves: int = 0
    light_steps: int = 0
    room_tried: bool = False  # the first frame's walk for room was tried
    marks: tuple | None = None  # the light tip's and target shadow's marks the core started from (px)

    def __getattr__(self, name):
        # the closed loop reads esp, h_flips, safety_steps, ... from the memory: the core's
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)


class RobustController:
    """A core controller with the keypoint gate, holds, light control and the safety shield."""

    def __init__(self, core, cfg: RobustConfig | None = None, shield: ShieldConfig | None = None):
        self.core = core
        self.cfg = (cfg or RobustConfig()).validate()
        self.shield = (shield or ShieldConfig()).validate()
        self.name = core.name

    def init_memory(self, task: TaskSpec) -> RobustMemory:
        return RobustMemory(inner=self.core.init_memory(task), task=task)

    def decide(self, obs: Observation, mem: RobustMemory) -> tuple[Command, RobustMemory]:
        cfg, core = self.cfg, self.core
        if not cfg.enabled:
            inner, plan = core.plan(obs, mem.inner, Certificate())
            cmd, inner = core.act(obs, inner, plan, UNLIMITED)
            return cmd, replace(mem, inner=inner, frames=mem.frames + 1)
        obs, mem = self._far_stub(obs, mem)
        events: dict = {}
        if cfg.temporal is not None:
            obs, filt, events = filter_observation(cfg.temporal, mem.filt, obs, mem.task.retinal)
            mem = replace(mem, filt=filt, rejections=mem.rejections + len(events))
        mem = replace(mem, frames=mem.frames + 1)
        if mem.retract_left > 0 or mem.walk is not None or mem.pending is not None:  # a light move under way
            return self._light(obs, mem)
        marks = (*map(float, obs.light_tip), *map(float, obs.target_shadow))
        if mem.marks is not None and max(abs(a - b) for a, b in zip(marks, mem.marks)) > 0.01:
            # the marks were taken again, not after a move of ours (the light probe moved): what the core learned
            # of the light's geometry is void — it starts afresh
            fresh = self.init_memory(mem.task)
            return self._emit(replace(fresh, light_moves=mem.light_moves, light_steps=mem.light_steps,
                                      rejections=mem.rejections, room_tried=True, marks=marks, frames=mem.frames,
                                      shield=replace(mem.shield, k_local=None)), HOLD)
        mem = replace(mem, marks=marks)
        if not obs.cannula_visible:
            return self._hold(mem, "cannula rejected by the temporal gate" if "tip" in events
                              else "cannula not visible")
        mem = self._track(obs, mem)
        if mem.frames == 1 and cfg.light_control.mode == "auto" and core.moves_light and not mem.room_tried \
                and not mem.light_moves:
            why = cramped(obs, mem.task, cfg.light_control)
            if why:
                return self._begin_light(obs, replace(mem, room_tried=True), why, moved=False)
        need = core.needs_shadow(mem.inner, obs) and not obs.shadow_visible and not self._may_have_left(obs, mem)
        dcfg = cfg.degenerate
        if mem.frames == 1 and dcfg.at_target and not core.never_needs_shadow(mem.task):
            why = target_degenerate(obs, dcfg, core.uses_esp)
            if why:
                return self._degenerate(obs, mem, why, moved=False)
        waiting = not obs.shadow_visible and core.waits_for_shadow(mem.inner)
        why = degenerate_reason(obs, dcfg, need or waiting, core.uses_esp, waiting=waiting)
        mem = replace(mem, degenerate_frames=mem.degenerate_frames + 1 if why else 0)
        if why and mem.degenerate_frames >= dcfg.patience:
            return self._degenerate(obs, mem, why, moved=True)
        if need:
            return self._hold(mem, "cannula shadow rejected by the temporal gate" if "shadow" in events
                              else "cannula shadow missing")
        cert, shield_mem = certify(self.shield, mem.shield, obs)
        inner, plan = core.plan(obs, mem.inner, cert)
        z = float(rcm.tip_offset(tuple(obs.joints))[2]) if obs.joints is not None else None
        lim = limits(self.shield, cert, core.safety(inner, plan), z)
        cmd, inner = core.act(obs, inner, plan, lim)
        mem = replace(mem, inner=inner, shield=shield_mem, hold_frames=0)
        if cmd.abort and DEGENERATE in cmd.abort:  # the core's own verdict (servo): same handling
            return self._degenerate(obs, mem, cmd.abort, moved=True)
        shielded = apply(self.shield, cmd, obs.joints, lim)
        if shielded is not cmd:  # the core learns what was commanded (else a cut step reads as a robot not following)
            mem = replace(mem, inner=core.commanded(mem.inner, shielded))
        return self._emit(mem, shielded)

    # ------------------------------------------------------------------ keypoints
    def _far_stub(self, obs: Observation, mem: RobustMemory) -> tuple[Observation, RobustMemory]:
        """A stub shadow tip more than ``far_stub_px`` from the tip, on a frame after the shadow (or its pixels) lay
        within ``near_px`` of it, is no shadow: the net saw a far piece of dark."""
        cfg = self.cfg
        near = scale_px(cfg.near_px, obs.size)
        gap = None
        if obs.cannula_visible and obs.shadow_visible:
            gap = float(np.hypot(*(np.asarray(obs.shadow_tip, float) - np.asarray(obs.tip, float))))
            if cfg.far_stub_px > 0.0 and obs.shadow_stub and mem.shadow_near and gap > scale_px(cfg.far_stub_px,
                                                                                                 obs.size):
                obs = replace(obs, shadow_tip=None, shadow_dir=None, shadow_quality=None)
                gap = None
        if gap is None:
            gap = obs.shadow_gap_px
        return obs, replace(mem, shadow_near=gap is not None and gap <= near)

    def _track(self, obs: Observation, mem: RobustMemory) -> RobustMemory:
        mem = replace(mem, last_tip=(float(obs.tip[0]), float(obs.tip[1])),
                      shadow_seen=mem.shadow_seen or obs.shadow_visible)
        if obs.shadow_visible:
            sh = (float(obs.shadow_tip[0]), float(obs.shadow_tip[1]))
            step = mem.shadow_step
            if mem.last_shadow is not None and mem.shadow_frame == mem.frames - 1:
                step = math.hypot(sh[0] - mem.last_shadow[0], sh[1] - mem.last_shadow[1])
            mem = replace(mem, last_shadow=sh, shadow_step=step, shadow_frame=mem.frames)
        return mem

    def _may_have_left(self, obs: Observation, mem: RobustMemory) -> bool:
        """Was the missing shadow last seen close enough to the field-of-view rim to have left the field (within twice
        its last frame-to-frame motion plus the rim margin)? Then it is the core's business, not a dropout."""
        return mem.last_shadow is not None and self._near_rim(mem.last_shadow, mem.shadow_step, obs.size)

    def _near_rim(self, p, step: float, size: int) -> bool:
        return fov_rim_distance(p, size, self.cfg.fov_radius_frac) <= 2.0 * step + scale_px(self.cfg.rim_margin_px,
                                                                                             size)

    # ------------------------------------------------------------------ verdicts
    def _emit(self, mem: RobustMemory, cmd: Command) -> tuple[Command, RobustMemory]:
        if self.cfg.temporal is not None:
            mem = replace(mem, filt=record_command(self.cfg.temporal, mem.filt, cmd.d_r_mm, cmd.d_polar_deg,
                                                   cmd.d_azimuth_deg))
        return cmd, mem

    def _hold(self, mem: RobustMemory, why: str) -> tuple[Command, RobustMemory]:
        n = mem.hold_frames + 1
        mem = replace(mem, hold_frames=n)
        if n >= self.cfg.hold_patience:
            return self._emit(mem, Command(abort=f"{why} for {n} frames (held, no motion)", phase="lost"))
        return self._emit(mem, HOLD)

    def _degenerate(self, obs: Observation, mem: RobustMemory, why: str, moved: bool):
        lc = self.cfg.light_control
        if lc.mode == "auto" and self.core.moves_light and mem.light_moves < lc.max_moves:
            return self._begin_light(obs, replace(mem, degenerate_frames=0), why, moved)
        return self._emit(replace(mem, degenerate_frames=0), Command(abort=why, phase="lost"))

    # ------------------------------------------------------------------ light control
    def _begin_light(self, obs: Observation, mem: RobustMemory, why: str, moved: bool):
        """Back the cannula out first (mid-approach), then walk the light."""
        lc = self.cfg.light_control
        n = max(1, round(lc.retract_mm / lc.retract_step_mm)) if moved and lc.retract_mm > 0 else 0
        mem = replace(mem, pending=why, retract_left=n, mid_approach=moved)
        if n:
            return self._retract(obs, mem)
        return self._light(obs, replace(mem, walk=None), fresh=True)

    def _retract(self, obs: Observation, mem: RobustMemory):
        tip = obs.tip if obs.cannula_visible else None
        step = 0.0 if tip is None or mem.last_tip is None else math.hypot(tip[0] - mem.last_tip[0],
                                                                           tip[1] - mem.last_tip[1])
        if tip is None or self._near_rim(tip, step, obs.size):  # (the restarted core must still see the tip)
            return self._light(obs, replace(mem, retract_left=0), fresh=True)
        mem = replace(mem, retract_left=mem.retract_left - 1, last_tip=(float(tip[0]), float(tip[1])))
        return self._emit(mem, Command(d_r_mm=-self.cfg.light_control.retract_step_mm, phase="light_retract"))

    def _light(self, obs: Observation, mem: RobustMemory, fresh: bool = False):
        """The retraction, then one frame of the light probe's walk; at its end the core starts afresh (a placement
        found) or the request's verdict stands (none: a degenerate light is lost, a request for room goes on)."""
        if mem.retract_left > 0:
            return self._retract(obs, mem)
        tip = obs.tip if obs.cannula_visible else (mem.last_tip if mem.last_tip is not None else obs.target)
        walk = mem.walk if mem.walk is not None and not fresh else start_walk(obs, tip, mem.pending,
                                                                                mem.pending.startswith(CRAMPED))
        walk, out = walk_step(walk, obs, mem.task, self.cfg.light_control)
        if isinstance(out, Command):
            return self._emit(replace(mem, walk=walk), out)
        steps = mem.light_steps + walk.steps
        if out == "found":
            fresh_mem = self.init_memory(mem.task)
            if mem.mid_approach and not obs.shadow_visible and self.core.waits_for_shadow(fresh_mem.inner) \
                    and not walk.start:
                # mid-approach (the tip may be low) and a core that descends until the shadow shows: without a shadow
                # in view that descent is blind — stop instead
                return self._emit(replace(mem, walk=None, light_steps=steps), Command(abort=mem.pending, phase="lost"))
            return self._emit(replace(fresh_mem, light_moves=mem.light_moves + 1, light_steps=steps,
                                      rejections=mem.rejections, room_tried=True), HOLD)
        if walk.start:  # no walk makes room: the light is back where it was and the episode goes on
            return self._emit(replace(mem, walk=None, pending=None, light_steps=steps, marks=None), HOLD)
        return self._emit(replace(mem, walk=None, light_steps=steps), Command(abort=mem.pending, phase="lost"))


__all__ = ["CRAMPED", "DEGENERATE", "DegenerateConfig", "RobustConfig", "RobustController", "RobustMemory",
           "degenerate_reason", "resolve_smooth", "robust_config_from", "target_degenerate"]
