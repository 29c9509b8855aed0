"""The sector model of the cannula shadow's image direction (eyels.perception.shadow_dir)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from eyels.perception.shadow_dir import SectorMemory, sector_direction, sector_rho


def _angle_deg(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return abs(math.degrees(math.atan2(a[0] * b[1] - a[1] * b[0], a @ b)))


def _flat_shadow(L, P, z0):
    """Shadow of P cast by the point light L on the plane z = z0, seen from above (x, y)."""
    lam = (z0 - L[2]) / (P[2] - L[2])
    return (L + lam * (P - L))[:2]


@pytest.mark.parametrize("seed", range(5))
def test_the_sector_model_is_exact_on_a_flat_retina_seen_from_above(seed):
    rng = np.random.default_rng(seed)
    L = np.array([*rng.uniform(-4, 4, 2), rng.uniform(1, 4)])
    tip = np.array([*rng.uniform(-3, 3, 2), rng.uniform(-3, -1)])
    elev = math.radians(rng.uniform(20, 60))  # the shaft descends towards its tip
    az = rng.uniform(0, 2 * math.pi)
    u = np.array([math.cos(elev) * math.cos(az), math.cos(elev) * math.sin(az), -math.sin(elev)])
    z0 = -5.0
    s_tip, s_back = _flat_shadow(L, tip, z0), _flat_shadow(L, tip - 1e-4 * u, z0)
    true_dir = (s_tip - s_back) / np.linalg.norm(s_tip - s_back)
    tip_dir = u[:2]  # the shaft's image direction (trocar → tip)
    # rho = tan(shaft elevation) / tan(elevation of the light ray at the tip)
    light_elev = math.atan2(L[2] - tip[2], float(np.linalg.norm(L[:2] - tip[:2])))
    rho = math.tan(elev) / math.tan(light_elev)
    d = sector_direction(tip_dir, tip[:2], L[:2], rho)
    assert _angle_deg(d, true_dir) < 1e-6
    measured = sector_rho(tip_dir, tip[:2], L[:2], true_dir)
    if 0.3 < rho < 3.0:
        assert measured == pytest.approx(rho, rel=1e-6)
    else:
        assert measured is None
    # a wrong ratio tilts the direction
    assert _angle_deg(sector_direction(tip_dir, tip[:2], L[:2], 2.5 * rho), true_dir) > 1.0


def test_directions_outside_the_sector_and_a_degenerate_light():
    t, tip, light = (1.0, 0.0), (0.0, 0.0), (0.0, -10.0)  # w = (0, -1)
    assert sector_rho(t, tip, light, (0.8, -0.6)) == pytest.approx(0.75)
    assert sector_rho(t, tip, light, (-0.6, -0.8)) is None  # points away from the shaft
    assert sector_rho(t, tip, light, (0.6, 0.8)) is None  # beyond the shaft, away from the light
    assert sector_rho(t, tip, light, (0.1, -0.995)) is None  # rho ~ 10: beyond the range
    # the light tip on the shaft's image line: no sector, nothing to say
    assert sector_direction(t, tip, (10.0, 0.0), 1.0) is None
    assert sector_rho(t, tip, (10.0, 0.0), (1.0, 0.0)) is None


def test_memory_gives_stubs_the_last_bands_ratio_and_replaces_impossible_band_directions():
    t, tip, light = (1.0, 0.0), (0.0, 0.0), (0.0, -10.0)
    m = SectorMemory(prior=1.0)
    stub_dir = (1.0, 0.0)  # a cap's own direction, off
    # before any band: the prior, 45° between the shaft and the light tip
    np.testing.assert_allclose(m.direction(t, tip, light, stub_dir, stub=True), [math.sqrt(0.5), -math.sqrt(0.5)])
    band = np.array([0.8, -0.6])  # inside the sector: kept, its ratio remembered
    np.testing.assert_allclose(m.direction(t, tip, light, band, stub=False), band)
    assert m.rho == pytest.approx(0.75)
    np.testing.assert_allclose(m.direction(t, tip, light, stub_dir, stub=True), band)
    # a band direction no flat retina can cast: replaced by the remembered ratio's
    np.testing.assert_allclose(m.direction(t, tip, light, (-0.6, -0.8), stub=False), band)
    assert m.rho == pytest.approx(0.75)
    # a degenerate light changes nothing
    np.testing.assert_allclose(m.direction(t, tip, (10.0, 0.0), stub_dir, stub=True), stub_dir)


def test_learned_perception_turns_a_rim_stubs_direction_towards_the_oracles():
    """Benchmark episode 5 with the renderer's exact masks, the paper's pose where the shadow enters the
    view as a rim stub (step 53): the cap's own direction is ~30° off the oracle's, the sector's within 5°."""
    from eyels.closed_loop import compose_config
    from eyels.contracts import ShadowQuality
    from eyels.geometry import Pose
    from eyels.perception.learned import LearnedPerception, LearnedPerceptionError
    from helpers import SceneLearned, SceneOracle
    from eyels.scene import episode_rng, sample_scene, scene_config_from

    cfg = compose_config(["eval=benchmark", "perception=learned"])
    scene = sample_scene(episode_rng(1926, 5), scene_config_from(cfg.scene))
    scene = scene.with_pose(Pose(15.183307651321012, -0.7627623908047352, 62.269314292235265))
    truth = cfg.perception.features
    rng = np.random.default_rng(0)
    oracle = SceneOracle().observe(scene, rng)
    dirs = {}
    for rho in (0.0, 0.95):
        p = SceneLearned(LearnedPerception(masks="truth", features=dict(truth), shadow_dir_sector_rho=rho))
        p.reset(scene, rng)
        obs = p.observe(scene, rng)
        # a stub (the rim cuts the cap by its centre: placed on the light line), not a full cap fit
        assert obs.shadow_stub and obs.shadow_quality is ShadowQuality.LIGHT_LINE_CAP and obs.shadow_tip is not None
        dirs[rho] = obs.shadow_dir
    assert _angle_deg(dirs[0.0], oracle.shadow_dir) > 20.0
    assert _angle_deg(dirs[0.95], oracle.shadow_dir) < 5.0
    with pytest.raises(LearnedPerceptionError, match="shadow_dir_sector_rho"):
        LearnedPerception(masks="truth", shadow_dir_sector_rho=-1.0)
