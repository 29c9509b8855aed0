"""Test helpers: the oracle's view of a scene held by the test itself (no environment)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from eyels import geometry as g
from eyels.contracts import TargetKind, TaskSpec, View
from eyels.render import Renderer, render_config_from
from eyels.sim.marks import hand_marks
from eyels.sim.oracle import observe_scene


class SceneOracle:
    """The oracle perception of whatever scene a test passes (the marks taken at ``reset``, or again for a new
    scene's light, target or trocar)."""

    def __init__(self, mark_error_px: float = 0.0, **oracle_kw):
        self.mark_error_px, self.kw = float(mark_error_px), oracle_kw
        self._key = self.marks = None
        self.trocar = None

    def reset(self, scene, rng: np.random.Generator | None = None) -> None:
        self.marks = hand_marks(scene, rng if self.mark_error_px > 0 else None, self.mark_error_px)
        self._key = (scene.camera, scene.light, scene.rcm, scene.target)

    def set_trocar(self, px) -> None:
        self.trocar = np.asarray(px, float)

    def observe(self, scene, rng=None, joints=None):
        if self._key != (scene.camera, scene.light, scene.rcm, scene.target):
            self.reset(scene, rng)
        marks = self.marks
        if self.trocar is not None:
            marks = replace(marks, trocar=self.trocar)
        return observe_scene(scene, marks, joints, **self.kw)


def task_of(scene) -> TaskSpec:
    """The task spec an environment would state for ``scene``."""
    cam = scene.camera
    return TaskSpec(TargetKind(scene.target.kind), View(int(cam.size), (float(cam.center), float(cam.center)),
                                                        float(g.fov_radius_px(cam, scene.visible_radius,
                                                                              scene.eye_radius))))


class SceneLearned:
    """A learned perception fed frames the test renders of its own scenes (the old scene-in API, for tests)."""

    def __init__(self, inner, render_cfg=None):
        self.inner = inner
        self.renderer = Renderer(render_config_from(render_cfg))
        self._key = self.marks = None
        self.trocar = None

    def __getattr__(self, name):
        if name in ("inner", "renderer"):
            raise AttributeError(name)
        return getattr(self.inner, name)

    def reset(self, scene, rng=None, mark_error_px: float = 0.0) -> None:
        self.marks = hand_marks(scene, rng if mark_error_px > 0 else None, mark_error_px)
        self._key = (scene.camera, scene.light, scene.rcm, scene.target)
        self.inner.reset(task_of(scene), self.marks)

    def set_trocar(self, px) -> None:
        self.trocar = np.asarray(px, float)

    def observe(self, scene, rng, joints=None):
        if self._key != (scene.camera, scene.light, scene.rcm, scene.target):
            self.reset(scene, rng)
        frame = self.renderer.render(scene, rng)
        marks = self.marks if self.trocar is None else replace(self.marks, trocar=self.trocar)
        labels = frame.mask if self.inner.masks == "truth" else None
        return self.inner.observe(frame.image, joints, marks, labels=labels)
