"""The servo's control laws, one per phase: a tip displacement (mm, trocar frame) planned within the shield's limits,
turned into joint steps by exact RCM inverse kinematics (:func:`move`).

The primary task drives the shadow onto the target's shadow (e_sh → 0 puts the tip on the light ray through the
target); the secondary slides the tip along that ray until its image meets the target (:func:`slide`). Before the
shadow shows, the tip descends towards a waypoint on the ray's image (:func:`search`); where the shadow hides near
the ray's end, the tip descends on the joint readings to the extrapolated goal (:func:`endgame`).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from eyels.contracts import Command, Observation
from eyels.control import jacobian, rcm
from eyels.control.base import scale_px
from eyels.control.servo.config import ServoConfig
from eyels.control.servo.estimator import Estimate, ServoMemory, mat, on_ray, perp
from eyels.control.shield import Limits, bound

#: the image directions of the tip probes: down, then towards the target along x and y (a first guess)
PROBE_AXES = (np.array([0.0, 0.0, -1.0]), np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))


def lateral(A: np.ndarray, e_tip: np.ndarray, dz: float) -> np.ndarray:
    """Horizontal tip displacement (mm) that puts the tip's image on the target after a vertical dz."""
    rhs = -(e_tip + A[:, 2] * dz)
    try:
        return np.linalg.solve(A[:, :2], rhs)
    except np.linalg.LinAlgError:
        return jacobian.damped_solve(A[:, :2], rhs, damping=1e-3)


def move(mem: ServoMemory, est: Estimate, dv: np.ndarray, phase: str) -> tuple[Command, ServoMemory]:
    """The joint steps that move the tip by ``dv``, remembered for the next frame's Jacobian update."""
    dr, dp, dh = rcm.joint_step(est.joints, dv)
    mem = replace(mem, prev=(tuple(est.tip_raw), None if est.sh_raw is None else tuple(est.sh_raw), tuple(est.v),
                             tuple(est.joints)), prev_dv=(float(dr), float(dp), float(dh)), phase=phase, settle=0)
    return Command(d_r_mm=float(dr), d_polar_deg=float(dp), d_azimuth_deg=float(dh), phase=phase), mem


def waypoint_reach(cfg: ServoConfig, size: int, target: np.ndarray, light: np.ndarray) -> float:
    """Image distance (px) from the target, towards the light, at which the light ray is acquired."""
    dist = float(np.hypot(*(light - target)))
    return min(max(cfg.waypoint_frac * dist, scale_px(cfg.waypoint_min_px, size)), cfg.waypoint_max_frac * dist)


def probe(cfg: ServoConfig, obs: Observation, mem: ServoMemory, est: Estimate, lim: Limits):
    """The tip's Jacobian: three probing moves (down when the shield allows it, else up; then towards the target
    along x and y)."""
    e_tip = est.tip - est.target
    signs = np.array([1.0 if lim.max_down >= cfg.probe_mm else -1.0, 1.0 if e_tip[0] < 0 else -1.0,
                      -1.0 if e_tip[1] < 0 else 1.0])
    k = len(mem.probes_a) % 3
    return move(mem, est, cfg.probe_mm * signs[k] * PROBE_AXES[k], "probe")


def probe_axis(moves: tuple, k: int, probe_mm: float) -> int:
    """The next shadow probe's axis (0: z, 1: x, 2: y): the first that no recorded move (dv, dpx) covers by half a
    probe, else ``k`` mod 3 — a probe that lost the shadow is not repeated as it was."""
    covered = [any(abs(m[0][(2, 0, 1)[a]]) >= 0.5 * probe_mm for m in moves) for a in range(3)]
    return next((a for a in range(3) if not covered[a]), k % 3)


