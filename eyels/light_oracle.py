"""The light probe's repositioning decided from the scene's 3-D truth (privileged; to be replaced).

:func:`reposition` moves the light step by step (``step_deg`` about its trocar, one frame a step; a trial that
does not improve is undone) by hill climbing on :func:`eyels.control.light.score` until it clears 1, subject to
placement constraints checked against the scene's truth (:func:`_feasible`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from eyels import geometry as g
from eyels.control.light import LightControlConfig, fov_px, probe_image_distance, score, signed_sine
from eyels.scene import LightProbe, Scene, SceneError
from eyels.sim.light_probe import aim_point, light_joints, moved_light
from eyels.sim.marks import hand_marks


@dataclass(frozen=True)
class LightMove:
    """The result of :func:`reposition`: the new scene, light frames spent, separability before/after."""

    scene: Scene
    steps: int
    before: float
    after: float


def _feasible(scene: Scene, light: LightProbe, cfg: LightControlConfig) -> tuple[bool, np.ndarray | None]:
    """Is the light placement allowed; and the target shadow's image point if so."""
    R = scene.eye_radius
    L = np.asarray(light.position, float)
    if np.linalg.norm(L) > R - cfg.margin_mm:
        return False, None
    rcm, tip = np.asarray(scene.rcm, float), np.asarray(scene.tip, float)
    if float(g.segment_points_distance(rcm, tip, L[None])[0]) < cfg.cannula_clearance_mm:
        return False, None
    s = replace(scene, light=light)
    marks = hand_marks(s)
    cam = scene.camera
    fov = fov_px(cfg, cam.size)
    ts = np.asarray(marks.target_shadow, float)
    if math.hypot(ts[0] - cam.center, ts[1] - cam.center) > fov:
        return False, None
    if cfg.probe_clear_px > 0.0 and probe_image_distance(marks.target, marks.light_tip, g.project(cam, np.asarray(
            light.trocar, float))) < cfg.probe_clear_px * g.px_scale(cam.size):
        return False, None
    t = np.asarray(scene.target.xyz, float)
    ts3 = t if scene.target.kind == "retinal" else g.shadow_point(L, t, R)
    cos_lit = math.cos(math.radians(max(light.half_angle_deg - cfg.lit_margin_deg, 1.0)))
    cs3 = g.shadow_point(L, tip, R)
    # the tip's shadow near arrival, and below the tip once it has descended to approach_mm above the
    # retina (a controller that descends until the shadow shows, the paper's enabling shadow, must see it)
    below = np.array([tip[0], tip[1], float(g.retina_z(tip[0], tip[1], R)) + cfg.approach_mm])
    checks = [ts3, cs3]
    for q in (t + np.array([0.0, 0.0, cfg.approach_mm]), below):
        sq = g.shadow_point(L, q, R)
        if q[2] < tip[2] or q is not below:
            if sq[0] ** 2 + sq[1] ** 2 > scene.visible_radius ** 2:
                return False, None
            checks.append(sq)
    for p in checks:  # these shadows must be lit (the cannula tip's only where it is visible)
        if p is cs3 and p[0] ** 2 + p[1] ** 2 > scene.visible_radius ** 2:
            continue
        v = p - L
        if float(v @ np.asarray(light.axis)) < cos_lit * float(np.linalg.norm(v)):
            return False, None
    return True, marks


def reposition(scene: Scene, tip_px, cfg: LightControlConfig, trocar_px=None) -> LightMove | None:
    """Move the light probe until the shadows separate at the cannula tip ``tip_px`` and at the target.

    A walk of the light probe about its trocar, watching the light tip's image (the light robot knows
    its joints, not the camera): first in azimuth (the light tip keeps its height), in the direction
    whose first step moves the light tip's image away from the cannula's image line (trocar → target)
    on the side it already leans to, then the other way, then in polar. Each frame is one
    ``step_deg`` step; a walk ends once :func:`separability` clears ``separable_sin`` at the target and
    ``separable_tip_sin`` at the tip (success), at a placement the constraints forbid (after
    ``walk_through_steps`` of them in a row), or once the score has fallen for 3 frames (past its best);
    the probe walks back before the next try (those frames count too). Returns None when no walk
    succeeds within ``max_steps`` frames. The walks score the ``approach_room_px`` too; when none then
    succeeds, they are walked again on separability alone (the frames of both count). The target shadow's
    separation and rim room (``start_shadow_sep_px``, ``start_rim_px``: :func:`make_room`'s) are not scored here.
    """
    cfg = replace(cfg, start_shadow_sep_px=0.0, start_rim_px=0.0)
    move, steps = _walk(scene, tip_px, cfg, trocar_px)
    if move is None and cfg.approach_room_px > 0.0:
        move, _ = _walk(scene, tip_px, replace(cfg, approach_room_px=0.0), trocar_px)
        if move is not None:
            move = replace(move, steps=steps + move.steps)
    return move


