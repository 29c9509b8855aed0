"""The light probe as a second simulated RCM instrument, and the degenerate-light test scenes (paper Fig. 9).

The light probe's tip ``scene.light.position`` pivots about its own trocar ``scene.light.trocar`` with the
cannula's RCM kinematics (joints r mm, azimuth deg, polar deg; :func:`eyels.geometry.pose_from_tip`). Its beam
stays aimed at a fixed retina point (where the original axis met the retina), so it keeps lighting the visible
retina.

:func:`degenerate_scene` builds the test cases: the light moved into the vertical plane of the cannula's approach
(trocar → target), ``ahead`` of the target (its shadow falls back under the shaft) or ``behind`` it over the shaft
(the shadow falls along the shaft's line: p_esp ill-defined).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from eyels import geometry as g
from eyels.scene import LightProbe, Scene, SceneConfig, SceneError, episode_rng, sample_scene, sphere_point


def aim_point(light: LightProbe, radius: float = g.EYE_RADIUS_MM) -> np.ndarray:
    """Where the light's beam axis meets the retina (mm): the point its re-aimed beam keeps lighting."""
    L, ax = np.asarray(light.position, float), np.asarray(light.axis, float)
    t = g.ray_sphere(L, ax, radius)[1]
    return L + float(t) * ax


def light_joints(light: LightProbe) -> g.Pose:
    """The light probe's RCM joints (r, azimuth, polar) about its own trocar."""
    return g.pose_from_tip(np.asarray(light.trocar, float), np.asarray(light.position, float))


def moved_light(light: LightProbe, pose: g.Pose, aim: np.ndarray) -> LightProbe:
    """The light probe at joints ``pose`` about its trocar, its beam re-aimed at ``aim`` (mm)."""
    L = g.tip_position(np.asarray(light.trocar, float), pose)
    axis = np.asarray(aim, float) - L
    axis = axis / np.linalg.norm(axis)
    return LightProbe(tuple(float(v) for v in L), tuple(light.trocar), tuple(float(v) for v in axis),
                      light.half_angle_deg)


def degenerate_scene(scene: Scene, kind: str = "ahead", distance_mm: float = 3.0, z_mm: float = -1.0,
                     height_mm: float = 3.0) -> Scene:
    """``scene`` with its light moved into the vertical plane of the cannula's approach (Fig. 9).

    ``ahead``: ``distance_mm`` beyond the target (seen from the trocar), at height ``z_mm`` (the
    default light's; the shadow falls back under the shaft). ``behind``: ``distance_mm`` short of the
    target towards the trocar, ``height_mm`` above the straight trocar–target line there (the shadow
    falls ahead along the shaft's line). The light's trocar is the sphere point at the light's azimuth,
    elevation 30°; its beam aims at the target's shadow (so it stays lit). Raises SceneError if the
    light or the target's shadow does not fit.
    """
    if kind not in ("ahead", "behind"):
        raise ValueError(f"degenerate_scene: kind = {kind!r}; allowed 'ahead', 'behind'")
    R = scene.eye_radius
    rcm, t = np.asarray(scene.rcm, float), np.asarray(scene.target.xyz, float)
    u = t[:2] - rcm[:2]
    u = u / np.linalg.norm(u)
    if kind == "ahead":
        xy = t[:2] + distance_mm * u
        z = z_mm
    else:
        xy = t[:2] - distance_mm * u
        s = float(np.linalg.norm(xy - rcm[:2]) / np.linalg.norm(t[:2] - rcm[:2]))
        z = rcm[2] + s * (t[2] - rcm[2]) + height_mm  # above the straight trocar → target line
    L = np.array([xy[0], xy[1], z])
    n = float(np.linalg.norm(L))
    if n > R - 1.5:
        L *= (R - 1.5) / n
    ts = t if scene.target.kind == "retinal" else g.shadow_point(L, t, R)
    axis = ts - L
    axis /= np.linalg.norm(axis)
    trocar = sphere_point(math.degrees(math.atan2(L[1], L[0])), 30.0, R)
    light = LightProbe(tuple(float(v) for v in L), tuple(float(v) for v in trocar), tuple(float(v) for v in axis),
                       scene.light.half_angle_deg)
    new = replace(scene, light=light).validated()
    if scene.target.kind == "floating" and np.hypot(*ts[:2]) > scene.visible_radius - 0.3:
        raise SceneError(f"degenerate_scene: the target's shadow {ts.round(2).tolist()} leaves the visible range")
    return new


def degenerate_set(n: int, seed: int = 1926, kinds=("ahead", "behind")) -> list[tuple[int, str, Scene]]:
    """(episode, kind, scene): benchmark scenes 0, 1, ... turned degenerate, alternating ``kinds``;
    scenes whose degenerate version does not fit are skipped (the next episode is taken)."""
    cfg = SceneConfig()
    out, k = [], 0
    while len(out) < n and k < 50 * n + 100:
        base = sample_scene(episode_rng(seed, k), cfg)
        kind = kinds[len(out) % len(kinds)]
        try:
            out.append((k, kind, degenerate_scene(base, kind)))
        except SceneError:
            pass
        k += 1
    return out


