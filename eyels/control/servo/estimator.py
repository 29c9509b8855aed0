"""What the servo believes: its memory between frames, and each frame's estimate (:func:`estimate`).

From the Observation (tip, shadow tip, marks) and the joint readings alone it keeps the image Jacobians A (tip) and
B (shadow) — three probing moves each, then Broyden updates —, measures the keypoint noise σ (the residuals of the
tip's projective model), the robot's latency (frames until the first move shows) and actuation noise, collects the
light-ray samples and fits the ray's end (:mod:`eyels.control.servo.fit`): the goal, and, for a target the surgeon
stated retinal, the retina's floor. Above the noise floor the servo is *noisy*: the tip and A come from the tip's
model, the shadow and B from a locally weighted fit, the tolerances widen, and it holds still to average before a
sample. A frame that cannot show the last move yet (latency) is a still frame of the old pose: averaged in, held.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from eyels.contracts import Command, Observation
from eyels.control import depth, jacobian, projective, rcm
from eyels.control.base import scale_px
from eyels.control.servo.config import ServoConfig
from eyels.control.servo.fit import gap_floor, ray_fit, retinal_floor
from eyels.geometry import unit_2d


@dataclass(frozen=True)
class ServoMemory:
    """State between frames (tuples only: hashable, safe to replay). mm in the trocar frame of the joint readings,
    px of the frame. ``samples``: light-ray sample rows (:mod:`eyels.control.servo.fit`)."""

    retinal: bool = False  # the target's kind, as the surgeon stated it (the task spec)
    frame: int = 0
    A: tuple | None = None  # the tip's image Jacobian (2×3 row-major, px per mm)
    B: tuple | None = None  # the shadow's
    probes_a: tuple = ()  # probing moves so far: (dv, dpx)
    probes_b: tuple = ()
    probes_b_issued: int = 0
    prev: tuple | None = None  # the last frame's (tip px, shadow px or None, v mm, joints)
    prev_dv: tuple | None = None  # the joint steps (Δr, Δpolar, Δazimuth) commanded then
    tip_ref: tuple | None = None  # the last accepted (tip px, v mm): the innovation gate's reference ...
    sh_ref: tuple | None = None  # ... and the shadow tip's
    tip_rej: int = 0  # frames in a row the gate rejected the tip ...
    tip_jump: tuple | None = None  # ... the last rejected jump (px): jumps that agree are the eye's motion
    sh_rej: int = 0  # ... and the shadow tip
    eye: tuple = (0.0, 0.0)  # the eye's measured image motion since the marks were taken (px): taken off each keypoint
    samples: tuple = ()
    shadow_seen: bool = False
    near_end: bool = False  # the last visible frame was on the light ray close to the target
    last_gap: float | None = None  # the last visible tip–shadow gap (px)
    goal: tuple | None = None  # the extrapolated goal (mm)
    endgame_goal_z: float | None = None  # floating: the endgame's goal height, lowered by its shadow
    lost_frames: int = 0
    shadow_gone: int = 0  # frames since the shadow was last visible
    shadow_lost_frames: int = 0
    widen: int = 0
    idle_frames: int = 0
    retreats: int = 0  # retreats in a row without a new light-ray sample: since the sample ...
    retreat_ref: tuple | None = None  # ... retreat_ref
    stalled_frames: int = 0
    tip_samples: tuple = ()  # (v mm ×3, tip px ×2) of every frame: the tip's projective model
    sigma: float = 0.0  # the keypoint noise in use (px of the frame)
    sh_samples: tuple = ()  # noisy: (v mm ×3, shadow tip px ×2) of the recent frames with a shadow
    latency: int | None = None  # frames the first move took to show (None: no move yet)
    waits: int = 0
    wait_ref: tuple | None = None
    act_sq: float = 0.0  # Σ (relative deviation of an executed joint step)² ...
    act_n: int = 0  # ... over this many steps
    settle: int = 0  # still frames held in a row to average the noise
    guarded: int = 0  # slide frames the floor held since the last light-ray sample ...
    guard_ref: tuple | None = None  # ... that sample
    unsampled: int = 0  # frames with the shadow seen since the light-ray sample ...
    unsampled_ref: tuple | None = None  # ... unsampled_ref
    phase: str = "probe"


@dataclass(frozen=True)
class Estimate:
    """One frame's estimate: the features (px), the Jacobians, the light-line frame, the fit, goal and floor."""

    joints: tuple
    v: np.ndarray  # the tip's offset from the trocar (mm)
    tip_raw: np.ndarray
    sh_raw: np.ndarray | None
    tip: np.ndarray  # the tip (px; noisy: from its model)
    sh: np.ndarray | None  # the shadow tip (px; noisy: from its local fit)
    target: np.ndarray
    ts: np.ndarray
    light: np.ndarray
    A: np.ndarray | None
    B: np.ndarray | None
    u: np.ndarray | None  # the light line through the tip (from the light)
    u_t: np.ndarray | None  # ... through the target
    gap: float | None  # the tip–shadow gap along u (px)
    frame: tuple | None  # (c, m, p, k_z, k_d) of the light-line servo (:func:`plane_frame`)
    fit: depth.RayFit | None
    unc: float
    goal: np.ndarray | None
    floor: float  # retinal: never below (mm); floating: not far below the goal
    retina: float  # the retina's floor (mm; −inf: none): the shield's
    unc_bad: bool  # noisy: the end too uncertain to aim at or guard with
    on_ray: float  # the light-ray sample threshold (px)
    loose: float  # the on-ray threshold (px)
    across: float  # a sample's across-line bound (px)
    settle_px: float
    tol: float  # the arrival tolerance (px)
    sigma: float
    act: float
    noisy: bool
    careful: bool
    d_min: float  # the nearest sample's |d| (px)


