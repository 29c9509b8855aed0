"""Temporal keypoint filtering: outlier gating against what the last commands can explain, and a
Kalman filter on the robot's joint readings.

**Gate.** A measured keypoint (cannula tip, cannula-shadow tip; px) is accepted only if it lies within
the image motion the robot's recent commands can cause since the last accepted measurement, plus a
slack and the filter's own noise:

    bound_tip = margin · px_per_mm · max_i |Δtip(command_i)|          (px, per frame)
    |Δtip|   ≤ |ΔR| + (r + |ΔR|) · (|ΔV| + |ΔH|) · π/180               (mm; r from ``obs.joints`` or a
                                                                         conservative default)
    bound_sh = bound_tip · shadow_gain · max(1, |cs − lp| / |c − lp|)   (the shadow moves more than
                                                                         the tip by the light's lever;
                                                                         until measured, lever = gain)
    accept  ⇔ |z − prediction| ≤ Σ bounds since the last accept + slack + gate_sigma · √(P + R)

``max_i`` runs over the last ``history`` commands (a command may take effect up to ``history − 1``
frames late: robot latency). A rejected keypoint is reported as missing (``None``), never replaced by
a guess; the caller decides to hold. ``reacquire_frames`` rejected measurements in a row that agree
with each other become the new track — a persistent measurement is the truth, a one-frame jump is not.

**Filter** (``smooth``, needs ``obs.joints``). Each keypoint's image Jacobian with respect to the
joint readings (px per mm of r, per degree of azimuth and polar) — or, with ``jacobian = "tip"``, to the
tip's offset from the trocar (px per mm, the offset from the readings by the RCM kinematics: an image nearly
affine in it, so one Jacobian serves lateral moves and descents alike, where the joint-space one learned on the
first lateral moves under-predicts a descent; ``retinal_jacobian`` may choose differently for a retinal target) — is learned online by recursive least
squares (forgetting ``forget``) from consecutive accepted measurements; the keypoint is then a scalar-
covariance Kalman filter: predict x⁻ = x + J·Δq (Δq from the readings, so latency and actuation noise
are measured, not assumed), P⁻ = P + (model_frac·|J·Δq|)² + 2R·Δqᵀ·P_J·Δq (J's own uncertainty),
update with gain P⁻ / (P⁻ + R), the result kept within ``clip_sigma``·√R of the measurement (the
filter removes noise, it never holds a bias: a wrong J cannot drag a keypoint — without the clip it
did, and servo landed on the retina once in 50 episodes at 2 px noise and 1 frame of latency). The measurement variance R starts at ``meas_px``² and adapts to the
innovations of slow frames (capped at (slack/2)²). Fast moves follow the measurement; slow and still
phases (the fine approach) average the noise away.

Pixel values in :class:`TemporalConfig` are given at 1024 px and scaled to the frame
(``geometry.px_scale``). Pure functions over a frozen :class:`FilterState`; no 3-D truth is read.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np

from eyels import geometry as g
from eyels.contracts import Observation
from eyels.config_keys import known_fields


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
    smooth: bool | None = None  # Kalman-filter each keypoint on the joint readings (image Jacobian learned online);
    #                             None: unless the perception's keypoints are exact (the closed loop resolves it)
    meas_px: float = 2.0  # initial measurement-noise std (px at 1024); adapted online
    gate_sigma: float = 3.0  # the gate also admits this many std of the innovation noise
    model_frac: float = 0.2  # prediction error std as a fraction of the predicted image motion
    forget: float = 0.95  # RLS forgetting factor of the learned image Jacobian
    noise_adapt: float = 0.05  # rate of the measurement-noise estimate's updates
    clip_sigma: float = 1.5  # the filtered keypoint stays within this many noise std of the measurement (0: no clip)
    smooth_shadow: bool = True  # filter the shadow tip too (else it passes the gate raw)
    jacobian: str = "tip"  # the image Jacobian over: joints (Δr mm, Δazimuth, Δpolar deg) | tip (the tip's offset, mm)
    retinal_jacobian: str = "joints"  # for a retinal target (the task says which): same (as jacobian) | joints | tip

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
        chk(0.0 <= self.meas_px <= 100.0, "meas_px", "[0, 100] px at 1024")
        chk(0.0 <= self.gate_sigma <= 20.0, "gate_sigma", "[0, 20]")
        chk(0.0 <= self.model_frac <= 5.0, "model_frac", "[0, 5]")
        chk(0.5 <= self.forget <= 1.0, "forget", "[0.5, 1]")
        chk(0.0 < self.noise_adapt <= 1.0, "noise_adapt", "(0, 1]")
        chk(0.0 <= self.clip_sigma <= 10.0, "clip_sigma", "[0, 10]")
        chk(self.jacobian in ("joints", "tip"), "jacobian", "joints | tip")
        chk(self.retinal_jacobian in ("same", "joints", "tip"), "retinal_jacobian", "same | joints | tip")
        return self


def temporal_config_from(mapping: Mapping | None) -> TemporalConfig:
    """:class:`TemporalConfig` from a mapping; unknown keys fail by name, ints accepted for floats."""
    d, known = known_fields(TemporalConfig, mapping, "temporal", TemporalConfigError)
    out = {}
    for k, v in d.items():
        if k == "smooth" or isinstance(known[k].default, bool):
            if not isinstance(v, bool) and not (k == "smooth" and v is None):
                raise TemporalConfigError(f"temporal.{k} = {v!r}: expected true/false")
            out[k] = v
        elif isinstance(known[k].default, str):
            out[k] = str(v)
        elif isinstance(known[k].default, int):
            if isinstance(v, bool) or float(v) != int(v):
                raise TemporalConfigError(f"temporal.{k} = {v!r}: expected an integer")
            out[k] = int(v)
        else:
            out[k] = float(v)
    return TemporalConfig(**out).validate()


@dataclass(frozen=True)
class KeypointTrack:
    """One keypoint's filter and gate state (px of the frame; joints r mm, azimuth deg, polar deg).

    ``xy``/``P``/``q_xy`` the filtered position, its variance and the joints it belongs to; ``budget``
    the image motion the commands since the last accept can explain; ``cand``/``cand_n``/
    ``cand_budget`` the run of rejected measurements agreeing with each other; ``J``/``PJ`` the learned
    image Jacobian (2×3) and its RLS covariance (3×3), row-major; ``z_prev``/``q_prev`` the last
    accepted raw measurement and its joints; ``R`` the measurement-noise variance estimate (px²).
    """

    xy: tuple[float, float] | None = None
    P: float = 0.0
    q_xy: tuple[float, float, float] | None = None
    budget: float = 0.0
    cand: tuple[float, float] | None = None
    cand_n: int = 0
    cand_budget: float = 0.0
    J: tuple | None = None
    PJ: tuple | None = None
    z_prev: tuple[float, float] | None = None
    q_prev: tuple[float, float, float] | None = None
    R: float | None = None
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


def _dq(cfg: TemporalConfig, q, q0) -> np.ndarray:
    """The motion between two joint readings the image Jacobian is taken over: the joint difference
    (Δr mm, Δazimuth deg wrapped to (−180, 180], Δpolar deg), or with ``jacobian = "tip"`` the tip's
    displacement (mm, the trocar frame of the readings: RCM forward kinematics)."""
    if cfg.jacobian == "tip":
        return q[0] * g.shaft_direction(q[1], q[2]) - q0[0] * g.shaft_direction(q0[1], q0[2])
    return np.array([q[0] - q0[0], (q[1] - q0[1] + 180.0) % 360.0 - 180.0, q[2] - q0[2]])


_PJ0 = 1e3  # initial RLS covariance: a weak prior, the first informative move sets J


def _gate(cfg: TemporalConfig, tr: KeypointTrack, z: tuple[float, float] | None, q, bound: float,
          slack: float, r0: float) -> tuple[tuple[float, float] | None, KeypointTrack, str | None]:
    """One keypoint through the filter and the gate: (output or None, new track, rejection or None)."""
    tr = replace(tr, budget=tr.budget + bound, cand_budget=tr.cand_budget + bound)
    R = tr.R if tr.R is not None else r0
    pred, P_pred, by_j = None, None, False
    if tr.xy is not None:
        by_j = cfg.smooth and q is not None and tr.q_xy is not None and tr.J is not None
        if by_j:
            dq = _dq(cfg, q, tr.q_xy)
            J, PJ = np.array(tr.J).reshape(2, 3), np.array(tr.PJ).reshape(3, 3)
            move = J @ dq
            pred = (tr.xy[0] + float(move[0]), tr.xy[1] + float(move[1]))
            P_pred = tr.P + (cfg.model_frac * float(np.hypot(*move))) ** 2 + 2.0 * R * float(dq @ PJ @ dq)
        else:
            pred, P_pred = tr.xy, tr.P + tr.budget ** 2  # motion unknown: as far as the commands allow
    if z is None:
        if by_j:  # carry the estimate along with the measured joints
            tr = replace(tr, xy=pred, P=P_pred, q_xy=tuple(q))
        return None, tr, None
    if pred is not None:
        jump = math.hypot(z[0] - pred[0], z[1] - pred[1])
        limit = tr.budget + slack + cfg.gate_sigma * math.sqrt(max(P_pred, 0.0) + R)
        if jump > limit:
            agrees = tr.cand is not None and math.hypot(z[0] - tr.cand[0], z[1] - tr.cand[1]) <= tr.cand_budget + slack
            n = tr.cand_n + 1 if agrees else 1
            if n < cfg.reacquire_frames:
                msg = f"jump {jump:.1f} px > {limit:.1f} px the last commands can explain"
                tr = replace(tr, cand=z, cand_n=n, cand_budget=0.0, rejected=tr.rejected + 1)
                if by_j:
                    tr = replace(tr, xy=pred, P=P_pred, q_xy=tuple(q))
                return None, tr, msg
            pred, by_j = None, False  # a persistent measurement: the new track (J is kept)
            tr = replace(tr, z_prev=None, q_prev=None)
    if not by_j:
        x, P = z, R
    else:
        K = P_pred / (P_pred + R)
        x = (pred[0] + K * (z[0] - pred[0]), pred[1] + K * (z[1] - pred[1]))
        P = (1.0 - K) * P_pred
        # the filter may remove noise, never hold a bias: stay within clip_sigma·√R of the measurement
        cap = cfg.clip_sigma * math.sqrt(R)
        off = math.hypot(x[0] - z[0], x[1] - z[1])
        if cfg.clip_sigma > 0.0 and off > cap:
            x = (z[0] + (x[0] - z[0]) * cap / off, z[1] + (x[1] - z[1]) * cap / off)
        if P_pred <= 4.0 * R:  # a slow frame: its innovation measures the noise
            nu2 = 0.5 * ((z[0] - pred[0]) ** 2 + (z[1] - pred[1]) ** 2)
            r_new = min(max(nu2 - P_pred, 1e-4), (0.5 * slack) ** 2 if slack > 0 else nu2)
            R = (1.0 - cfg.noise_adapt) * R + cfg.noise_adapt * r_new
    J, PJ = tr.J, tr.PJ
    if cfg.smooth and q is not None and tr.z_prev is not None and tr.q_prev is not None:
        dq = _dq(cfg, q, tr.q_prev)
        if float(dq @ dq) > 1e-12:  # recursive least squares on the raw increments
            Jm = np.zeros((2, 3)) if J is None else np.array(J).reshape(2, 3)
            Pm = np.eye(3) * _PJ0 if PJ is None else np.array(PJ).reshape(3, 3)
            dz = np.array([z[0] - tr.z_prev[0], z[1] - tr.z_prev[1]])
            Pd = Pm @ dq
            k = Pd / (cfg.forget + float(dq @ Pd))
            Jm = Jm + np.outer(dz - Jm @ dq, k)
            Pm = (Pm - np.outer(k, Pd)) / cfg.forget
            Pm = 0.5 * (Pm + Pm.T)
            if float(np.trace(Pm)) > 3 * _PJ0:  # forgetting in unexcited directions: keep the prior's size
                Pm *= 3 * _PJ0 / float(np.trace(Pm))
            J, PJ = tuple(Jm.ravel()), tuple(Pm.ravel())
    return x, replace(tr, xy=x, P=P, q_xy=None if q is None else tuple(q), budget=0.0, cand=None, cand_n=0,
                      cand_budget=0.0, J=J, PJ=PJ, z_prev=z, q_prev=None if q is None else tuple(q), R=R), None


def _pt(p) -> tuple[float, float] | None:
    return None if p is None else (float(p[0]), float(p[1]))


def filter_observation(cfg: TemporalConfig, state: FilterState, obs: Observation,
                       retinal: bool = False) -> tuple[Observation, FilterState, dict]:
    """Gate (and with ``smooth`` filter) the tip and shadow-tip keypoints of ``obs``; ``retinal`` (the
    target is retinal, from the hand marks; fixed for an episode) selects ``retinal_jacobian``.

    Returns the filtered Observation (a rejected keypoint and its direction become ``None``; the
    reasons go to ``info["gate"]``), the new state and ``{"tip"|"shadow": message}`` for rejections.
    """
    if retinal and cfg.retinal_jacobian != "same":
        cfg = replace(cfg, jacobian=cfg.retinal_jacobian)
    b_tip, b_sh = frame_bounds_px(cfg, state, obs)
    s = g.px_scale(obs.size)
    slack, r0 = cfg.slack_px * s, (cfg.meas_px * s) ** 2
    q = None if obs.joints is None else tuple(float(v) for v in obs.joints)
    z_tip = _pt(obs.tip) if obs.cannula_visible else None
    z_sh = _pt(obs.shadow_tip) if obs.shadow_visible else None
    tip, tr_tip, m_tip = _gate(cfg, state.tip, z_tip, q, b_tip, slack, r0)
    sh, tr_sh, m_sh = _gate(cfg if cfg.smooth_shadow else replace(cfg, smooth=False), state.shadow, z_sh, q, b_sh,
                            slack, r0)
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
