"""Dataset generation: seeded scenes with widely varied cannula poses → images, class maps,
metadata, and COCO / YOLO-seg exports. ``generate(cfg)`` is what ``data_gen/generate.py`` runs.

Frame k draws its scene and its render noise from ``eyels.scene.episode_rng(seed, k)``, so any
frame can be regenerated alone, a rerun resumes where a killed one stopped, and the same seed gives
byte-identical files.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from eyels import geometry as g
from eyels.render import objects as ob
from eyels.scene import Scene, SceneConfig, SceneError, sample_scene


@dataclass
class PoseSampling:
    """How dataset frames vary the cannula pose (config group ``poses`` in ``configs/generate.yaml``).

    With probability ``p_start_pose`` a frame keeps the scene sampler's start pose (its shadow is
    often outside the visible range); otherwise the tip is drawn inside the visible range at a
    clearance above the retina in ``clearance_mm`` (skewed towards the retina by ``clearance_skew``),
    and — except with probability ``p_free_shadow`` — so that the tip's shadow falls on the visible
    retina inside the light cone.
    """

    p_start_pose: float = 0.12
    p_free_shadow: float = 0.12
    tip_radius_mm: float = 5.2
    clearance_mm: tuple[float, float] = (0.08, 5.0)
    clearance_skew: float = 1.4
    min_light_distance_mm: float = 1.5
    min_shaft_clearance_mm: float = 0.05
    max_tries: int = 200

    def validate(self) -> "PoseSampling":
        lo, hi = self.clearance_mm
        for name in ("p_start_pose", "p_free_shadow"):
            v = getattr(self, name)
            if not (0.0 <= v <= 1.0):
                raise SceneError(f"poses.{name} = {v!r} is out of range: [0, 1]")
        if not (0.0 < self.tip_radius_mm <= g.VISIBLE_RADIUS_MM + 2):
            raise SceneError(f"poses.tip_radius_mm = {self.tip_radius_mm!r} is out of range: (0, 8] mm")
        if not (0.0 <= lo <= hi < 10.0):
            raise SceneError(f"poses.clearance_mm = {list(self.clearance_mm)!r} is out of range: 0 ≤ lo ≤ hi < 10 mm")
        if self.clearance_skew <= 0:
            raise SceneError(f"poses.clearance_skew = {self.clearance_skew!r} is out of range: > 0")
        return self


def pose_sampling_from(cfg) -> PoseSampling:
    if cfg is None:
        return PoseSampling().validate()
    d = dict(cfg)
    known = {f.name for f in fields(PoseSampling)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise SceneError(f"unknown poses config key(s) {unknown}; allowed: {sorted(known)}")
    if "clearance_mm" in d:
        d["clearance_mm"] = tuple(float(v) for v in d["clearance_mm"])
    return PoseSampling(**d).validate()


def sample_frame_scene(rng: np.random.Generator, scene_cfg: SceneConfig, poses: PoseSampling | None = None,
                       texture_seed: int | None = None) -> Scene:
    """A dataset scene: ``sample_scene`` (light, trocar, Table II target) with a widely varied pose."""
    poses = poses or PoseSampling()
    sc = sample_scene(rng, scene_cfg, texture_seed=texture_seed)
    if rng.random() < poses.p_start_pose:
        return sc
    rcm = np.asarray(sc.rcm, float)
    L = sc.L
    lo, hi = poses.clearance_mm
    need_shadow = rng.random() >= poses.p_free_shadow
    lim = sc.visible_radius - 0.2
    for _ in range(poses.max_tries):
        rr = poses.tip_radius_mm * math.sqrt(rng.random())
        ang = rng.uniform(0.0, 2.0 * math.pi)
        x, y = rr * math.cos(ang), rr * math.sin(ang)
        clr = lo + (hi - lo) * rng.random() ** poses.clearance_skew
        tip = np.array([x, y, float(g.retina_z(x, y)) + clr])
        if np.linalg.norm(tip) >= g.EYE_RADIUS_MM - 0.05 or np.linalg.norm(tip - L) < poses.min_light_distance_mm:
            continue
        if g.shaft_clearance(rcm, tip) < poses.min_shaft_clearance_mm:
            continue
        # the shaft must not pass through the light probe's tip
        if g.segment_points_distance(rcm, tip, L[None])[0] < g.CANNULA_RADIUS_MM + 0.5:
            continue
        if need_shadow:
            s = g.shadow_point(L, tip)
            if s[2] >= 0 or s[0] ** 2 + s[1] ** 2 > lim**2 or not ob.in_cone(sc, s):
                continue
        return sc.with_pose(g.pose_from_tip(rcm, tip)).validated()
    return sc