def perp(u: np.ndarray) -> np.ndarray:
    return np.array([-u[1], u[0]])


def mat(t) -> np.ndarray | None:
    return None if t is None else np.array(t, dtype=float).reshape(2, 3)


def on_ray(e_sh: np.ndarray, u_t: np.ndarray, tight: float, loose: float) -> bool:
    """The shadow on the target shadow: along the light line within ``tight`` px, across it within ``loose`` (the
    across part is the keypoints' inconsistency once the tip is on the light line: it carries no depth)."""
    return abs(float(e_sh @ u_t)) <= tight and abs(float(e_sh @ perp(u_t))) <= loose


def plane_frame(A: np.ndarray, B: np.ndarray, u_t: np.ndarray):
    """Tip displacements (mm) for the light-line servo and the shadow's sensitivities: c along the camera ray per mm
    of height (the tip's image fixed); m / p horizontal, per px along / across the light line u_t; k_z = ∂f3/∂z along
    c and k_d = ∂f3/∂d along m (f3: the shadow's along-line error). None when k_z ≤ 0 (B not to be trusted)."""
    try:
        inv = np.linalg.inv(A[:, :2])
    except np.linalg.LinAlgError:
        return None
    c = np.array([*(-inv @ A[:, 2]), 1.0])
    m = np.array([*(inv @ u_t), 0.0])
    p = np.array([*(inv @ perp(u_t)), 0.0])
    k_z, k_d = float(u_t @ (B @ c)), float(u_t @ (B @ m))
    return None if k_z <= 1e-6 else (c, m, p, k_z, k_d)


def _shows(joints, ref, asked) -> bool:
    """Do ``joints`` show the step ``asked`` = (Δr, Δpolar, Δazimuth) taken from ``ref``, within half of it?"""
    dq = np.array([joints[0] - ref[0], joints[2] - ref[2], (joints[1] - ref[1] + 180.0) % 360.0 - 180.0])
    a = np.asarray(asked, dtype=float)
    return float(np.linalg.norm(dq - a)) <= 0.5 * float(np.linalg.norm(a)) + 1e-12


def _appended(samples: tuple, v, p, cap: int) -> tuple:
    return (samples + ((*map(float, v), float(p[0]), float(p[1])),))[-cap:]


def _broyden(J, dv, df, min_step: float, sigma: float, k: float) -> np.ndarray:
    """Broyden's update; with noise σ > 0 its gain is |J dv|² / (|J dv|² + k·2σ²) (small moves carry mostly noise)."""
    if sigma <= 0.0:
        return jacobian.broyden_update(J, dv, df, min_step=min_step)
    s2 = float((J @ dv) @ (J @ dv))
    return jacobian.broyden_update(J, dv, df, gain=s2 / (s2 + 2.0 * k * sigma * sigma + 1e-12), min_step=min_step)


