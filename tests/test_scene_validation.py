"""Bad scene input fails when the scene is built, naming the field and the allowed range (issue 2 item 8)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from eyels import geometry as g
from eyels.scene import LightProbe, SceneConfig, SceneError, Target, sample_scene


@pytest.fixture
def scene():
    return sample_scene(np.random.default_rng(0), SceneConfig(image_size=128))


def test_light_outside_the_eye(scene):
    lp = replace(scene.light, position=(0.0, 0.0, 13.0))
    with pytest.raises(SceneError, match=r"light\.position.*inside the eye.*11\.5 mm"):
        replace(scene, light=lp).validated()
    with pytest.raises(SceneError, match=r"scene\.light_xyz.*inside the eye"):
        SceneConfig(light_xyz=(0.0, 12.5, 0.0)).validate()


def test_trocar_off_the_sphere(scene):
    with pytest.raises(SceneError, match=r"rcm.*on the sphere.*12\.0 mm"):
        replace(scene, rcm=(-9.0, 0.0, 5.0)).validated()


def test_target_outside_the_eye(scene):
    with pytest.raises(SceneError, match=r"target\.xyz.*inside the eye.*12\.0 mm"):
        replace(scene, target=Target((0.0, 0.0, -12.5), "floating")).validated()


def test_target_below_the_retina(scene):
    # 0.2 mm under the retinal surface at (1, 1): outside the eye's sphere, so refused with the range
    x, y = 1.0, 1.0
    z = float(g.retina_z(x, y)) - 0.2
    with pytest.raises(SceneError, match=r"target\.xyz = .* is out of range: (inside the eye|not below the retina)"):
        replace(scene, target=Target((x, y, z), "retinal")).validated()
    # on the retina itself is fine
    replace(scene, target=Target((x, y, float(g.retina_z(x, y))), "retinal")).validated()


def test_image_size_checks(scene):
    for bad in (32, 100.5, 100_000):
        with pytest.raises(SceneError, match=r"scene\.image_size.*an integer in \[64, 4096\]"):
            SceneConfig(image_size=bad).validate()
    with pytest.raises(SceneError, match=r"camera\.size.*≥ 64"):
        replace(scene, camera=g.Camera(100.0, 500.0, 48)).validated()


def test_light_half_angle(scene):
    lp = LightProbe(scene.light.position, scene.light.trocar, scene.light.axis, 120.0)
    with pytest.raises(SceneError, match=r"light\.half_angle_deg.*\(0, 90\]"):
        replace(scene, light=lp).validated()
