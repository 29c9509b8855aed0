"""The safety shield every controller's motion passes: the only code that vetoes or clips a motion.

Per frame the shield estimates, from image measurements and the joint readings alone, how far the tip may go
down (:func:`assess`), and then holds every proposed motion to it (:func:`apply`):

- **certificate**: while the cannula's shadow shows, the tip is at least gap / k_max above the retina where the
  shadow falls (k_max bounds the tip–shadow gap's px per mm of height; a measured secant tightens it); before the
  shadow first shows, d_exit / k_max (a shadow nearer than the field of view's rim along the light line would be
  seen), unless it could hide under the cannula; once seen and lost, the last visible certificate less the descent
  since (dead reckoning). A descent is at most ``descent_frac`` of the certificate;
- **retina floor**: a controller that estimates the retina (servo's light-ray fit for a target the surgeon stated
  retinal, metric's calibrated sphere) reports a floor (trocar frame, mm, its uncertainty included); never below it;
- **retreat**: shadow pixels at an unmeasured tip, or a shadow last seen hiding under the cannula, mean the tip is
  low: descents are refused and the controller backs out (its own retreat, or ΔR out);
- **step bound**: every step at most ``max_step_mm``.

The retina's height never comes from the hand marks: the certificate and the retreat read the tip, its shadow and
the light tip's direction; a floor comes from the controller's own estimate. Pixels at 1024 px, mm, frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from eyels import geometry as g
from eyels.contracts import Command, Observation
from eyels.control import rcm
from eyels.control.base import check, scale_px


EPS = 1e-9  # mm: a motion planned exactly to a limit is not clipped again after its joint-space round trip


@dataclass(frozen=True)
class ShieldConfig:
    """``controller.shield``: mm, px at 1024 px."""

    max_step_mm: float = 0.5  # bound on the tip displacement per frame
    descent_frac: float = 0.5  # descend at most this fraction of the certified height margin per frame
    k_max_px_per_mm: float = 120.0  # upper bound on the tip–shadow gap per mm of height (px at 1024)
    fov_radius_frac: float = 0.95  # the field-of-view circle, radius / half frame
    occlusion_px: float = 34.0  # gaps below this may hide under the cannula tip (px at 1024)
    shadow_gap_px: float = 40.0  # shadow pixels this close to an unmeasured tip: merged with it, low (px at 1024)
    max_blind_descent_mm: float = 10.0  # total descent allowed before any shadow was seen
    near_light_px: float = 100.0  # no blind descent with the tip's image this close to the light tip's (px at 1024)
    retreat_mm: float = 0.1  # a retreat the controller does not plan itself: ΔR out by this much
    hidden_height_mm: float = 1.0  # a shadow gone while dead reckoning still certifies this height is not hiding low
    retina_slope: float = 1.0  # the retina's steepest rise per mm sideways in view (dead reckoning's sideways term)

    def validate(self) -> "ShieldConfig":
        check(0.01 <= self.max_step_mm <= 2.0, "controller.shield.max_step_mm", self.max_step_mm, "[0.01, 2] mm")
        check(0.05 <= self.descent_frac <= 0.95, "controller.shield.descent_frac", self.descent_frac, "[0.05, 0.95]")
        check(1.0 <= self.k_max_px_per_mm <= 2000.0, "controller.shield.k_max_px_per_mm", self.k_max_px_per_mm,
              "[1, 2000] px/mm at 1024 px")
        check(0.1 <= self.fov_radius_frac <= 1.5, "controller.shield.fov_radius_frac", self.fov_radius_frac,
              "[0.1, 1.5]")
        for k in ("occlusion_px", "shadow_gap_px", "near_light_px"):
            check(0.0 <= getattr(self, k) <= 1000.0, f"controller.shield.{k}", getattr(self, k), "[0, 1000] px at 1024")
        check(0.0 < self.max_blind_descent_mm <= 20.0, "controller.shield.max_blind_descent_mm",
              self.max_blind_descent_mm, "(0, 20] mm")
        check(0.0 < self.retreat_mm <= 2.0, "controller.shield.retreat_mm", self.retreat_mm, "(0, 2] mm")
        check(0.0 <= self.retina_slope <= 10.0, "controller.shield.retina_slope", self.retina_slope, "[0, 10]")
        check(0.0 <= self.hidden_height_mm <= 20.0, "controller.shield.hidden_height_mm", self.hidden_height_mm,
              "[0, 20] mm")
        return self


@dataclass(frozen=True)
class ShieldMemory:
    """What the shield carries between frames (mm in the trocar frame of the joint readings, px)."""

    shadow_seen: bool = False
    last_vis: tuple | None = None  # (gap px, z mm, tip px) of the last frame with the shadow visible
    k_local: float | None = None  # measured d(gap)/dz (px per mm) from a vertical move with the shadow visible
    h_vis: tuple | None = None  # (certified height mm, tip x, y, z mm) of the last frame with the shadow visible
    last_gap: float | None = None  # the last visible gap (px)
    blind_descent_mm: float = 0.0
    z_prev: float | None = None


@dataclass(frozen=True)
class Certificate:
    """What the image certifies this frame (:func:`certify`): the tip is at least ``h`` mm above the retina where its
    shadow falls (None: the cannula is not seen); ``visible``: from the shadow in view; ``hidden``: the shadow hides
    under the cannula (merged with the tip, or last seen there) — the tip is low."""

    h: float | None = None
    visible: bool = False
    hidden: bool = False


@dataclass(frozen=True)
class Safety:
    """What a controller's estimator tells the shield: its retina floor (mm, trocar frame, margin and uncertainty
    included; −inf: none), and whether the shadow is hidden by design now (the last of a retinal approach, where it
    hides under the cannula; a calibrated sphere), so that the floor, not the certificate, governs."""

    floor_z: float = -math.inf
    expect_hidden: bool = False


@dataclass(frozen=True)
class Limits:
    """The shield's verdict for one frame: the tip may end at or above ``floor_z`` and descend at most ``max_down``
    (mm, trocar frame); ``retreat``: no descent at all, back out; ``cert``: the frame's certificate."""

    floor_z: float = -math.inf
    max_down: float = math.inf
    retreat: bool = False
    max_step: float = 0.5
    cert: Certificate = Certificate()
    descent_frac: float = 0.5  # (the pace a controller may plan a descent to a height of its own with)