def _measure_motion(cfg: ServoConfig, mem: ServoMemory, joints, v) -> ServoMemory:
    """The last move as executed: the stall count (a sizeable command on r or polar of which < 20 % was done) and
    the actuation noise (the executed steps' relative deviation from the commanded ones)."""
    asked = mem.prev_dv if mem.prev_dv is not None else (0.0, 0.0, 0.0)
    done = (joints[0] - mem.prev[3][0], joints[2] - mem.prev[3][2], (joints[1] - mem.prev[3][1] + 180.0) % 360.0 - 180.0)
    stalled = any(abs(a) > 1e-4 and d * a < 0.2 * a * a for a, d in ((asked[0], done[0]), (asked[1], done[1])))
    rel = [min(abs(d - a) / abs(a), 1.0) for a, d in zip(asked, done) if abs(a) > 1e-3]
    return replace(mem, stalled_frames=mem.stalled_frames + 1 if stalled else 0,
                   act_sq=mem.act_sq + sum(r * r for r in rel), act_n=mem.act_n + len(rel))


def estimate(cfg: ServoConfig, obs: Observation, mem: ServoMemory) -> tuple[ServoMemory, Estimate | Command]:
    """This frame's estimate, or an early verdict (a latency wait, a joint limit, no joint readings)."""
    if obs.joints is None:
        return mem, Command(abort="servo needs the robot's joint readings (obs.joints is None)", phase="lost")
    joints = tuple(float(q) for q in obs.joints)
    v = rcm.tip_offset(joints)
    tip_raw = np.asarray(obs.tip, dtype=float)
    sh_raw = np.asarray(obs.shadow_tip, dtype=float) if obs.shadow_visible else None
    # latency: a frame that cannot show the last move yet is a still frame of the old pose: average it in, hold
    moved = mem.prev is not None and mem.prev_dv is not None and any(q != 0.0 for q in mem.prev_dv)
    if moved and (mem.latency is None or mem.latency > 0):
        ref = mem.wait_ref if mem.wait_ref is not None else mem.prev[3]
        if not _shows(joints, ref, mem.prev_dv) and mem.waits < cfg.max_latency_frames:
            mem = _still_frame(cfg, mem, v, tip_raw, sh_raw)
            return replace(mem, waits=mem.waits + 1, lost_frames=0, wait_ref=joints), Command(phase="wait")
    if moved and mem.latency is None:
        mem = replace(mem, latency=mem.waits)
    mem = replace(mem, waits=0, wait_ref=None, lost_frames=0)
    # (armed once the tip's projective model has measured the keypoint noise on twice the frames it needs to fit: a
    # gate that assumed exact keypoints, or trusted a fit on as many frames as it has parameters, took noise for the
    # eye's motion)
    armed = len(mem.tip_samples) >= 2 * cfg.tip_model_min_n
    mem, tip_ok, sh_ok = _innovation_gate(cfg, mem, v, tip_raw, sh_raw, mat(mem.A) if armed else None,
                                          mat(mem.B) if armed else None, mem.sigma, obs.size)
    if not tip_ok:  # a tip that jumped off its track: no measurement this frame, no motion
        return mem, Command(phase="wait")
    if not sh_ok:
        sh_raw = None  # a shadow tip off its track: a dropout this frame (no step on it: it can lie far off)
    eye = np.asarray(mem.eye, dtype=float)
    tip_raw = tip_raw - eye
    sh_raw = None if sh_raw is None else sh_raw - eye
    mem = replace(mem, shadow_gone=0 if sh_raw is not None else mem.shadow_gone + 1)
    # keypoint noise: the tip's projective model gives σ (0 for exact keypoints), a denoised tip and A
    mem = replace(mem, tip_samples=_appended(mem.tip_samples, v, tip_raw, cfg.max_tip_samples))
    S = np.array(mem.tip_samples)
    fit_tip = projective.fit_projective(S[:, :3], S[:, 3:5]) if len(S) >= cfg.tip_model_min_n else None
    sigma = fit_tip.sigma_px if fit_tip is not None else 0.0
    noisy = sigma > scale_px(cfg.noise_floor_px, obs.size)
    model_ok = fit_tip is not None and fit_tip.span_mm * math.sqrt(fit_tip.n) >= cfg.tip_model_span_mm
    act = math.sqrt(mem.act_sq / mem.act_n) if mem.act_n >= 6 else 0.0
    careful = noisy or act > cfg.rough_frac
    mem = replace(mem, sigma=sigma)
    A, B = mat(mem.A), mat(mem.B)
    if mem.prev is not None:
        mem = _measure_motion(cfg, mem, joints, v)
        if mem.stalled_frames >= cfg.limit_patience:
            return mem, Command(abort=f"the robot did not follow {mem.stalled_frames} commands in a row "
                                      "(joint limit: target out of reach?)", phase="lost")
        dv_done, dpx = v - np.asarray(mem.prev[2]), tip_raw - np.asarray(mem.prev[0])
        if A is None:
            mem = replace(mem, probes_a=mem.probes_a + ((tuple(dv_done), tuple(dpx)),))
        else:
            if not (noisy and model_ok):
                A = _broyden(A, dv_done, dpx, cfg.broyden_min_step_mm, sigma if noisy else 0.0, cfg.broyden_noise_k)
            if sh_raw is not None and mem.prev[1] is not None:
                dsh = sh_raw - np.asarray(mem.prev[1])
                if B is None:
                    mem = replace(mem, probes_b=mem.probes_b + ((tuple(dv_done), tuple(dsh)),))
                elif not noisy:
                    B = jacobian.broyden_update(B, dv_done, dsh, min_step=cfg.broyden_min_step_mm)
    if noisy and model_ok and A is not None:
        A = fit_tip.jacobian(v)
    tip, sh, se_tip, se_sh = tip_raw, sh_raw, 0.0, 0.0
    if noisy:
        tip, se_tip = (fit_tip.predict(v), min(fit_tip.se(v), sigma)) if model_ok else (tip_raw, sigma)
        if sh_raw is not None:
            mem = replace(mem, sh_samples=_appended(mem.sh_samples, v, sh_raw, cfg.max_shadow_samples))
            est = _shadow_fit(cfg, mem, v, B, sigma, obs.size)
            if est is not None:
                sh, B_loc, se_sh = est
                B = B_loc if B is not None else None
            else:
                se_sh = sigma
    A, B, mem = _probed(mem, A, B)
    return _features(cfg, obs, mem, joints, v, tip_raw, sh_raw, tip, sh, A, B, fit_tip if model_ok else None,
                     sigma, se_tip, se_sh, act, noisy, careful)


