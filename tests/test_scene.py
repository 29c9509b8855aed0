"""Tests of the scene sampler: Table II statistics, reproducibility, constraints."""

from __future__ import annotations

import numpy as np
import pytest

from eyels import geometry as g
from eyels import scene as S


@pytest.fixture(scope="module")
def bench():
    return S.benchmark_scenes(S.SceneConfig())


def test_benchmark_set_is_reproducible(bench):
    again = S.benchmark_scenes(S.SceneConfig(), n=20)
    assert [s.to_dict() for s in again] == [s.to_dict() for s in bench[:20]]
    other = [S.sample_scene(S.episode_rng(S.BENCHMARK_SEED + 1, k), S.SceneConfig()) for k in range(20)]
    assert [s.to_dict() for s in other] != [s.to_dict() for s in bench[:20]]


def test_benchmark_follows_table_ii(bench):
    assert len(bench) == 1926
    kinds = np.array([s.target.kind for s in bench])
    frac = float(np.mean(kinds == "floating"))
    # binomial std for n=1926 is ~1.1 %
    assert abs(frac - 0.4678) < 0.035
    T = np.array([s.target.xyz for s in bench])
    for kind in ("floating", "retinal"):
        m = T[kinds == kind].mean(axis=0)
        # means within ~0.3 mm of Table II (truncation to the visible range shifts them a little)
        np.testing.assert_allclose(m, S.TABLE_II[kind]["mean"], atol=0.6)


def test_targets_inside_visible_range_and_above_retina(bench):
    for s in bench:
        t = np.asarray(s.target.xyz)
        assert g.in_visible_range(t)
        if s.target.kind == "retinal":
            assert abs(np.linalg.norm(t) - g.EYE_RADIUS_MM) < 1e-9
        else:
            assert g.tip_clearance(t) >= 0.5
            assert g.in_visible_range(g.shadow_point(s.L, t))


def test_start_pose_tip_visible_high_and_shadow_outside(bench):
    n_shadow_out = 0
    for s in bench[:200]:
        tip = s.tip
        px = g.project(s.camera, tip)
        assert np.hypot(*(px - s.camera.center)) < g.fov_radius_px(s.camera)
        assert g.tip_clearance(tip) > 5.0
        n_shadow_out += not g.in_visible_range(g.shadow_point(s.L, tip))
    assert n_shadow_out > 150  # "enabling shadow" is exercised in most episodes


def test_scene_round_trips_through_dict(bench):
    s = bench[3]
    assert S.Scene.from_dict(s.to_dict()) == s


def test_jitter_changes_light_and_trocar():
    cfg = S.SceneConfig(light_jitter_mm=0.5, trocar_azimuth_jitter_deg=10.0)
    a = S.sample_scene(np.random.default_rng(0), cfg)
    b = S.sample_scene(np.random.default_rng(1), cfg)
    assert a.light.position != b.light.position and a.rcm != b.rcm
    assert abs(np.linalg.norm(a.rcm) - 12.0) < 1e-9


def test_scene_config_from_rejects_unknown_key():
    with pytest.raises(S.SceneError, match="ligth_xyz"):
        S.scene_config_from({"ligth_xyz": [0, 0, 0]})
    with pytest.raises(S.SceneError, match="image_size"):
        S.scene_config_from({"image_size": 32})
