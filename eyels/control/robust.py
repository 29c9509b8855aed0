"""A controller wrapper for learned perception: temporal gating, holds, the degenerate-light safety.

``RobustController(inner, cfg)`` wraps any registered controller (built by
:func:`eyels.control.make_controller` when ``controller.robust.enabled`` is true). Per frame:

1. **Gate** the tip and shadow-tip keypoints (:mod:`eyels.perception.temporal`): a jump larger than
   the last commands can explain is treated as missing this frame; so is, for controllers without their own
   retina guard (paper), a stub shadow tip far from the tip right after the shadow lay at the tip
   (``shadow_guard_stub_px``: the gap follows the height, which one frame cannot change that much). The filter
   is told whether the hand marks make the target retinal (the inner controller's ``retinal_px``), for
   ``temporal.retinal_jacobian``.
2. **Hold** (no motion at all) while the cannula is missing, or while the cannula shadow is missing
   and the inner controller *needs* it now (:func:`needs_shadow`); after ``hold_patience`` frames in a
   row: abort, outcome ``lost``, with the reason. The inner controller does not see a held frame.
3. **Degenerate light** (paper Fig. 9; :func:`degenerate_reason`): the light tip's image on the
   cannula's image line, seen from the target (first frame, from the hand marks) or from the tip
   (while a needed shadow is missing, or one the inner controller waits for: :func:`waits_for_shadow`), or — for controllers using p_esp — the shadow
   line within ``esp_min_deg`` of l_lp→t, or — while the inner controller waits for its shadow — shadow
   pixels within ``beside_px`` of the tip with no shadow tip and the light line within ``beside_max_sin`` of
   the cannula's (the shadow shows beside the cannula, its tip hidden under it): abort with
   ``degenerate light: ...``. With
   ``light_control.mode = auto`` the cannula first backs out ``retract_mm`` (mid-approach only), then
   the closed loop calls :meth:`RobustController.recover`, which moves the light probe
   (:func:`eyels.light.reposition`), re-takes the hand marks and restarts the inner controller.
   With ``light_control.start_room_px`` > 0 the first frame also asks for a light move (``light with no
   approach room: ...``, never final) when the image room from the target towards the light tip is shorter:
   :meth:`RobustController.recover` walks the light for ``start_room_px`` of it (:func:`eyels.light.make_room`),
   or, when no walk gets there, keeps it, and the episode goes on. ``light_control.start_shadow_sep_px`` > 0 does
   the same for a floating target whose image lies closer than that to its shadow's: at arrival the cannula's
   shadow lies there, under the cannula tip's image, and the last of the approach would be blind;
   ``light_control.start_rim_px`` > 0 for a floating target whose shadow lies closer than that to the view's rim.
4. Otherwise the inner controller decides on the filtered Observation.

``needs_shadow``: an inner controller may answer itself with a method ``needs_shadow(memory) -> bool``;
for ``paper`` and ``servo`` (which have none yet) the answer is read from their memory here (see
:func:`needs_shadow`); any other controller needs it once a shadow has been seen. An inner controller's
``never_needs_shadow(obs) -> bool`` (``metric`` with a kinematic tip) spares it the first frame's degenerate-light
check at the target (:func:`never_needs_shadow`). The wrapper's memory
forwards unknown attributes to the inner memory (``esp``, ``h_flips``, ... for the closed loop's logs).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

from eyels.control.base import ControlConfigError, scale_px
from eyels.control.servo import hidden_below_px
from eyels.contracts import HOLD, Command
from eyels.geometry import fov_rim_distance
from eyels.control.light import (LightControlConfig, approach_room, light_control_config_from, light_sine,
                                 shadow_rim_room, shadow_separation)
from eyels.contracts import Observation
from eyels.perception.noisy import NOISE_KEYS
from eyels.perception.observation import marks_retinal, without_stub_shadow
from eyels.perception.temporal import (FilterState, TemporalConfig, filter_observation, record_command,
                                       temporal_config_from)

DEGENERATE = "degenerate light"
CRAMPED = "light with no approach room"  # light_control.start_room_px: a request to move the light, never final


@dataclass(frozen=True)
class DegenerateConfig:
    """The degenerate-light detector (Fig. 9): sines of image angles, frames."""

    enabled: bool = True
    min_sin: float = 0.25  # |sin| of the angle between the light line and the cannula's image line below this: degenerate
    at_target: bool = True  # check the configuration at the target on the first frame (hand marks only)
    esp_min_deg: float = 2.0  # p_esp users: shadow line within this of l_lp→t is ill-defined
    patience: int = 3  # frames in a row before the runtime checks fire
    beside_px: float = 0.0  # waiting for the shadow: its pixels this close to the tip, no tip, sine below beside_max_sin:
    #                         it hides under the cannula (px at 1024; 0: off)
    beside_max_sin: float = 0.5

    def validate(self) -> "DegenerateConfig":
        if not 0.0 <= self.min_sin < 1.0:
            raise ControlConfigError(f"controller.robust.degenerate.min_sin = {self.min_sin!r}: allowed [0, 1)")
        if not 0.0 <= self.esp_min_deg < 45.0:
            raise ControlConfigError(f"controller.robust.degenerate.esp_min_deg = {self.esp_min_deg!r}: "
                                     "allowed [0, 45) deg")
        if not 0.0 <= self.beside_px <= 500.0:
            raise ControlConfigError(f"controller.robust.degenerate.beside_px = {self.beside_px!r}: allowed [0, 500] px (0: off)")
        if not 0.0 <= self.beside_max_sin <= 1.0:
            raise ControlConfigError(f"controller.robust.degenerate.beside_max_sin = {self.beside_max_sin!r}: allowed [0, 1]")
        if not (isinstance(self.patience, int) and 1 <= self.patience <= 1000):
            raise ControlConfigError(f"controller.robust.degenerate.patience = {self.patience!r}: allowed [1, 1000]")
        return self


@dataclass(frozen=True)
class RobustConfig:
    """``controller.robust``: ``temporal`` None disables the gate; holds and the detector stay."""

    temporal: TemporalConfig | None = field(default_factory=TemporalConfig)
    degenerate: DegenerateConfig = field(default_factory=DegenerateConfig)
    light: LightControlConfig = field(default_factory=LightControlConfig)
    hold_patience: int = 8  # frames a needed keypoint may stay missing (held) before outcome lost
    fov_radius_frac: float = 0.95  # the image's field-of-view circle, radius / half frame
    rim_margin_px: float = 16.0  # a shadow last seen this close to the rim (+ 2× its last motion) may have left (px at 1024)
    shadow_guard_px: float = 40.0  # shadow pixels this close to the tip, its tip unmeasured: no descent (px at 1024; 0: off)
    shadow_guard_mm: float = 0.1  # ... back out this far instead (ΔR out, mm)
    shadow_guard_latch: bool = False  # ... and keep refusing descents until a shadow tip is measured again
    shadow_guard_stub_px: float = 0.0  # a stub shadow tip this far from the tip after the shadow was near it: none (px at 1024; 0: off)

    def validate(self) -> "RobustConfig":
        if not (isinstance(self.hold_patience, int) and 1 <= self.hold_patience <= 10_000):
            raise ControlConfigError(f"controller.robust.hold_patience = {self.hold_patience!r}: allowed [1, 10000]")
        if not 0.1 <= self.fov_radius_frac <= 1.5:
            raise ControlConfigError(f"controller.robust.fov_radius_frac = {self.fov_radius_frac!r}: allowed [0.1, 1.5]")
        if not 0.0 <= self.rim_margin_px <= 500.0:
            raise ControlConfigError(f"controller.robust.rim_margin_px = {self.rim_margin_px!r}: allowed [0, 500] px")
        if not 0.0 <= self.shadow_guard_px <= 500.0:
            raise ControlConfigError(f"controller.robust.shadow_guard_px = {self.shadow_guard_px!r}: allowed [0, 500] px")
        if not 0.0 < self.shadow_guard_mm <= 2.0:
            raise ControlConfigError(f"controller.robust.shadow_guard_mm = {self.shadow_guard_mm!r}: allowed (0, 2] mm")
        if not 0.0 <= self.shadow_guard_stub_px <= 1000.0:
            raise ControlConfigError(f"controller.robust.shadow_guard_stub_px = {self.shadow_guard_stub_px!r}: "
                                     "allowed [0, 1000] px (0: off)")
        if self.temporal is not None:
            self.temporal.validate()
        self.degenerate.validate()
        self.light.validate()
        return self


_ROBUST_KEYS = ("enabled", "hold_patience", "fov_radius_frac", "rim_margin_px", "shadow_guard_px", "shadow_guard_mm",
                "shadow_guard_latch", "shadow_guard_stub_px", "temporal", "degenerate", "light_control")


def robust_config_from(mapping: Mapping | None) -> tuple[bool | str, RobustConfig]:
    """(enabled, config) from the ``controller.robust`` mapping; unknown keys fail by name.

    ``enabled``: true | false | "auto" (resolved by :func:`resolve_auto`); ``temporal.enabled: false``
    switches the gate off alone.
    """
    d = dict(mapping or {})
    unknown = sorted(set(d) - set(_ROBUST_KEYS))
    if unknown:
        raise ControlConfigError(f"unknown controller.robust key(s) {unknown}; allowed: {sorted(_ROBUST_KEYS)}")
    enabled = d.get("enabled", "auto")
    if enabled not in (True, False, "auto"):
        raise ControlConfigError(f"controller.robust.enabled = {enabled!r}: allowed true, false, auto")
    tmp = dict(d.get("temporal") or {})
    if tmp.get("smooth") == "auto":  # unresolved (no perception known): the exact case, no filter
        tmp["smooth"] = False
    t_on = tmp.pop("enabled", True)
    if not isinstance(t_on, bool):
        raise ControlConfigError(f"controller.robust.temporal.enabled = {t_on!r}: allowed true, false")
    deg = dict(d.get("degenerate") or {})
    known = {f.name for f in fields(DegenerateConfig)}
    bad = sorted(set(deg) - known)
    if bad:
        raise ControlConfigError(f"unknown controller.robust.degenerate key(s) {bad}; allowed: {sorted(known)}")
    try:
        dcfg = DegenerateConfig(**{k: (v if k in ("enabled", "at_target") else
                                       int(v) if k == "patience" else float(v)) for k, v in deg.items()})
    except (TypeError, ValueError) as e:
        raise ControlConfigError(f"controller.robust.degenerate: {e}") from None
    cfg = RobustConfig(temporal=temporal_config_from(tmp) if t_on else None, degenerate=dcfg,
                       light=light_control_config_from(d.get("light_control")),
                       hold_patience=int(d.get("hold_patience", 8)),
                       fov_radius_frac=float(d.get("fov_radius_frac", 0.95)),
                       rim_margin_px=float(d.get("rim_margin_px", 16.0)),
                       shadow_guard_px=float(d.get("shadow_guard_px", 40.0)),
                       shadow_guard_mm=float(d.get("shadow_guard_mm", 0.1)),
                       shadow_guard_latch=bool(d.get("shadow_guard_latch", False)),
                       shadow_guard_stub_px=float(d.get("shadow_guard_stub_px", 0.0)))
    cfg.validate()
    if cfg.light.mode == "auto" and enabled is False:
        raise ControlConfigError("light_control=auto needs the robust wrapper: controller.robust.enabled must be "
                                 "true or auto, not false")
    return enabled, cfg


def resolve_auto(controller_cfg: dict, perception_cfg: Mapping | None) -> dict:
    """Resolve the ``auto`` switches of ``controller.robust`` from the perception config; a new dict.

    ``enabled: auto`` → true unless the perception is the oracle (so oracle results do not change),
    and true whenever ``light_control.mode`` is auto. ``temporal.smooth: auto`` → true unless the
    perception is the noise-free oracle (exact keypoints: a filter could only add lag).
    """
    d = dict(controller_cfg)
    rb = d.get("robust")
    if not isinstance(rb, Mapping):
        return d
    rb = dict(rb)
    p = dict(perception_cfg or {})
    oracle = str(p.get("_target_", "")).endswith("OraclePerception")
    exact = oracle and not any(float(p.get(k) or 0.0) != 0.0 for k in NOISE_KEYS)
    if rb.get("enabled", "auto") == "auto":
        rb["enabled"] = str((rb.get("light_control") or {}).get("mode", "off")) == "auto" or not oracle
    tmp = rb.get("temporal")
    if isinstance(tmp, Mapping) and tmp.get("smooth", True) == "auto":
        rb["temporal"] = {**tmp, "smooth": not exact}
    d["robust"] = rb
    return d


# --------------------------------------------------------------------------- what the inner controller needs


def needs_shadow(inner, memory, obs: Observation, seen: bool) -> bool:
    """Does the inner controller need the cannula shadow in this frame (a missing one is then held)?

    The inner controller's own ``needs_shadow(memory)`` when it has one. Otherwise, read from its memory:

    - ``paper``: once a shadow was seen — unless it was last seen within σ_merge of the cannula's image
      (it vanished under the cannula: the paper's own safety retreat handles that);
    - ``servo``: never with its ``dead_reckoning`` certificate on (it waits out dropouts and certifies
      each descent without the shadow itself); otherwise while servoing on it (phases probe_shadow /
      slide / widen / guard) — not in its endgame or near the end of the light ray (the shadow hides
      under the tip there by design), and not when it was last seen closer than servo's own hiding
      distance (servo then backs up the ray);
    - any other: once a shadow was seen (``memory.shadow_seen`` if it has one).
    """
    own = getattr(inner, "needs_shadow", None)
    if callable(own):
        return bool(own(memory))
    name = getattr(inner, "name", "")
    if name == "paper":
        if not getattr(memory, "shadow_seen", seen):
            return False
        gap = getattr(memory, "last_shadow_gap_px", None)
        return gap is None or gap > scale_px(inner.cfg.sigma_merge, obs.size)
    if name == "servo":
        if getattr(inner.cfg, "dead_reckoning", False):
            return False  # servo certifies every descent without the shadow itself (dead-reckoned certificate)
        if not memory.shadow_seen or memory.phase in ("endgame", "arrive", "probe", "enable_shadow") or memory.near_end:
            return False
        if memory.last_gap is not None and obs.cannula_visible:
            tip = np.asarray(obs.tip, float)
            u = tip - np.asarray(obs.light_tip, float)
            n = float(np.hypot(*u))
            if n > 1e-9:
                hid = hidden_below_px(tip, u / n, np.asarray(obs.trocar, float),
                                      scale_px(inner.cfg.occlusion_px, obs.size))
                if memory.last_gap < 3.0 * hid:
                    return False
        return True
    return bool(getattr(memory, "shadow_seen", seen))


def never_needs_shadow(inner, obs: Observation) -> bool:
    """Will the inner controller do this episode without the cannula shadow (its own
    ``never_needs_shadow(obs)``, from the first frame's hand marks; else no)? Then a light that hides the
    shadow at the target is no reason to stop."""
    own = getattr(inner, "never_needs_shadow", None)
    return bool(own(obs)) if callable(own) else False


def waits_for_shadow(inner, memory) -> bool:
    """Is the inner controller moving blindly until a shadow shows (the paper's enabling shadow)? Then a
    shadow that *cannot* show (it hides under the cannula) must stop it. Its own ``waits_for_shadow``
    method, else: paper before its first shadow; servo never (it certifies each descent itself)."""
    own = getattr(inner, "waits_for_shadow", None)
    if callable(own):
        return bool(own(memory))
    if getattr(inner, "name", "") == "paper":
        return not memory.shadow_seen
    return False


def uses_esp(inner) -> bool:
    """Does the inner controller steer by p_esp (l_cs ∩ l_lp→t)? Its own ``uses_esp`` attribute, else paper."""
    return bool(getattr(inner, "uses_esp", getattr(inner, "name", "") == "paper"))


# --------------------------------------------------------------------------- the degenerate-light detector


def _angle_deg(a, b) -> float:
    """Unsigned angle (deg, 0..90) between two image lines with directions a and b."""
    na, nb = math.hypot(*a), math.hypot(*b)
    if na < 1e-12 or nb < 1e-12:
        return 0.0
    c = abs(a[0] * b[0] + a[1] * b[1]) / (na * nb)
    return math.degrees(math.acos(min(1.0, c)))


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
    """One frame's runtime check (cannula visible; ``need``: the inner controller needs the missing
    shadow now; ``waiting``: it moves blindly until one shows): None, or why the light is degenerate now.

    ``beside_px`` (while waiting): shadow pixels (``info["shadow_gap_px"]``) that close to the tip with no
    shadow tip, the light line within ``beside_max_sin`` of the cannula's: the shadow is there but its tip
    hides under the cannula, however far the tip descends (paper × learned, benchmark 321: sine 0.26, pixels
    20–34 px from the tip at 512 down to contact)."""
    tip = obs.tip
    if not obs.shadow_visible:
        if not (need or waiting):  # (a shadow not seen yet: the at-target check judged the light; the tip is on its way)
            return None
        s, c = light_sine(tip, obs.light_tip, obs.trocar)
        if s < cfg.min_sin and c > 0.0:
            d = s * math.hypot(tip[0] - obs.light_tip[0], tip[1] - obs.light_tip[1])
            return (f"{DEGENERATE}: the cannula shadow is missing and the light tip lies {d:.1f} px from the cannula's "
                    f"image line ({math.degrees(math.asin(s)):.1f}° seen from the tip): the shadow hides under the "
                    "cannula")
        gap = obs.info.get("shadow_gap_px")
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


# --------------------------------------------------------------------------- the wrapper


@dataclass(frozen=True)
class RobustMemory:
    """The wrapper's state around the inner controller's memory ``inner``."""

    inner: Any
    filt: FilterState = FilterState()
    frames: int = 0
    hold_frames: int = 0
    shadow_seen: bool = False
    degenerate_frames: int = 0
    rejections: int = 0
    last_tip: tuple[float, float] | None = None
    last_shadow: tuple[float, float] | None = None  # last visible (accepted) shadow tip, px
    shadow_step: float = 0.0  # its last frame-to-frame image motion (px), while visible in consecutive frames
    shadow_frame: int = -1  # the frame it was last visible in
    retract_left: int = 0  # light control: ΔR-out frames still to go before the degenerate abort
    pending_abort: str | None = None
    light_moves: int = 0
    light_steps: int = 0
    guard_latched: bool = False  # shadow_guard_latch: the guard fired and no shadow tip was measured since
    shadow_near: bool = False  # the last frame's shadow (its tip or, unmeasured, its pixels) lay within the guard's reach
    room_tried: bool = False  # light_control.start_room_px: the light's walk for approach room was tried

    def __getattr__(self, name):
        # the closed loop reads esp, h_flips, safety_steps, ... from the memory: the inner controller's
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)


class RobustController:
    """``inner`` wrapped with the temporal gate, holds and the degenerate-light safety."""

    def __init__(self, inner, cfg: RobustConfig | None = None):
        self.inner = inner
        self.cfg = (cfg or RobustConfig()).validate()
        self.name = getattr(inner, "name", "?")

    @classmethod
    def from_config(cls, inner, mapping: Mapping | None) -> "RobustController":
        return cls(inner, robust_config_from(mapping)[1])

    def init_memory(self, obs: Observation) -> RobustMemory:
        return RobustMemory(inner=self.inner.init_memory(obs))

    def needs_shadow(self, memory: RobustMemory, obs: Observation) -> bool:
        return needs_shadow(self.inner, memory.inner, obs, memory.shadow_seen)

    # ------------------------------------------------------------------ per frame
    def decide(self, obs: Observation, mem: RobustMemory) -> tuple[Command, RobustMemory]:
        cfg = self.cfg
        events: dict = {}
        keeps_stub = getattr(self.inner, "keeps_stub_shadow", None)
        if getattr(self.inner, "own_retina_guard", False) and not (keeps_stub is not None and keeps_stub(obs)):
            obs = without_stub_shadow(obs)  # servo, metric: not visible, as they see it themselves
        obs, mem = self._far_stub(obs, mem)
        if cfg.temporal is not None:
            retinal = cfg.temporal.retinal_jacobian != "same" and marks_retinal(
                obs.target, obs.target_shadow, obs.size, getattr(getattr(self.inner, "cfg", None), "retinal_px", 1.0))
            obs, filt, events = filter_observation(cfg.temporal, mem.filt, obs, retinal)
            mem = replace(mem, filt=filt, rejections=mem.rejections + len(events))
        mem = replace(mem, frames=mem.frames + 1)
        if mem.retract_left > 0 and self._retract_ok(obs, mem):  # light control: back out, then recover()
            mem = replace(mem, retract_left=mem.retract_left - 1, last_tip=(float(obs.tip[0]), float(obs.tip[1])))
            return self._emit(mem, Command(d_r_mm=-cfg.light.retract_step_mm, phase="light_retract"))
        if mem.pending_abort:
            return self._emit(replace(mem, pending_abort=None), Command(abort=mem.pending_abort, phase="lost"))
        if not obs.cannula_visible:
            why = "cannula rejected by the temporal gate" if "tip" in events else "cannula not visible"
            return self._hold(mem, why)
        mem = replace(mem, last_tip=(float(obs.tip[0]), float(obs.tip[1])),
                      shadow_seen=mem.shadow_seen or obs.shadow_visible)
        if obs.shadow_visible:
            sh = (float(obs.shadow_tip[0]), float(obs.shadow_tip[1]))
            step = mem.shadow_step
            if mem.last_shadow is not None and mem.shadow_frame == mem.frames - 1:
                step = math.hypot(sh[0] - mem.last_shadow[0], sh[1] - mem.last_shadow[1])
            mem = replace(mem, last_shadow=sh, shadow_step=step, shadow_frame=mem.frames)
        if mem.frames == 1:
            why = self._cramped(obs, mem)
            if why:  # (recover() moves the light, or keeps it if no walk makes room, and the episode goes on)
                return self._emit(mem, Command(abort=why, phase="light_move"))
        need = (needs_shadow(self.inner, mem.inner, obs, mem.shadow_seen) and not obs.shadow_visible
                and not self._may_have_left(obs, mem))
        dcfg = cfg.degenerate
        if dcfg.enabled:
            esp = uses_esp(self.inner)
            if mem.frames == 1 and dcfg.at_target and not never_needs_shadow(self.inner, obs):
                why = target_degenerate(obs, dcfg, esp)
                if why:
                    return self._degenerate(mem, why, moved=False)
            waiting = not obs.shadow_visible and waits_for_shadow(self.inner, mem.inner)
            why = degenerate_reason(obs, dcfg, need or waiting, esp, waiting=waiting)
            n = mem.degenerate_frames + 1 if why else 0
            mem = replace(mem, degenerate_frames=n)
            if why and n >= dcfg.patience:
                return self._degenerate(mem, why, moved=True)
        if need:
            why = "cannula shadow rejected by the temporal gate" if "shadow" in events else "cannula shadow missing"
            return self._hold(mem, why)
        cmd, inner = self.inner.decide(obs, mem.inner)
        mem = replace(mem, inner=inner, hold_frames=0)
        if cmd.abort and DEGENERATE in cmd.abort:  # the inner controller's own verdict (servo): same handling
            return self._degenerate(mem, cmd.abort, moved=True)
        if obs.shadow_visible:
            mem = replace(mem, guard_latched=False)
        guarded = self._shadow_guard(obs, cmd, mem.guard_latched)
        if guarded is not cmd and self.cfg.shadow_guard_latch:
            mem = replace(mem, guard_latched=True)
        return self._emit(mem, guarded)

    def _moves_light(self) -> bool:
        """May light control move the light probe for this inner controller (not one calibrated to it)?"""
        return (self.cfg.light.mode == "auto"
                and not getattr(self.inner, "uses_light_position", getattr(self.inner, "name", "") == "metric"))

    def _cramped(self, obs: Observation, mem: RobustMemory) -> str | None:
        """``light_control.start_room_px`` / ``start_shadow_sep_px`` / ``start_rim_px``: before the first move, is the
        image room from the target towards the light tip (:func:`eyels.light.approach_room`) too short to acquire a
        light ray in, a floating target's image too close to its shadow's (:func:`eyels.light.shadow_separation`:
        the cannula's shadow hides under the cannula at arrival), or its shadow too close to the view's rim
        (:func:`eyels.light.shadow_rim_room`)? Why, or None."""
        lc = self.cfg.light
        if not lc.start_moves or mem.room_tried or mem.light_moves or not self._moves_light():
            return None
        if lc.start_room_px > 0.0:
            room = approach_room(obs.target, obs.light_tip, obs.size, lc)
            want = scale_px(lc.start_room_px, obs.size)
            if room < want:
                return (f"{CRAMPED}: from the target towards the light tip {room:.0f} px of view (< {want:.0f} px); "
                        "move the light")
        sep = shadow_separation(obs.target, obs.target_shadow, obs.size) if lc.start_shadow_sep_px > 0.0 else None
        want = scale_px(lc.start_shadow_sep_px, obs.size)
        if sep is not None and sep < want:
            return (f"{CRAMPED}: the target's shadow {sep:.0f} px from the target (< {want:.0f} px: the cannula's "
                    "shadow hides under it at arrival); move the light")
        rim = shadow_rim_room(obs.target, obs.target_shadow, obs.size, lc) if lc.start_rim_px > 0.0 else None
        want = scale_px(lc.start_rim_px, obs.size)
        if rim is not None and rim < want:
            return (f"{CRAMPED}: the target's shadow {rim:.0f} px inside the view's rim (< {want:.0f} px: the cannula "
                    "shadow's cap must stand there); move the light")
        return None

    def _far_stub(self, obs: Observation, mem: RobustMemory) -> tuple[Observation, RobustMemory]:
        """A stub shadow tip (``info["shadow_stub"]``: placed without its cap) more than ``shadow_guard_stub_px``
        from the cannula tip, on a frame after the shadow lay within ``shadow_guard_px`` of it (or while the guard
        is latched), is no shadow: the tip–shadow gap grows with the height, which one frame cannot change that
        much, so the net saw a far piece of dark (paper × learned, benchmark 269 and 290: a 12 px gap, then a
        stub 57–63 px away, shadow_align drove V+ into the retina). Latches the guard (with
        ``shadow_guard_latch``). Also records whether this frame's shadow is near the tip, for the next frame."""
        cfg = self.cfg
        if cfg.shadow_guard_stub_px <= 0.0 or cfg.shadow_guard_px <= 0.0 or getattr(self.inner, "own_retina_guard",
                                                                                    False):
            return obs, mem
        reach = scale_px(cfg.shadow_guard_px, obs.size)
        gap = None
        if obs.cannula_visible and obs.shadow_visible:
            gap = float(np.hypot(*(np.asarray(obs.shadow_tip, float) - np.asarray(obs.tip, float))))
            if (obs.info.get("shadow_stub") and (mem.shadow_near or mem.guard_latched)
                    and gap > scale_px(cfg.shadow_guard_stub_px, obs.size)):
                info = {**obs.info, "far_stub_px": gap}
                obs = replace(obs, shadow_tip=None, shadow_dir=None, info=info)
                mem = replace(mem, guard_latched=mem.guard_latched or cfg.shadow_guard_latch)
                gap = None
        if gap is None:
            gap = obs.info.get("shadow_gap_px")
        return obs, replace(mem, shadow_near=gap is not None and gap <= reach)

    def _shadow_guard(self, obs: Observation, cmd: Command, latched: bool = False) -> Command:
        """No descent while shadow pixels touch the tip and the shadow's tip is not measured.

        A shadow whose tip the masks cannot place (cut by the rim, merged with the cannula) but whose
        pixels lie within ``shadow_guard_px`` of the cannula tip means the tip is close to the retina:
        the paper's safety check (tip and shadow overlap) applied to the pixels. ΔR in or ΔV down is
        replaced by ΔR out; other commands pass. Needs ``obs.info["shadow_gap_px"]`` (learned perception).
        Not for inner controllers with ``own_retina_guard`` (servo, metric: they guard the retina from their
        own height estimates, and a command changed behind their back reads as a robot not following).
        """
        gap = obs.info.get("shadow_gap_px")
        near = gap is not None and gap <= scale_px(self.cfg.shadow_guard_px, obs.size)
        if (obs.shadow_visible or self.cfg.shadow_guard_px <= 0.0 or getattr(self.inner, "own_retina_guard", False)
                or not (near or latched)):
            return cmd
        if cmd.arrive or cmd.abort or (cmd.d_r_mm <= 0.0 and cmd.d_polar_deg <= 0.0):
            return cmd
        return Command(d_r_mm=-self.cfg.shadow_guard_mm, d_azimuth_deg=cmd.d_azimuth_deg, phase="shadow_guard")

    def _retract_ok(self, obs: Observation, mem: RobustMemory) -> bool:
        """May the cannula back out one more step? Not once its tip nears the field-of-view rim (the
        restarted controller must still see it) — two of its last steps plus the rim margin away."""
        if not obs.cannula_visible:
            return False
        tip = obs.tip
        step = 0.0 if mem.last_tip is None else math.hypot(tip[0] - mem.last_tip[0], tip[1] - mem.last_tip[1])
        return not self._near_rim(tip, step, obs.size)

    def _may_have_left(self, obs: Observation, mem: RobustMemory) -> bool:
        """Was the missing shadow last seen close enough to the field-of-view rim to have left the field
        (within twice its last measured frame-to-frame motion plus the rim margin)? Then it is the
        inner controller's business — e.g. the paper re-enables it — not a dropout."""
        if mem.last_shadow is None:
            return False
        return self._near_rim(mem.last_shadow, mem.shadow_step, obs.size)

    def _near_rim(self, p, step: float, size: int) -> bool:
        """Is image point ``p`` within two of its frame-to-frame ``step`` (px) plus the rim margin of the
        field-of-view rim?"""
        return fov_rim_distance(p, size, self.cfg.fov_radius_frac) <= 2.0 * step + scale_px(self.cfg.rim_margin_px, size)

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

    def _degenerate(self, mem: RobustMemory, why: str, moved: bool) -> tuple[Command, RobustMemory]:
        lc = self.cfg.light
        if lc.mode == "auto" and mem.light_moves < lc.max_moves and moved and lc.retract_mm > 0:
            n = max(1, round(lc.retract_mm / lc.retract_step_mm))
            mem = replace(mem, retract_left=n - 1, pending_abort=why, degenerate_frames=0)
            return self._emit(mem, Command(d_r_mm=-lc.retract_step_mm, phase="light_retract"))
        return self._emit(replace(mem, degenerate_frames=0), Command(abort=why, phase="lost"))

    # ------------------------------------------------------------------ light control (asked of the closed loop)
    def light_request(self, cmd: Command, mem: RobustMemory) -> str | None:
        """Does this abort ask for the light probe to move: ``"reposition"`` (a degenerate light, with
        ``light_control=auto`` and moves left), ``"room"`` (no approach room at the first frame), or None?
        Never for an inner controller calibrated to the light's position (``metric``)."""
        lc = self.cfg.light
        cramped = bool(cmd.abort) and cmd.abort.startswith(CRAMPED)
        if not cramped and (lc.mode != "auto" or not cmd.abort or DEGENERATE not in cmd.abort
                            or mem.light_moves >= lc.max_moves):
            return None
        if not self._moves_light():
            return None
        return "room" if cramped else "reposition"

    def waits_for_shadow(self, mem: RobustMemory) -> bool:
        """Is the inner controller moving blindly until a shadow shows (:func:`waits_for_shadow`)?"""
        return waits_for_shadow(self.inner, mem.inner)


__all__ = ["CRAMPED", "DEGENERATE", "DegenerateConfig", "RobustConfig", "RobustController", "RobustMemory",
           "degenerate_reason", "needs_shadow", "waits_for_shadow", "resolve_auto", "robust_config_from", "target_degenerate",
           "uses_esp", "never_needs_shadow"]