def _innovation_gate(cfg: ServoConfig, mem: ServoMemory, v, tip_raw, sh_raw, A, B, sigma: float, size: int):
    """(memory, tip accepted, shadow accepted): each keypoint against its Jacobian's prediction from its last accepted
    frame, within ``innovation_px`` + ``innovation_frac`` × the predicted motion + ``noise_sigmas``·√2·σ (px). A
    one-frame jump (a segmenter's blob, a glint) must not become a light-ray sample; ``innovation_frames`` rejections
    in a row start a new track. The tip is rigid on measured joints: a jump of the tip that persists that long, the
    rejected jumps agreeing and a shadow in view jumping with it, is the eye moving under the microscope — added to
    ``mem.eye``, which every keypoint is then taken back by (keypoints in the frame of the marks, which the eye's motion
    left behind); a single frame's is noise or an outlier, and an outlier followed by a move the Jacobian predicted
    badly is no eye motion. No Jacobian yet: accepted. The references are in that frame."""
    def residual(z, J, ref):
        if z is None or J is None or ref is None:
            return None, 0.0
        dz = J @ (v - np.asarray(ref[1]))
        return z - np.asarray(ref[0]) - dz, scale_px(cfg.innovation_px, size) + cfg.innovation_frac * float(
            np.linalg.norm(dz)) + cfg.noise_sigmas * math.sqrt(2.0) * sigma

    eye = np.asarray(mem.eye, dtype=float)
    r_t, g_t = residual(tip_raw - eye, A, mem.tip_ref)
    r_s, g_s = residual(None if sh_raw is None else sh_raw - eye, B, mem.sh_ref)
    tip_ok = r_t is None or float(np.linalg.norm(r_t)) <= g_t
    sh_ok = r_s is None or float(np.linalg.norm(r_s - (0.0 if tip_ok else r_t))) <= g_s
    agree = not tip_ok and mem.tip_jump is not None and \
        float(np.linalg.norm(r_t - np.asarray(mem.tip_jump))) <= scale_px(cfg.innovation_px, size) + 3.0 * sigma \
        and (r_s is None or float(np.linalg.norm(r_s - r_t)) <= g_s)  # (a shadow in view moved with it)
    if not tip_ok and mem.tip_rej + 1 >= cfg.innovation_frames:
        # a new track; the eye moved only if the rejected jumps agree (an outlier, then a poorly predicted move, do not)
        eye, tip_ok = (eye + r_t if agree else eye), True
    elif not sh_ok and mem.sh_rej + 1 >= cfg.innovation_frames:
        sh_ok = True  # a new track of the shadow
    if not tip_ok:
        sh_ok = False  # (no frame without its tip)
    ref = lambda z, ok, old: old if z is None or not ok else (tuple(map(float, z - eye)), tuple(map(float, v)))
    mem = replace(mem, tip_ref=ref(tip_raw, tip_ok, mem.tip_ref), tip_rej=0 if tip_ok else mem.tip_rej + 1,
                  tip_jump=None if tip_ok or r_t is None else tuple(map(float, r_t)),
                  sh_ref=ref(sh_raw, sh_ok, mem.sh_ref),
                  sh_rej=0 if sh_ok or sh_raw is None else mem.sh_rej + 1, eye=tuple(map(float, eye)))
    return mem, tip_ok, sh_ok


