"""``controller=servo``: uncalibrated visual servoing on the tip and the tip–shadow gap.

Inputs per frame: the Observation's pixels (tip, shadow tip, the hand marks) and the robot's own
joint readings (``obs.joints``). Never 3-D scene truth, never the camera or the light position.

Features. The tip error e = tip − target (px) fixes the camera ray through the target; along that
ray L, tip and shadow stay collinear in the image, so the shadow error reduces to one number, the
signed gap g = (shadow_tip − tip)·u along the light line u (px). The target's own gap
g_t = (target_shadow − target)·u is 0 for a retinal target and positive for a floating one.

Motion is planned as a tip displacement dv (mm, trocar frame, from the joint readings) and turned
into (ΔR, ΔV, ΔH) by exact RCM inverse kinematics:

- lateral: A[:, :2]·dxy = −(e + A[:, 2]·dz), with A (2×3, px per mm) the image Jacobian of the tip,
  initialised by three productive probing moves (down, then towards the target along x and y) and
  refined by Broyden updates on every move;
- vertical: dz towards z_goal, the height where the fitted gap history g(z) (see
  :mod:`eyels.control.depth`, samples taken on the target ray only) reaches g_t, plus
  ``standoff_mm`` for a retinal target. The fit extrapolates below the ~13 px (at 512) where the
  shadow hides under the cannula, so a 0.10 mm standoff can be reached although it is never seen.

Safety, in priority order: (1) the retina guard — never below the fitted retina + ``min_clearance_mm``,
and never descend more than ``descent_frac`` of the certified height margin per frame, where the
certified height is gap / ``k_max`` (an upper bound on gap px per mm of height) while the shadow is
visible, and, before it was ever seen, d_exit / ``k_max`` with d_exit the distance from the tip to
the field-of-view rim along the light line (a shadow closer than that would be visible);
(2) no descent while low and still far from the target ray; (3) every step ≤ ``max_step_mm``.
A missing cannula holds (no blind motion) and aborts after ``lost_patience`` frames. Pixel
thresholds are given at 1024 px and scaled by :func:`eyels.control.base.scale_px`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from eyels.control import depth, jacobian, rcm
from eyels.control.base import check, config_from_mapping, scale_px
from eyels.control.command import Command
from eyels.perception.observation import Observation


@dataclass(frozen=True)
class ServoConfig:
    """``controller=servo`` settings: mm, px at 1024 px, frames."""

    standoff_mm: float = 0.10  # retinal targets: stop this far above the retina
    max_step_mm: float = 0.5  # bound on the tip displacement per frame
    probe_mm: float = 0.3  # length of each of the three probing moves
    descent_frac: float = 0.5  # descend at most this fraction of the certified height margin per frame
    k_max_px_per_mm: float = 120.0  # upper bound on d(gap)/d(height), px per mm at 1024 (safety prior)
    fov_radius_frac: float = 0.95  # image field-of-view circle radius / half frame
    occlusion_px: float = 34.0  # gaps below this may hide under the cannula (its radius ≈ 26 px at 1024)
    on_ray_px: float = 2.0  # tip error below which a gap sample feeds the depth fit
    tol_px: float = 0.25  # arrival: tip error (and gap error, floating targets seen to the end)
    tol_mm: float = 0.004  # arrival: |z − z_goal| and the goal's change over the last frame
    min_clearance_mm: float = 0.05  # retina guard: floor above the fitted retina
    retinal_px: float = 1.0  # hand-marked target and target shadow closer than this: a retinal target
    gap_noise_px: float = 0.05  # expected gap noise (px at 1024): how strongly the depth-fit prior holds
    pole_prior_mm: float = 10.0  # depth-fit prior: light height above the samples
    fit_weight_px: float = 10.0  # depth-fit weights 1/(|g − g_t| + this)², px at 1024
    low_mm: float = 1.5  # "low": certified/estimated height below this
    lateral_slack_mm: float = 0.15  # while low, no descent with a larger lateral error than this
    max_blind_descent_mm: float = 10.0  # total descent allowed before any shadow was ever seen
    max_samples: int = 48
    lost_patience: int = 5  # frames with no cannula before giving up

    def validate(self) -> "ServoConfig":
        check(0.0 <= self.standoff_mm <= 2.0, "controller.standoff_mm", self.standoff_mm, "[0, 2] mm")
        check(0.01 <= self.max_step_mm <= 2.0, "controller.max_step_mm", self.max_step_mm, "[0.01, 2] mm")
        check(0.01 <= self.probe_mm <= 1.0, "controller.probe_mm", self.probe_mm, "[0.01, 1] mm")
        check(0.05 <= self.descent_frac <= 0.95, "controller.descent_frac", self.descent_frac, "[0.05, 0.95]")
        check(1.0 <= self.k_max_px_per_mm <= 2000.0, "controller.k_max_px_per_mm", self.k_max_px_per_mm,
              "[1, 2000] px/mm at 1024 px")
        check(0.1 <= self.fov_radius_frac <= 1.5, "controller.fov_radius_frac", self.fov_radius_frac, "[0.1, 1.5]")
        for k in ("occlusion_px", "on_ray_px", "tol_px", "retinal_px", "fit_weight_px"):
            v = getattr(self, k)
            check(0.0 < v <= 200.0, f"controller.{k}", v, "(0, 200] px at 1024 px")
        check(0.0 <= self.gap_noise_px <= 20.0, "controller.gap_noise_px", self.gap_noise_px, "[0, 20] px")
        check(0.0 < self.tol_mm <= 0.5, "controller.tol_mm", self.tol_mm, "(0, 0.5] mm")
        check(0.0 <= self.min_clearance_mm < max(self.standoff_mm, 0.01) + 1e-12 or self.min_clearance_mm <= 0.05,
              "controller.min_clearance_mm", self.min_clearance_mm, "[0, standoff_mm)")
        check(1.0 <= self.pole_prior_mm <= 100.0, "controller.pole_prior_mm", self.pole_prior_mm, "[1, 100] mm")
        check(0.0 < self.low_mm <= 10.0, "controller.low_mm", self.low_mm, "(0, 10] mm")
        check(0.0 < self.lateral_slack_mm <= 5.0, "controller.lateral_slack_mm", self.lateral_slack_mm, "(0, 5] mm")
        check(0.0 < self.max_blind_descent_mm <= 20.0, "controller.max_blind_descent_mm",
              self.max_blind_descent_mm, "(0, 20] mm")
        check(4 <= self.max_samples <= 1000, "controller.max_samples", self.max_samples, "[4, 1000]")
        check(1 <= self.lost_patience <= 10_000, "controller.lost_patience", self.lost_patience, "[1, 10000] frames")
        return self


@dataclass(frozen=True)
class ServoMemory:
    """State between frames (tuples only, so it is hashable and safe to replay).

    ``A`` the tip's image Jacobian (2×3 row-major, px/mm) once probed; ``probes`` the probing moves
    so far as (dv, dpx); ``prev`` the last frame's (tip px, v mm); ``samples`` on-ray gap samples
    (z mm, gap px); ``last_gap`` the last visible gap (px) and the height it was seen at.
    """

    frame: int = 0
    A: tuple | None = None
    probes: tuple = ()
    prev: tuple | None = None
    samples: tuple = ()
    shadow_seen: bool = False
    last_gap: tuple | None = None
    blind_descent_mm: float = 0.0
    z_goal: float | None = None
    lost_frames: int = 0
    phase: str = "probe"
    log: dict = field(default_factory=dict, compare=False)


@dataclass(frozen=True)
class _Px:
    k_max: float
    occ: float
    on_ray: float
    tol: float
    retinal: float
    noise: float
    wfit: float
    fov: float


def _thresholds(cfg: ServoConfig, size: int) -> _Px:
    return _Px(scale_px(cfg.k_max_px_per_mm, size), scale_px(cfg.occlusion_px, size), scale_px(cfg.on_ray_px, size),
               scale_px(cfg.tol_px, size), scale_px(cfg.retinal_px, size), scale_px(cfg.gap_noise_px, size),
               scale_px(cfg.fit_weight_px, size), cfg.fov_radius_frac * size / 2.0)


def _unit(v: np.ndarray) -> np.ndarray | None:
    n = float(np.hypot(v[0], v[1]))
    return None if n < 1e-9 else v / n


def ray_exit_distance(p: np.ndarray, u: np.ndarray, center: float, radius: float) -> float:
    """Distance (px) from image point p along unit u to the circle (center, center) of ``radius``; 0 outside."""
    w = p - center
    b = float(w @ u)
    c = float(w @ w) - radius * radius
    if c >= 0.0:
        return 0.0
    return -b + math.sqrt(b * b - c)


def hidden_below_px(tip: np.ndarray, u: np.ndarray, trocar: np.ndarray, occ: float) -> float:
    """Largest gap (px) at which a shadow along u from the tip may still hide under the cannula.

    The tip cap hides gaps < ``occ``; if u points along the shaft (towards the trocar) the shaft hides
    it up to occ / sin(angle).
    """
    w = _unit(trocar - tip)
    if w is None:
        return occ
    cos = float(u @ w)
    if cos <= 0.0:
        return occ
    sin = math.sqrt(max(0.0, 1.0 - cos * cos))
    return occ if sin * 1e3 < occ else max(occ, occ / max(sin, 1e-3))


def _depth_fit(cfg: ServoConfig, th: _Px, samples: tuple, g_t: float) -> depth.GapFit | None:
    if len(samples) < 2:
        return None
    z = np.array([s[0] for s in samples])
    g = np.array([s[1] for s in samples])
    w = 1.0 / (np.abs(g - g_t) + th.wfit) ** 2
    return depth.fit_gap_height(z, g, w, pole_prior_mm=cfg.pole_prior_mm, noise_px=max(th.noise, 1e-6))


def decide(cfg: ServoConfig, obs: Observation, mem: ServoMemory) -> tuple[Command, ServoMemory]:
    """One frame of the servo controller (the pure function behind :class:`ServoController`)."""
    th = _thresholds(cfg, obs.size)
    mem = replace(mem, frame=mem.frame + 1)
    if obs.joints is None:
        return Command(abort="servo needs the robot's joint readings (obs.joints is None)", phase="lost"), mem
    if not obs.cannula_visible:
        n = mem.lost_frames + 1
        mem = replace(mem, lost_frames=n, prev=None)
        if n >= cfg.lost_patience:
            return Command(abort=f"cannula not visible for {n} frames", phase="lost"), mem
        return Command(phase="hold"), mem
    mem = replace(mem, lost_frames=0)
    joints = tuple(float(q) for q in obs.joints)
    v = rcm.tip_offset(joints)
    tip = np.asarray(obs.tip, dtype=float)
    target = np.asarray(obs.target, dtype=float)
    e = tip - target

    # --- image Jacobian: probes, then Broyden on every move
    A = None if mem.A is None else np.array(mem.A).reshape(2, 3)
    if mem.prev is not None:
        dpx = tip - np.asarray(mem.prev[0])
        dv = v - np.asarray(mem.prev[1])
        if A is None:
            mem = replace(mem, probes=mem.probes + ((tuple(dv), tuple(dpx)),))
        else:
            A = jacobian.broyden_update(A, dv, dpx, min_step=1e-3)
    if A is None and len(mem.probes) >= 3:
        try:
            A = jacobian.jacobian_from_moves([p[0] for p in mem.probes], [p[1] for p in mem.probes])
        except ValueError:
            A = None
            mem = replace(mem, probes=())
    if A is None:
        k = len(mem.probes)
        sx = 1.0 if e[0] < 0 else -1.0  # image column grows with +x, row with −y (DESIGN §2): a guess only
        sy = -1.0 if e[1] < 0 else 1.0
        dv = cfg.probe_mm * (np.array([0.0, 0.0, -1.0]), np.array([sx, 0.0, 0.0]), np.array([0.0, sy, 0.0]))[k % 3]
        mem = replace(mem, prev=(tuple(tip), tuple(v)), phase="probe",
                      blind_descent_mm=mem.blind_descent_mm + max(0.0, -float(dv[2])))
        return _command(joints, dv, "probe"), mem
    mem = replace(mem, A=tuple(A.ravel()))

    # --- the light line, the gaps, the depth samples
    light = np.asarray(obs.light_tip, dtype=float)
    ts = np.asarray(obs.target_shadow, dtype=float)
    u_t = _unit(target - light)
    u = _unit(tip - light)
    if u is None or u_t is None:
        return Command(abort="light tip coincides with the tip or the target in the image", phase="lost"), mem
    retinal = float(np.hypot(*(ts - target))) <= th.retinal
    g_t = 0.0 if retinal else float((ts - target) @ u_t)
    err = float(np.hypot(*e))
    z = float(v[2])
    gap = None
    if obs.shadow_visible:
        gap = float((np.asarray(obs.shadow_tip, dtype=float) - tip) @ u)
        mem = replace(mem, shadow_seen=True, last_gap=(gap, z))
        if err <= th.on_ray and gap > 0.0:
            samples = (mem.samples + ((z, gap),))[-cfg.max_samples:]
            mem = replace(mem, samples=samples)
    fit = _depth_fit(cfg, th, mem.samples, g_t)
    z_ret = fit.z_at(0.0) if fit is not None else None
    z_goal = None
    if fit is not None:
        z_goal = z_ret + cfg.standoff_mm if retinal else fit.z_at(g_t)
    hidden_max = hidden_below_px(tip, u, np.asarray(obs.trocar, dtype=float), th.occ)

    # --- certified height margin (mm) above whatever lies below the tip
    if gap is not None:
        h_cert = max(gap, 0.0) / th.k_max
        phase = "descend"
    elif not mem.shadow_seen:
        d_exit = ray_exit_distance(tip, u, (obs.size - 1) / 2.0, th.fov)
        h_cert = d_exit / th.k_max if d_exit > 2.0 * hidden_max else 0.0
        if mem.blind_descent_mm >= cfg.max_blind_descent_mm:
            h_cert = 0.0
        phase = "enable_shadow"
    else:
        last_gap, last_z = mem.last_gap
        g_pred = fit.gap_at(z) if fit is not None else last_gap
        if g_pred > 2.0 * hidden_max:  # it left the field of view (or one frame dropped): certify from the rim
            d_exit = ray_exit_distance(tip, u, (obs.size - 1) / 2.0, th.fov)
            h_cert = d_exit / th.k_max if d_exit > 2.0 * hidden_max else 0.0
            phase = "shadow_out"
        else:
            h_cert = 0.0  # under the cannula: only the fit may take it lower
            phase = "endgame"
    z_floor = z - h_cert
    if z_ret is not None and (fit.n >= 3 or gap is None):
        z_floor = z_ret + cfg.min_clearance_mm  # the fitted retina (exact heights from the joints)
    margin = z - z_floor

    # --- vertical step
    if z_goal is not None and err <= 4.0 * th.on_ray:
        dz = z_goal - z
        phase = "endgame" if gap is None else "approach"
    else:
        dz = -cfg.max_step_mm
    dz = max(dz, -cfg.descent_frac * max(margin, 0.0)) if dz < 0 else dz
    if z + dz < z_floor:  # the guard: has priority over everything
        dz = z_floor - z
        phase = "guard"
    dz = max(-cfg.max_step_mm, min(cfg.max_step_mm, dz))

    # --- lateral step that keeps (or brings) the tip on the target ray
    Axy, Az = A[:, :2], A[:, 2]
    try:
        dxy = np.linalg.solve(Axy, -(e + Az * dz))
    except np.linalg.LinAlgError:
        dxy = jacobian.damped_solve(Axy, -(e + Az * dz), damping=1e-3)
    lat = float(np.hypot(*dxy))
    h_est = margin if z_ret is None else z - z_ret
    if dz < 0 and h_est < cfg.low_mm and lat > cfg.lateral_slack_mm:
        dz = 0.0
        dxy = np.linalg.solve(Axy, -e) if abs(np.linalg.det(Axy)) > 1e-12 else dxy
        lat = float(np.hypot(*dxy))
        phase = "align_low"
    if mem.shadow_seen is False and dz < 0:
        mem = replace(mem, blind_descent_mm=mem.blind_descent_mm - dz)
    room = math.sqrt(max(cfg.max_step_mm**2 - dz * dz, 0.0))
    if lat > room:
        dxy = dxy * (room / lat)

    # --- arrival
    goal_stable = z_goal is not None and mem.z_goal is not None and abs(z_goal - mem.z_goal) <= cfg.tol_mm
    seen_to_end = (not retinal) and gap is not None
    if (z_goal is not None and err <= th.tol and abs(z - z_goal) <= cfg.tol_mm and goal_stable
            and (not seen_to_end or abs(gap - g_t) <= th.tol)):
        return Command(arrive=True, phase="arrive"), replace(mem, z_goal=z_goal, phase="arrive")
    dv = np.array([dxy[0], dxy[1], dz])
    mem = replace(mem, prev=(tuple(tip), tuple(v)), z_goal=z_goal, phase=phase)
    return _command(joints, dv, phase), mem


def _command(joints, dv: np.ndarray, phase: str) -> Command:
    dr, dp, dh = rcm.joint_step(joints, dv)
    return Command(d_r_mm=float(dr), d_polar_deg=float(dp), d_azimuth_deg=float(dh), phase=phase)


class ServoController:
    """The servo controller built from config (``controller/servo.yaml``)."""

    name = "servo"

    def __init__(self, cfg: ServoConfig | None = None):
        self.cfg = (cfg or ServoConfig()).validate()

    @classmethod
    def from_config(cls, mapping) -> "ServoController":
        return cls(config_from_mapping(ServoConfig, mapping))

    def init_memory(self, obs: Observation) -> ServoMemory:
        return ServoMemory()

    def decide(self, obs: Observation, memory: ServoMemory) -> tuple[Command, ServoMemory]:
        return decide(self.cfg, obs, memory)
