"""Temporal keypoint filtering: outlier gating against what the last commands can explain.

A measured keypoint (cannula tip, cannula-shadow tip; px) is accepted only if it lies within the image
motion the robot's recent commands can cause since the last accepted measurement, plus a slack:

    bound_tip = margin · px_per_mm · max_i |Δtip(command_i)|          (px, per frame)
    |Δtip|   ≤ |ΔR| + (r + |ΔR|) · (|ΔV| + |ΔH|) · π/180               (mm; r from ``obs.joints`` or a
                                                                         conservative default)
    bound_sh = bound_tip · shadow_gain · max(1, |cs − lp| / |c − lp|)   (the shadow moves more than
                                                                         the tip by the light's lever)

``max_i`` runs over the last ``history`` commands (a command may take effect up to ``history − 1``
frames late: robot latency); bounds add up over frames without an accepted measurement. Pixel values
in :class:`TemporalConfig` are given at 1024 px and scaled to the frame (``geometry.px_scale``).

A rejected keypoint is reported as missing (``None``), never replaced by a guess; the caller decides
to hold. ``reacquire_frames`` rejected measurements in a row that agree with each other (within their
own bound) become the new track — a persistent measurement is the truth, a one-frame jump is not.
Optionally (``average_px`` > 0) accepted measurements are averaged while the accumulated motion bound
stays below ``average_px``: near-stationary phases (the fine approach) see less noise.

Pure functions over a frozen :class:`FilterState`; no 3-D truth is read.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace

import numpy as np

from eyels import geometry as g
from eyels.perception.observation import Observation


class TemporalConfigError(ValueError):
    """A temporal-filter config value out of range."""


@dataclass(frozen=True)
class TemporalConfig:
    """Gating bounds (px at 1024 px, mm, frames)."""

    slack_px: float = 12.0  # measurement jitter allowed on top of the commands' bound (px at 1024)
    px_per_mm: float = 100.0  # image px per mm of tip motion, an upper bound (≈ 81 on the retina, ≈ 95 at z = 6)
    shadow_gain: float = 4.0  # the shadow's bound: this × max(1, |cs − lp| / |c − lp|) × the tip's bound
    r_default_mm: float = 24.0  # insertion depth assumed when the observation has no joint readings
    command_margin: float = 1.5  # × the commanded motion (actuation noise, backlash)
    history: int = 3  # per-frame bound = the largest of the last this many commands (covers latency ≤ history − 1)
    reacquire_frames: int = 3  # rejected measurements agreeing with each other this many frames in a row: new track
    average_px: float = 0.0  # average accepted keypoints while the motion bound since the window start ≤ this (0: off)
    average_max: int = 8  # ... over at most this many frames

    def validate(self) -> "TemporalConfig":
        def chk(cond, name, allowed):
            if not cond:
                raise TemporalConfigError(f"temporal.{name} = {getattr(self, name)!r} is out of range: {allowed}")

        chk(0.0 <= self.slack_px <= 500.0, "slack_px", "[0, 500] px at 1024")
        chk(1.0 <= self.px_per_mm <= 10_000.0, "px_per_mm", "[1, 10000] px/mm at 1024")
        chk(1.0 <= self.shadow_gain <= 100.0, "shadow_gain", "[1, 100]")
        chk(0.1 <= self.r_default_mm <= 100.0, "r_default_mm", "[0.1, 100] mm")
        chk(1.0 <= self.command_margin <= 10.0, "command_margin", "[1, 10]")
        chk(isinstance(self.history, int) and 1 <= self.history <= 100, "history", "integer [1, 100] frames")
        chk(isinstance(self.reacquire_frames, int) and 1 <= self.reacquire_frames <= 1000, "reacquire_frames",
            "integer [1, 1000] frames")
        chk(0.0 <= self.average_px <= 100.0, "average_px", "[0, 100] px at 1024")
        chk(isinstance(self.average_max, int) and 1 <= self.average_max <= 1000, "average_max", "integer [1, 1000]")
        return self


def temporal_config_from(mapping: Mapping | None) -> TemporalConfig:
    """:class:`TemporalConfig` from a mapping; unknown keys fail by name, ints accepted for floats."""
    d = dict(mapping or {})
    known = {f.name: f for f in fields(TemporalConfig)}
    unknown = sorted(set(d) - set(known))
    if unknown:
        raise TemporalConfigError(f"unknown temporal config key(s) {unknown}; allowed: {sorted(known)}")
    out = {}
    for k, v in d.items():
        if isinstance(known[k].default, int):
            if isinstance(v, bool) or float(v) != int(v):
                raise TemporalConfigError(f"temporal.{k} = {v!r}: expected an integer")
            out[k] = int(v)
        else:
            out[k] = float(v)
    return TemporalConfig(**out).validate()


@dataclass(frozen=True)
class KeypointTrack:
    """One keypoint's gate state (px of the frame).

    ``xy`` the last accepted (output) position; ``budget`` the image motion the commands since then
    can explain; ``cand``/``cand_n``/``cand_budget`` the run of rejected measurements agreeing with
    each other; ``mean``/``n``/``win`` the averaging window; ``rejected`` the count of rejections.
    """

    xy: tuple[float, float] | None = None
    budget: float = 0.0
    cand: tuple[float, float] | None = None
    cand_n: int = 0
    cand_budget: float = 0.0
    mean: tuple[float, float] | None = None
    n: int = 0
    win: float = 0.0
    rejected: int = 0


@dataclass(frozen=True)
class FilterState:
    """The filter's memory: both tracks, the last commands (ΔR mm, ΔV deg, ΔH deg; newest last) and
    the last measured lever |cs − lp| / |c − lp| of the shadow."""

    tip: KeypointTrack = KeypointTrack()
    shadow: KeypointTrack = KeypointTrack()
    commands: tuple[tuple[float, float, float], ...] = ()
    shadow_ratio: float | None = None
    frames: int = 0


def tip_motion_bound_mm(d_r_mm: float, d_polar_deg: float, d_azimuth_deg: float, r_mm: float) -> float:
    """Upper bound (mm) of the tip's displacement by one RCM step at insertion depth ``r_mm``."""
    dr = abs(d_r_mm)
    return dr + (abs(r_mm) + dr) * (abs(d_polar_deg) + abs(d_azimuth_deg)) * math.pi / 180.0


