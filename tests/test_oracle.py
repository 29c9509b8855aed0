"""Oracle perception: exact projections, shadow visibility rules, no 3-D truth, trocar estimation in the loop."""

from __future__ import annotations

import math
from dataclasses import fields, replace

import numpy as np
import pytest

from eyels import geometry as g
from eyels.contracts import Observation
from eyels.control.registry import make_controller
from eyels.control.trocar import TrocarEstimateError, fit_trocar, probe_offsets
from eyels.runner import run_scene
from eyels.scene import SceneConfig, episode_rng, sample_scene
from eyels.sim.marks import hand_marks
from eyels.sim.oracle import (OraclePerception, OraclePerceptionError, observe_scene, segment_segment_distance_f,
                              shadow_point_f)


def _scene(j=0):
    return sample_scene(episode_rng(21, j), SceneConfig())


def test_scalar_helpers_match_geometry():
    rng = np.random.default_rng(0)
    for _ in range(200):
        L = rng.uniform(-4, 4, 3)
        P = rng.uniform(-6, 6, 3)
        np.testing.assert_allclose(shadow_point_f(tuple(L), tuple(P), 12.0), g.shadow_point(L, P), atol=1e-9)
        p0, p1, q0, q1 = rng.normal(0, 5, (4, 3))
        assert segment_segment_distance_f(p0, p1, q0, q1) == pytest.approx(
            float(g.segment_segment_distance(p0, p1, q0, q1)), abs=1e-9)


def test_observation_is_exact_projection():
    s = _scene(0)
    o = observe_scene(s, occlusion=False)
    np.testing.assert_allclose(o.tip, g.project(s.camera, s.tip), atol=1e-9)
    # tip_dir points from the trocar's image towards the tip's image
    v = g.project(s.camera, s.tip) - g.project(s.camera, np.asarray(s.rcm))
    np.testing.assert_allclose(o.tip_dir, v / np.linalg.norm(v), atol=1e-9)
    np.testing.assert_allclose(o.trocar, g.project(s.camera, np.asarray(s.rcm)), atol=1e-9)
    np.testing.assert_allclose(o.light_tip, g.project(s.camera, s.L), atol=1e-9)
    assert o.size == 512


def test_shadow_fields_follow_the_shadow_curve():
    for j in range(200):
        s = _scene(j)
        tip = np.array([s.target.xyz[0] - 1.0, s.target.xyz[1], s.target.xyz[2] + 0.8])
        if g.tip_clearance(tip) < 0.3:
            continue
        sc = s.with_pose(g.pose_from_tip(np.asarray(s.rcm), tip))
        o = observe_scene(sc, occlusion=False)
        if o.shadow_visible:
            break
    S = g.shadow_point(sc.L, sc.tip)
    np.testing.assert_allclose(o.shadow_tip, g.project(sc.camera, S), atol=1e-9)
    u = g.shaft_direction(sc.pose.azimuth_deg, sc.pose.polar_deg)
    Sb = g.shadow_point(sc.L, sc.tip - 0.5 * u)
    d = g.project(sc.camera, S) - g.project(sc.camera, Sb)
    np.testing.assert_allclose(o.shadow_dir, d / np.linalg.norm(d), atol=1e-9)


def test_start_pose_shadow_is_outside_visible_range():
    s = _scene(0)
    o = observe_scene(s)
    S = g.shadow_point(s.L, s.tip)
    assert S[0] ** 2 + S[1] ** 2 > 36.0
    assert not o.shadow_visible and o.info["shadow_hidden"] == "outside visible range"


def test_occlusion_hides_shadow_under_the_cannula():
    """Tip just above the retina: its shadow lies under the cannula's cap — hidden only with occlusion."""
    s = _scene(1)
    tip = np.array([0.0, -1.0, float(g.retina_z(0.0, -1.0)) + 0.1])
    sc = s.with_pose(g.pose_from_tip(np.asarray(s.rcm), tip))
    assert observe_scene(sc, occlusion=False).shadow_visible
    o = observe_scene(sc, occlusion=True)
    assert not o.shadow_visible and o.info["shadow_hidden"] == "occluded by cannula"


