"""The surgeon's hand marks, simulated: target, target shadow, light-probe tip and trocar.

These points are static during an episode, so they are marked once at its start (and again after the light
probe moves). In simulation they are the exact projections of the scene's points, optionally with a marking
error; everything else a controller sees comes from perception.
"""

from __future__ import annotations

import numpy as np

from eyels import geometry as g
from eyels.contracts import HandMarks
from eyels.scene import Scene


def hand_marks(scene: Scene, rng: np.random.Generator | None = None, error_px: float = 0.0) -> HandMarks:
    """Exact projections of the static points, plus isotropic Gaussian marking error ``error_px`` (px)."""
    cam = scene.camera
    t = np.asarray(scene.target.xyz, float)
    ts = t if scene.target.kind == "retinal" else g.shadow_point(scene.L, t, scene.eye_radius)
    pts = g.project(cam, np.stack([t, ts, scene.L, np.asarray(scene.rcm, float)]))
    if error_px > 0:
        if rng is None:
            raise ValueError("hand_marks: error_px > 0 needs an rng")
        pts = pts + rng.normal(0.0, error_px, pts.shape)
        if scene.target.kind == "retinal":
            pts[1] = pts[0]  # a retinal target is one mark: its shadow is the target itself
    return HandMarks(*pts, light_trocar=g.project(cam, np.asarray(scene.light.trocar, float)))