def record_command(cfg: TemporalConfig, state: FilterState, d_r_mm: float, d_polar_deg: float,
                   d_azimuth_deg: float) -> FilterState:
    """Remember a command issued after this frame (a hold is all zeros)."""
    cmds = (state.commands + ((float(d_r_mm), float(d_polar_deg), float(d_azimuth_deg)),))[-cfg.history:]
    return replace(state, commands=cmds)


def frame_bounds_px(cfg: TemporalConfig, state: FilterState, obs: Observation) -> tuple[float, float]:
    """(tip, shadow) image motion (px of the frame) the recent commands can cause in one frame."""
    r = float(obs.joints[0]) if obs.joints is not None else cfg.r_default_mm
    mm = max((tip_motion_bound_mm(*c, r) for c in state.commands), default=0.0)
    tip = cfg.command_margin * cfg.px_per_mm * g.px_scale(obs.size) * mm
    ratio = state.shadow_ratio if state.shadow_ratio is not None else cfg.shadow_gain
    return tip, tip * cfg.shadow_gain * max(1.0, ratio)


def _gate(cfg: TemporalConfig, tr: KeypointTrack, z: tuple[float, float] | None, bound: float,
          slack: float, avg_px: float) -> tuple[tuple[float, float] | None, KeypointTrack, str | None]:
    """One keypoint through the gate: (output or None, new track, rejection message or None)."""
    tr = replace(tr, budget=tr.budget + bound, cand_budget=tr.cand_budget + bound, win=tr.win + bound)
    if z is None:
        return None, tr, None
    if tr.xy is not None:
        jump = math.hypot(z[0] - tr.xy[0], z[1] - tr.xy[1])
        if jump > tr.budget + slack:
            agrees = tr.cand is not None and math.hypot(z[0] - tr.cand[0], z[1] - tr.cand[1]) <= tr.cand_budget + slack
            n = tr.cand_n + 1 if agrees else 1
            if n < cfg.reacquire_frames:
                msg = f"jump {jump:.1f} px > {tr.budget + slack:.1f} px the last commands can explain"
                return None, replace(tr, cand=z, cand_n=n, cand_budget=0.0, rejected=tr.rejected + 1), msg
            tr = replace(tr, mean=None, n=0)  # a persistent measurement: the new track
    if tr.mean is not None and tr.win <= avg_px and tr.n < cfg.average_max:
        n = tr.n + 1
        mean = (tr.mean[0] + (z[0] - tr.mean[0]) / n, tr.mean[1] + (z[1] - tr.mean[1]) / n)
        win = tr.win
    else:
        mean, n, win = z, 1, 0.0
    return mean, replace(tr, xy=mean, budget=0.0, cand=None, cand_n=0, cand_budget=0.0, mean=mean, n=n,
                         win=win), None


def _pt(p) -> tuple[float, float] | None:
    return None if p is None else (float(p[0]), float(p[1]))


def filter_observation(cfg: TemporalConfig, state: FilterState,
                       obs: Observation) -> tuple[Observation, FilterState, dict]:
    """Gate (and optionally average) the tip and shadow-tip keypoints of ``obs``.

    Returns the filtered Observation (a rejected keypoint and its direction become ``None``; the
    reasons go to ``info["gate"]``), the new state and ``{"tip"|"shadow": message}`` for rejections.
    """
    b_tip, b_sh = frame_bounds_px(cfg, state, obs)
    s = g.px_scale(obs.size)
    slack, avg = cfg.slack_px * s, cfg.average_px * s
    z_tip = _pt(obs.tip) if obs.cannula_visible else None
    z_sh = _pt(obs.shadow_tip) if obs.shadow_visible else None
    tip, tr_tip, m_tip = _gate(cfg, state.tip, z_tip, b_tip, slack, avg)
    sh, tr_sh, m_sh = _gate(cfg, state.shadow, z_sh, b_sh, slack, avg)
    ratio = state.shadow_ratio
    if tip is not None and sh is not None:
        lp = obs.light_tip
        d_tip = math.hypot(tip[0] - lp[0], tip[1] - lp[1])
        if d_tip > 1e-6:
            ratio = math.hypot(sh[0] - lp[0], sh[1] - lp[1]) / d_tip
    events = {k: m for k, m in (("tip", m_tip), ("shadow", m_sh)) if m is not None}
    info = dict(obs.info)
    if events:
        info["gate"] = dict(events)
    out = replace(obs,
                  tip=None if tip is None else np.array(tip), tip_dir=obs.tip_dir if tip is not None else None,
                  shadow_tip=None if sh is None else np.array(sh),
                  shadow_dir=obs.shadow_dir if sh is not None else None, info=info)
    return out, replace(state, tip=tr_tip, shadow=tr_sh, shadow_ratio=ratio, frames=state.frames + 1), events


__all__ = ["FilterState", "KeypointTrack", "TemporalConfig", "TemporalConfigError", "filter_observation",
           "frame_bounds_px", "record_command", "temporal_config_from", "tip_motion_bound_mm"]