def _probed(mem: ServoMemory, A, B):
    """The Jacobians from three probing moves each, once there are three (a failed fit keeps the last moves)."""
    if A is None and len(mem.probes_a) >= 3:
        try:
            A = jacobian.jacobian_from_moves([p[0] for p in mem.probes_a], [p[1] for p in mem.probes_a])
        except ValueError:
            mem = replace(mem, probes_a=())
    if B is None and len(mem.probes_b) >= 3:
        try:
            B = jacobian.jacobian_from_moves([p[0] for p in mem.probes_b], [p[1] for p in mem.probes_b])
        except ValueError:
            mem = replace(mem, probes_b=mem.probes_b[-6:])
    return A, B, replace(mem, A=None if A is None else tuple(A.ravel()), B=None if B is None else tuple(B.ravel()))


def _features(cfg, obs, mem, joints, v, tip_raw, sh_raw, tip, sh, A, B, fit_tip, sigma, se_tip, se_sh, act, noisy,
              careful) -> tuple[ServoMemory, Estimate | Command]:
    size = obs.size
    loose = scale_px(cfg.on_ray_px, size)
    samp = cfg.sample_px if noisy or not careful else cfg.rough_sample_px
    on_ray_px = min(loose, max(scale_px(samp, size), cfg.noise_sigmas * se_sh))
    tol = scale_px(cfg.tol_px, size)
    settle_px = loose
    if noisy:  # noise-aware tolerances: a few standard errors; within a few raw σ of a sample, hold still first
        settle_px = max(on_ray_px, cfg.noise_sigmas * sigma)
        tol = max(tol, cfg.noise_sigmas * max(se_tip, se_sh))
    target, ts = np.asarray(obs.target, dtype=float), np.asarray(obs.target_shadow, dtype=float)
    light = np.asarray(obs.light_tip, dtype=float)
    across = scale_px(cfg.retinal_across_px if mem.retinal else cfg.floating_across_px, size)
    u = unit_2d(tip - light) if A is not None else None
    u_t = unit_2d(target - light)
    if u_t is not None:  # the marks' own inconsistency: the target shadow's image lies on the light line when exact
        across += 1.5 * abs(float((ts - light) @ perp(u_t)))
    gap = None if sh is None or u is None else float((sh - tip) @ u)
    if sh is not None and u is not None:
        mem = replace(mem, shadow_seen=True, shadow_lost_frames=0)
    frame = None
    if A is not None and B is not None and u_t is not None:
        frame = plane_frame(A, B, u_t)
        if frame is None:  # the shadow's height sensitivity has the wrong sign: probe the shadow again
            B = None
            mem = replace(mem, B=None, probes_b=(), probes_b_issued=0)
    if sh is not None and frame is not None and u is not None and mem.phase != "endgame":
        if (noisy and on_ray(sh - ts, u_t, settle_px, across) and se_sh > cfg.settle_mm * frame[3]
                and mem.settle < cfg.settle_max_frames):
            # a light-ray sample is only as good as its shadow: hold still and average a few frames first
            mem = replace(mem, prev=(tuple(tip_raw), None if sh_raw is None else tuple(sh_raw), tuple(v), joints),
                          prev_dv=(0.0, 0.0, 0.0), settle=mem.settle + 1)
            return mem, Command(phase="settle")
        mem = _sample(cfg, mem, v, tip - target, sh - ts, u_t, frame, on_ray_px, across, se_tip, se_sh, gap)
    wfit = scale_px(cfg.fit_weight_px, size)
    fit, unc = ray_fit(cfg, wfit, mem.samples, careful, fit_tip, target)
    goal, floor = None, -math.inf
    unc_bad = careful and unc > cfg.noisy_max_unc_mm
    retina = -math.inf
    if fit is not None and fit.n >= 3 and not unc_bad:
        if mem.retinal:
            floor = retina = retinal_floor(cfg, wfit, mem.samples, careful, fit, unc, sigma,
                                           scale_px(cfg.two_fits_sigma_px, size), fit_tip, target)
        else:
            floor, retina = float(fit.end[2]) - cfg.standoff_mm, gap_floor(cfg, wfit, mem.samples)
    if fit is not None and not unc_bad:
        goal = fit.end + (np.array([0.0, 0.0, cfg.standoff_mm]) if mem.retinal else 0.0)
        if mem.retinal and goal[2] < floor + cfg.tol_mm:
            goal[2] = floor + cfg.tol_mm
        mem = replace(mem, goal=tuple(goal))
    d_min = min((abs(q[3]) for q in mem.samples), default=math.inf)
    return mem, Estimate(joints, v, tip_raw, sh_raw, tip, sh, target, ts, light, A, B, u, u_t, gap, frame, fit, unc,
                         goal, floor, retina, unc_bad, on_ray_px, loose, across, settle_px, tol, sigma, act, noisy,
                         careful, d_min)