def test_light_cone_hides_shadow():
    s = _scene(2)
    narrow = replace(s, light=replace(s.light, half_angle_deg=1.0))
    tip = np.array([s.target.xyz[0] - 1.0, s.target.xyz[1], s.target.xyz[2] + 0.5])
    sc = narrow.with_pose(g.pose_from_tip(np.asarray(s.rcm), tip))
    o = observe_scene(sc, occlusion=False)
    assert not o.shadow_visible and o.info["shadow_hidden"] == "outside light cone"


def test_no_three_d_truth_in_observation():
    s = _scene(3)
    o = observe_scene(s)
    for f in fields(Observation):
        v = getattr(o, f.name)
        if isinstance(v, np.ndarray):
            assert v.shape == (2,), f.name
    assert o.joints is None
    assert all(isinstance(v, str) for v in o.info.values())


def test_the_oracle_reads_the_truth_only_through_an_environment_it_is_bound_to():
    per = OraclePerception()
    assert per.privileged
    with pytest.raises(OraclePerceptionError, match="bind"):
        per.reset()


def test_hand_mark_error_is_seeded():
    s = _scene(4)
    a = hand_marks(s, np.random.default_rng(1), 2.0)
    b = hand_marks(s, np.random.default_rng(1), 2.0)
    np.testing.assert_array_equal(a.target, b.target)
    assert 0 < np.linalg.norm(a.target - g.project(s.camera, np.asarray(s.target.xyz))) < 12
    with pytest.raises(ValueError, match="rng"):
        hand_marks(s, None, 1.0)


def test_bad_options_fail_by_name():
    with pytest.raises(OraclePerceptionError, match="occlusoin"):
        OraclePerception(occlusoin=True)
    with pytest.raises(OraclePerceptionError, match="shadow_dir_back_mm"):
        OraclePerception(shadow_dir_back_mm=0.0)


# --------------------------------------------------------------------------- trocar estimation


def test_fit_trocar_exact_and_errors():
    p = np.array([120.0, -40.0])
    angles = np.deg2rad([10.0, 25.0, 40.0, 70.0])
    d = np.stack([np.cos(angles), np.sin(angles)], 1)
    pts = p + d * np.array([[30.0], [-50.0], [80.0], [12.0]])
    np.testing.assert_allclose(fit_trocar(pts, d), p, atol=1e-9)
    with pytest.raises(TrocarEstimateError, match="at least 3"):
        fit_trocar(pts[:2], d[:2])
    with pytest.raises(TrocarEstimateError, match="parallel"):
        fit_trocar(pts[:3], np.repeat(d[:1], 3, 0))
    with pytest.raises(TrocarEstimateError, match="multiple"):
        probe_offsets(0.7, 0.5)


def test_probe_estimates_trocar_against_truth():
    """perception.trocar=estimated: the loop turns the cannula ±1° in 0.5° steps (8 moves, 5 lines) before the
    controller's first frame, and the fitted trocar replaces the marked one."""
    s = _scene(5)
    res = run_scene(s, make_controller({"name": "paper"}), OraclePerception(), max_steps=0, trocar="estimated",
                    record=True)
    assert res.extra["probe_steps"] == 8
    assert res.extra["trocar_err_px"] < 1e-6
    truth = g.project(s.camera, np.asarray(s.rcm))
    np.testing.assert_allclose(res.trajectory[0].obs.trocar, truth, atol=1e-6)
    # the probe ends where it started
    assert res.trajectory[0].joints == pytest.approx((s.pose.r_mm, s.pose.azimuth_deg, s.pose.polar_deg))


def test_probe_estimate_with_noisy_lines_stays_close():
    """Line-direction noise of 0.2° (std) over a ±2° probe: error well under the ~340 px lever arm
    (measured 2–32 px over five noise seeds)."""
    s = _scene(6)
    rng = np.random.default_rng(0)
    pts, dirs = [], []
    for d_az in np.arange(-2.0, 2.01, 0.5):
        o = observe_scene(s.with_pose(g.step_pose(s.pose, d_azimuth_deg=float(d_az))))
        a = math.atan2(o.tip_dir[1], o.tip_dir[0]) + math.radians(rng.normal(0, 0.2))
        pts.append(o.tip)
        dirs.append(np.array([math.cos(a), math.sin(a)]))
    est = fit_trocar(pts, dirs)
    truth = g.project(s.camera, np.asarray(s.rcm))
    err = float(np.linalg.norm(est - truth))
    lever = float(np.linalg.norm(truth - observe_scene(s).tip))
    assert 0 < err < 0.15 * lever