def hidden_below_px(tip: np.ndarray, u: np.ndarray, trocar: np.ndarray, occ: float) -> float:
    """Largest gap (px) at which a shadow along u from the tip may still hide under the cannula.

    The tip cap hides gaps < ``occ``; a u pointing along the shaft (towards the trocar) lets the shaft hide it up to
    occ / sin(angle) (infinite when exactly aligned)."""
    w = g.unit_2d(trocar - tip)
    if w is None:
        return occ
    cos = float(u @ w)
    if cos <= 0.0:
        return occ
    sin = math.sqrt(max(0.0, 1.0 - cos * cos))
    return math.inf if sin * 1e6 < occ else max(occ, occ / sin)


def certify(cfg: ShieldConfig, mem: ShieldMemory, obs: Observation) -> tuple[Certificate, ShieldMemory]:
    """The frame's :class:`Certificate` and the shield's new memory: the visible gap's certificate, else the rim's
    (before the shadow first shows; none while it could hide under the cannula), or the last visible one less the
    descent since (dead reckoning) once it was seen."""
    if obs.joints is None or not obs.cannula_visible:
        return Certificate(), mem
    v = rcm.tip_offset(tuple(obs.joints))
    z = float(v[2])
    if mem.z_prev is not None and not mem.shadow_seen:
        mem = replace(mem, blind_descent_mm=mem.blind_descent_mm + max(0.0, mem.z_prev - z))
    mem = replace(mem, z_prev=z)
    size = obs.size
    k_max = scale_px(cfg.k_max_px_per_mm, size)
    tip = np.asarray(obs.tip, dtype=float)
    u = g.unit_2d(tip - np.asarray(obs.light_tip, dtype=float))
    if u is None:
        return Certificate(0.0), mem
    if obs.shadow_visible:
        gap = float((np.asarray(obs.shadow_tip, dtype=float) - tip) @ u)
        k_loc = mem.k_local
        if mem.last_vis is not None:
            g0, z0, t0 = mem.last_vis
            dzv = z - z0
            if abs(dzv) >= 0.02 and float(np.hypot(*(tip - np.asarray(t0)))) <= scale_px(12.0, size) \
                    and (gap - g0) / dzv > 0:
                k_loc = (gap - g0) / dzv  # a secant of a convex g(h): gap / k_loc ≤ h when descending
        h = max(gap, 0.0) / k_max
        if k_loc is not None:
            h = max(h, max(gap, 0.0) / (1.25 * k_loc))
        return Certificate(h, True), replace(mem, shadow_seen=True, last_vis=(gap, z, tuple(tip)), k_local=k_loc,
                                             h_vis=(h, float(v[0]), float(v[1]), z), last_gap=gap)
    hidden_px = hidden_below_px(tip, u, np.asarray(obs.trocar, dtype=float), scale_px(cfg.occlusion_px, size))
    merged_px = obs.shadow_gap_px
    d_exit = g.ray_exit_distance(tip, u, (size - 1) / 2.0, cfg.fov_radius_frac * size / 2.0)
    h = d_exit / k_max if d_exit > 2.0 * hidden_px else 0.0
    low = math.inf  # the height the tip is certainly above, by the rim-free bound k_max alone
    if mem.shadow_seen and mem.h_vis is not None:
        # dead reckoning: the last certificate less the descent since and the retina's rise under a sideways move
        h0, x0, y0, z0 = mem.h_vis
        lost = (z0 - z) + cfg.retina_slope * math.hypot(float(v[0]) - x0, float(v[1]) - y0)
        h = min(h, max(h0 - lost, 0.0))
        if mem.last_gap is not None:
            low = max(mem.last_gap, 0.0) / k_max - lost
    # a shadow last seen near the tip hides under the cannula only while the tip may be low
    hidden = ((merged_px is not None and float(merged_px) < scale_px(cfg.shadow_gap_px, size))
              or (mem.last_gap is not None and mem.last_gap < 3.0 * hidden_px and low < cfg.hidden_height_mm))
    if not mem.shadow_seen and (mem.blind_descent_mm >= cfg.max_blind_descent_mm
                                or float(np.hypot(*(tip - np.asarray(obs.light_tip, dtype=float))))
                                < scale_px(cfg.near_light_px, size)):
        h = 0.0  # too far down blind, or the tip's image by the light's (its shadow next to it at any height)
    return Certificate(h, False, hidden), mem