def _sample(cfg, mem, v, e_tip, e_sh, u_t, frame, on_ray_px, across, se_tip, se_sh, gap) -> ServoMemory:
    """A light-ray sample when the shadow lies on the target shadow: the tip's position moved onto the light line
    (across it by f1 with p) and its offset along the camera ray that the shadow's along-line error f3 calls for
    (β·o with β = 1/k_z, refitted with the ray since B's estimate lags)."""
    c, m, p, k_z, k_d = frame
    if not on_ray(e_sh, u_t, on_ray_px, across):
        return mem
    f3, f1 = float(e_sh @ u_t), float(e_tip @ perp(u_t))
    P = v + p * (-f1)
    s_mm = math.hypot(se_sh / k_z * float(np.linalg.norm(c)), se_tip * float(np.linalg.norm(p)))
    row = (*P, float(e_tip @ u_t), *(c * f3), 1.0 / k_z, s_mm, se_tip, float(gap))
    return replace(mem, samples=(mem.samples + (row,))[-cfg.max_samples:])


def _still_frame(cfg: ServoConfig, mem: ServoMemory, v, tip_raw, sh_raw) -> ServoMemory:
    """A frame of the same pose as the last one (the robot's latency): one more sample of each keypoint."""
    mem = replace(mem, tip_samples=_appended(mem.tip_samples, v, tip_raw, cfg.max_tip_samples))
    if sh_raw is None:
        return mem
    return replace(mem, sh_samples=_appended(mem.sh_samples, v, sh_raw, cfg.max_shadow_samples))


def _shadow_fit(cfg: ServoConfig, mem: ServoMemory, v, B, sigma: float, size: int):
    """Noisy: the shadow tip at the current readings and its Jacobian from a locally weighted affine fit of the
    recent shadow samples; B regularises it."""
    S = np.array(mem.sh_samples)
    prior_std = cfg.shadow_prior_frac * float(np.sqrt(np.mean(B * B))) if B is not None else math.inf
    if B is None and len(S) < 4:
        return None
    return jacobian.local_affine_fit(S[:, :3], S[:, 3:5], v, sigma, scale_px(cfg.shadow_curvature_px, size), B,
                                     prior_std)