def make_room(scene: Scene, tip_px, cfg: LightControlConfig, trocar_px=None) -> LightMove | None:
    """Move the light probe until the approach room at the target reaches ``start_room_px``, a floating
    target's :func:`shadow_separation` ``start_shadow_sep_px`` and its :func:`shadow_rim_room` ``start_rim_px``
    (with the shadows still separable): :func:`reposition`'s walks scored on those, without their fallback on
    separability alone. None when no walk gets there within ``max_steps`` frames (the light then stays)."""
    if not cfg.start_moves:
        return None
    return _walk(scene, tip_px, replace(cfg, approach_room_px=cfg.start_room_px), trocar_px)[0]


def _walk(scene: Scene, tip_px, cfg: LightControlConfig, trocar_px) -> tuple[LightMove | None, int]:
    """:func:`reposition`'s walks under one scoring; the move (or None) and the light frames spent."""
    aim = aim_point(scene.light, scene.eye_radius)
    base = hand_marks(scene)
    trocar = np.asarray(trocar_px if trocar_px is not None else base.trocar, float)
    target = np.asarray(base.target, float)
    tip = np.asarray(tip_px, float)
    lp0 = np.asarray(base.light_tip, float)
    size = scene.camera.size
    before = score(tip, target, lp0, trocar, base.target_shadow, size, cfg)
    if before >= 1.0 and _feasible(scene, scene.light, cfg)[0]:
        return LightMove(scene, 0, float(before), float(before)), 0
    line = target - trocar
    nrm = np.array([-line[1], line[0]]) / max(float(np.hypot(*line)), 1e-9)  # unit normal of the cannula's line
    lean = signed_sine(tip, lp0, trocar) + signed_sine(target, lp0, trocar)
    want = nrm * (1.0 if float((lp0 - trocar) @ nrm) * (1.0 if lean >= 0 else -1.0) >= 0 else -1.0)
    pose0 = light_joints(scene.light)
    steps = 0
    for axis in ("azimuth", "polar"):
        def at(k: int) -> LightProbe:
            d = k * cfg.step_deg
            return moved_light(scene.light, g.step_pose(pose0, d_azimuth_deg=d if axis == "azimuth" else 0.0,
                                                        d_polar_deg=d if axis == "polar" else 0.0), aim)

        ok, marks = _feasible(scene, at(1), cfg)
        first = 1 if not ok or float((np.asarray(marks.light_tip) - lp0) @ want) >= 0 else -1
        for sgn in (first, -first):
            best, falling, k, forbidden = before, 0, 0, 0
            while steps < cfg.max_steps:
                k += 1
                steps += 1
                ok, marks = _feasible(scene, at(sgn * k), cfg)
                if not ok:
                    forbidden += 1
                    if forbidden > cfg.walk_through_steps:
                        break
                    continue
                forbidden = 0
                sc = score(tip, target, marks.light_tip, trocar, marks.target_shadow, size, cfg)
                if sc >= 1.0:
                    try:
                        new = replace(scene, light=at(sgn * k)).validated()
                    except SceneError:
                        break
                    return LightMove(new, steps, float(before), float(sc)), steps
                falling = falling + 1 if sc < best else 0
                best = max(best, sc)
                if falling >= 3:
                    break
            steps += k  # walk back to the start
            if steps >= cfg.max_steps:
                return None, steps
    return None, steps




def light_recover(controller, cmd, mem, env, perception, task, perc_rng, eyes):
    """After a controller's light request (``light_control=auto``: a degenerate light, or no approach room at the
    first frame): move the light probe, take the marks again and restart the controller. The placement is chosen
    from the environment's truth (:func:`reposition`, :func:`make_room`).

    Returns the controller's new memory, or None to let the abort stand (no request, no placement found, or —
    mid-approach — a controller that would descend blindly until a shadow shows while none is visible yet).
    """
    ask = controller.light_request(cmd, mem) if hasattr(controller, "light_request") else None
    if ask is None:
        return None
    lc = controller.cfg.light
    here = env.truth()
    tip = mem.last_tip if mem.last_tip is not None else g.project(here.camera, here.tip)
    move = (make_room if ask == "room" else reposition)(here, tip, lc, trocar_px=eyes.trocar)
    if move is None:
        # no walk makes room: the light stays and the episode goes on as it was (a degenerate light: it stops)
        return replace(mem, room_tried=True) if ask == "room" else None
    old_light = here.light
    env.set_light(move.scene.light)
    perception.reset(task, env.marks, perc_rng)
    obs = eyes(env.refresh())
    fresh = controller.init_memory(obs)
    if mem.frames > 1 and not obs.shadow_visible and controller.waits_for_shadow(fresh):
        # mid-approach (the tip may be low) and a controller that descends until the shadow shows
        # (the paper's enabling shadow): without a visible shadow now that descent is blind — stop instead
        env.set_light(old_light)
        perception.reset(task, env.marks, perc_rng)
        return None
    return replace(fresh, light_moves=mem.light_moves + 1, light_steps=mem.light_steps + move.steps,
                   rejections=mem.rejections)