def limits(cfg: ShieldConfig, cert: Certificate, safety: Safety, z: float | None) -> Limits:
    """The frame's :class:`Limits` from the certificate and the controller's :class:`Safety` (``z``: the tip's height,
    mm, trocar frame; None: the cannula is not seen, nothing may move down). While the shadow shows, its certificate
    bounds each descent (the floor too, when there is one); while it hides by design the floor alone governs;
    otherwise the rim certificate or dead reckoning bounds the descent, and a shadow hidden under the cannula
    refuses it (a retreat)."""
    floor_z, f = safety.floor_z, cfg.descent_frac
    if z is None or cert.h is None:
        return Limits(floor_z, 0.0, False, cfg.max_step_mm, cert, f)
    floor_down = f * max(z - floor_z, 0.0) if floor_z > -math.inf else math.inf
    if not cert.visible and safety.expect_hidden and floor_z > -math.inf:
        return Limits(floor_z, floor_down, False, cfg.max_step_mm, cert, f)
    if cert.hidden:
        return Limits(floor_z, 0.0, True, cfg.max_step_mm, cert, f)
    return Limits(floor_z, min(f * cert.h, floor_down), False, cfg.max_step_mm, cert, f)


def bound(dv: np.ndarray, max_step: float) -> np.ndarray:
    """``dv`` scaled down to at most ``max_step`` (mm)."""
    n = float(np.linalg.norm(dv))
    return dv if n <= max_step else dv * (max_step / n)


def clip_motion(dv: np.ndarray, z: float, lim: Limits) -> tuple[np.ndarray, str | None]:
    """A tip displacement ``dv`` (mm, trocar frame) from height ``z`` held to ``lim``: bounded, never below the floor,
    never descending more than ``max_down`` (its vertical part cut, the lateral part kept). (dv, what fired)."""
    dv = np.asarray(dv, dtype=float)
    fired = None
    if float(np.linalg.norm(dv)) > lim.max_step + EPS:
        dv, fired = bound(dv, lim.max_step), "step"
    if -float(dv[2]) > max(lim.max_down, 0.0) + EPS:
        dv, fired = np.array([dv[0], dv[1], -max(lim.max_down, 0.0)]), "certificate"
    if z + float(dv[2]) < lim.floor_z - EPS:  # (from below the floor: up by at most a step, the rise first)
        up = min(lim.floor_z - z, lim.max_step)
        side = bound(np.array([dv[0], dv[1]]), math.sqrt(max(lim.max_step ** 2 - up * up, 0.0)))
        dv, fired = np.array([side[0], side[1], up]), "floor"
    return dv, fired


def apply(cfg: ShieldConfig, cmd: Command, joints, lim: Limits) -> Command:
    """``cmd`` held to ``lim``: a cannula step that would end too low is cut to the allowed height (phase
    ``guard``), or, with ``retreat``, replaced by ΔR out (phase ``shield_retreat``); verdicts and holds pass."""
    if cmd.arrive or cmd.abort or not cmd.is_motion:
        return cmd
    if joints is None:  # the tip's height is unknown: no motion is certified
        return Command(phase="guard", light=cmd.light)
    v = rcm.tip_offset(tuple(joints))
    after = rcm.tip_offset((joints[0] + cmd.d_r_mm, joints[1] + cmd.d_azimuth_deg, joints[2] + cmd.d_polar_deg))
    dv = after - v
    if lim.retreat and dv[2] < 0.0:
        out = rcm.tip_offset((joints[0] - cfg.retreat_mm, joints[1], joints[2])) - v
        if float(out[2]) >= 0.5 * cfg.retreat_mm * math.sin(math.radians(10.0)):
            return Command(d_r_mm=-cfg.retreat_mm, phase="shield_retreat", light=cmd.light)  # out along the shaft
        dr, dp, dh = rcm.joint_step(tuple(joints), np.array([0.0, 0.0, min(cfg.retreat_mm, lim.max_step)]))
        return Command(d_r_mm=float(dr), d_polar_deg=float(dp), d_azimuth_deg=float(dh), phase="shield_retreat",
                       light=cmd.light)  # a shaft pointing up: ΔR out would lower the tip; rise instead
    clipped, fired = clip_motion(dv, float(v[2]), lim)
    if fired is None:
        return cmd
    dr, dp, dh = rcm.joint_step(tuple(joints), clipped)
    return Command(d_r_mm=float(dr), d_polar_deg=float(dp), d_azimuth_deg=float(dh), phase="guard", light=cmd.light)