def probe_shadow(cfg: ServoConfig, obs: Observation, mem: ServoMemory, est: Estimate, lim: Limits):
    """The shadow's Jacobian: three probing moves (down when the certificate allows it, else up; x; y)."""
    k = mem.probes_b_issued
    if k >= 9:
        return Command(abort="could not probe the cannula shadow's image Jacobian (it leaves the view)",
                       phase="lost"), mem
    e_tip = est.tip - est.target
    down = lim.max_down > cfg.shadow_probe_mm
    dirs = (np.array([0.0, 0.0, -1.0 if down else 1.0]), np.array([1.0 if e_tip[0] < 0 else -1.0, 0.0, 0.0]),
            np.array([0.0, -1.0 if e_tip[1] < 0 else 1.0, 0.0]))
    axis = probe_axis(mem.probes_b, k, cfg.shadow_probe_mm)
    step = cfg.shadow_probe_mm * dirs[axis] * (1.0 if axis == 0 or (k // 3) % 2 == 0 else -1.0)
    return move(replace(mem, probes_b_issued=k + 1), est, step, "probe_shadow")


def search(cfg: ServoConfig, obs: Observation, mem: ServoMemory, est: Estimate, lim: Limits):
    """No shadow (not yet, or lost mid-approach): descend within the certificate towards the image of a point on the
    light ray above the target (``waypoint_frac`` of the way to the light), where the shadow sweeps onto the target's."""
    dz = -min(lim.max_step, lim.max_down)
    to_light = est.light - est.target
    reach = waypoint_reach(cfg, obs.size, est.target, est.light) / max(float(np.hypot(*to_light)), 1e-9)
    dxy = lateral(est.A, est.tip - (est.target + to_light * reach), dz)
    dv = bound(np.array([dxy[0], dxy[1], dz]), lim.max_step)
    idle = mem.idle_frames + 1 if float(np.linalg.norm(dv)) < 1e-3 else 0
    mem = replace(mem, idle_frames=idle)
    if idle >= cfg.shadow_patience // 3:
        return Command(abort="no cannula shadow and no certified way down: a shadow here could hide under the "
                             "cannula shaft (degenerate light)", phase="lost"), mem
    return move(mem, est, dv, "enable_shadow" if not mem.shadow_seen else "shadow_lost")


def retreat(cfg: ServoConfig, obs: Observation, mem: ServoMemory, est: Estimate, lim: Limits):
    """The shadow hides under the cannula (the tip is low): rise along the camera ray (the tip's image still), its
    sideways part at most ``retreat_lateral_frac`` of the rise (the camera ray is near vertical)."""
    rise = 0.5 * lim.max_step
    dxy = bound(lateral(est.A, np.zeros(2), rise), cfg.retreat_lateral_frac * rise) if cfg.retreat_lateral_frac \
        else lateral(est.A, np.zeros(2), rise)
    return move(mem, est, np.array([dxy[0], dxy[1], rise]), "retreat")


def widen(cfg: ServoConfig, obs: Observation, mem: ServoMemory, est: Estimate, lim: Limits):
    """Back up the fitted ray to (1 + ``widen_ratio``) × the closest sample's distance, never above the highest
    sample (steep rays: a few px of d are mm of height), for samples spanning more of the way."""
    back = est.fit.at(-(1.0 + cfg.widen_ratio) * est.d_min)
    if back[2] > max(q[2] for q in mem.samples):
        back = est.fit.at(-max(float(np.abs(np.array(mem.samples)[:, 3]).max()), est.d_min))
    return move(mem, est, bound(back - est.v, lim.max_step), "widen")


def slide(cfg: ServoConfig, obs: Observation, mem: ServoMemory, est: Estimate, lim: Limits):
    """The two-task servo along the light ray: the shadow onto the target shadow, the tip along the ray (at most
    ``slide_frac`` of the remaining image distance per frame, so the ray is sampled densely near its end)."""
    c, m, p, k_z, k_d = est.frame
    e_tip, e_sh = est.tip - est.target, est.sh - est.ts
    f3, f1, d = float(e_sh @ est.u_t), float(e_tip @ perp(est.u_t)), float(e_tip @ est.u_t)
    is_on_ray = on_ray(e_sh, est.u_t, est.on_ray, est.across)
    close = est.gap <= 3.0 * scale_px(cfg.occlusion_px, obs.size) or not mem.retinal
    mem = replace(mem, near_end=float(np.hypot(*e_sh)) <= max(est.loose, est.across) and close, last_gap=est.gap)
    z_top = max((q[2] for q in mem.samples), default=-math.inf)
    widening = mem.phase == "widen" and abs(d) < (1.0 + cfg.widen_ratio) * est.d_min and est.v[2] < z_top
    if widening:
        dd = 0.5 * d if is_on_ray else 0.0  # back up the ray to twice the distance, sampling on the way
    elif is_on_ray:
        dd = -cfg.slide_frac * d
    elif not mem.samples:  # acquiring the ray: hold the tip's image at the waypoint's distance along the line
        dd = -waypoint_reach(cfg, obs.size, est.target, est.light) - d
    else:
        dd = 0.0  # knocked off the ray mid-slide: back onto it where we are
    if est.floor > -math.inf and mem.retinal and is_on_ray and est.v[2] - est.floor < 0.02:
        return endgame(cfg, obs, replace(mem, phase="endgame"), est, lim)  # the floor reached before the shadow hid
    floor = est.floor
    if not mem.retinal and floor > -math.inf:
        # a floating target's floor (the fit's end less the standoff: no need to go below the goal) that the shadow
        # keeps asking to pass: the fit is wrong, not the image; set aside until the next sample
        last = mem.samples[-1] if mem.samples else None
        if last != mem.guard_ref:
            mem = replace(mem, guarded=0, guard_ref=last)
        if mem.guarded >= cfg.guard_patience:
            floor = -math.inf
    max_down = lim.max_down if floor == -math.inf else min(lim.max_down, lim.descent_frac * max(est.v[2] - floor, 0.0))
    dzc = -(f3 + k_d * dd) / k_z  # height change along the camera ray that keeps the shadow on target
    if dzc < -max_down:
        dd_lim = (max_down * k_z - f3) / k_d if abs(k_d) > 1e-9 else 0.0
        dd = dd_lim if dd_lim * dd > 0.0 and abs(dd_lim) < abs(dd) else 0.0
        dzc = max(-(f3 + k_d * dd) / k_z, -max_down)
    dv = bound(m * dd + p * (-cfg.gain * f1) + c * dzc, lim.max_step)
    if not mem.retinal and floor > -math.inf and est.v[2] + dv[2] < floor:
        dv[2] = floor - est.v[2]  # (a retinal target's floor is the shield's)
        mem = replace(mem, guarded=mem.guarded + 1)
    return move(mem, est, dv, "widen" if widening else "slide")


def shadow_lowered_goal(cfg: ServoConfig, obs: Observation, mem: ServoMemory, est: Estimate) -> ServoMemory:
    """A floating target's endgame goal lowered where its shadow says the tip is still above it: the tip's image on
    the target and its shadow's full cap seen ``endgame_shadow_px`` or more beyond the target shadow along the light
    line put the tip f3 / k_z above the target along the camera ray. Kept for the rest of the endgame (the shadow
    hides again by the target shadow); never raised (a shadow short of the target's is more often the net's cap
    merged with the target shadow than a low tip)."""
    if (est.sh is not None and est.frame is not None and float(np.hypot(*(est.tip - est.target))) <= est.loose
            and not obs.shadow_stub and cfg.endgame_shadow_px > 0.0):
        e_sh = est.sh - est.ts
        f3 = float(e_sh @ est.u_t)
        z_new = float(est.v[2]) - f3 / est.frame[3]
        if (f3 >= scale_px(cfg.endgame_shadow_px, obs.size) and z_new < float(est.goal[2])
                and on_ray(e_sh, est.u_t, math.inf, est.across)):
            mem = replace(mem, endgame_goal_z=z_new)
    if mem.endgame_goal_z is not None:
        mem = replace(mem, goal=(float(est.goal[0]), float(est.goal[1]), mem.endgame_goal_z))
    return mem


def endgame(cfg: ServoConfig, obs: Observation, mem: ServoMemory, est: Estimate, lim: Limits):
    """Descend on the joint readings to the extrapolated goal while the tip's image stays on the target."""
    if est.unc_bad:  # (never descend on an end that cannot be certified)
        sin = getattr(est.fit, "sin_cross", None) if est.fit is not None else None
        why = "" if sin is None or sin >= cfg.parallel_sin else (
            f"degenerate light: the light ray meets the microscope's view ray at {math.degrees(math.asin(sin)):.1f}°; ")
        return Command(abort=f"{why}the light ray's end is too uncertain (±{est.unc:.2f} mm after {mem.widen} passes; "
                             f"keypoint σ = {est.sigma:.1f} px, actuation noise {est.act:.2f})", phase="lost"), mem
    if not mem.retinal:
        mem = shadow_lowered_goal(cfg, obs, mem, est)
    goal = np.array(mem.goal)
    v = est.v
    floor = est.floor if mem.retinal else float(goal[2]) - 0.5 * cfg.standoff_mm - cfg.tol_mm
    dz = float(goal[2]) - v[2]
    if dz < 0:
        dz = max(dz, -min(lim.max_down, lim.descent_frac * max(v[2] - floor, 0.0)))
    dz = max(-lim.max_step, min(lim.max_step, dz))
    if v[2] + dz < floor:
        dz = floor - v[2]
    e_tip = est.tip - est.target
    if float(np.hypot(*e_tip)) <= est.tol:
        e_tip = np.zeros(2)  # inside the (noise-aware) tolerance: no lateral dithering
    dxy = lateral(est.A, e_tip, dz)
    if dz < 0 and v[2] - float(goal[2]) < cfg.low_mm and float(np.hypot(*dxy)) > cfg.lateral_slack_mm:
        dz = 0.0
        dxy = lateral(est.A, e_tip, 0.0)
    if float(np.hypot(*e_tip)) <= est.tol and abs(v[2] - float(goal[2])) <= cfg.tol_mm:
        return Command(arrive=True, phase="arrive"), replace(mem, phase="arrive")
    return move(mem, est, bound(np.array([dxy[0], dxy[1], dz]), lim.max_step), "endgame")


def arrive(cfg, obs, mem, est, lim):
    return Command(arrive=True, phase="arrive"), replace(mem, phase="arrive")


def hold(cfg, obs, mem, est, lim):
    """Perhaps one dropped frame: wait for the shadow, no motion."""
    return Command(phase="hold"), replace(mem, prev=None, prev_dv=None)
