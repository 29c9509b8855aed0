"""The servo controller: helpers, each safety/phase branch on constructed observations, convergence."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from eyels import geometry as g
from eyels import scene as S
from eyels.runner import run_scene
from eyels.control.base import ControlConfigError
from eyels.control.registry import make_controller
from eyels.control import depth, jacobian, rcm
from eyels.control.servo import (ServoConfig, ServoMemory, decide, extrapolation_unc, hidden_below_px, noise_floor_px,
                                 ray_exit_distance)
from eyels.contracts import Observation
from eyels.sim.oracle import OraclePerception
from eyels.sim.robot import SimRobot
from helpers import SceneOracle

CFG = ServoConfig()
JOINTS = (12.0, -5.0, 40.0)


def _obs(tip=(200.0, 250.0), shadow=None, joints=JOINTS, target=(260.0, 280.0), ts=(300.0, 330.0),
         light=(297.0, 25.0), trocar=(-230.0, 255.0), size=512) -> Observation:
    return Observation(size=size, tip=None if tip is None else np.array(tip, float),
                       tip_dir=None if tip is None else np.array([1.0, 0.0]),
                       shadow_tip=None if shadow is None else np.array(shadow, float),
                       shadow_dir=None if shadow is None else np.array([1.0, 0.0]),
                       target=np.array(target, float), target_shadow=np.array(ts, float),
                       light_tip=np.array(light, float), trocar=np.array(trocar, float), joints=joints)


def _benchmark_scene(k: int) -> S.Scene:
    return S.sample_scene(S.episode_rng(S.BENCHMARK_SEED, k), S.SceneConfig())


def _first_of_kind(kind: str, n: int) -> list[int]:
    out = [k for k in range(40) if _benchmark_scene(k).target.kind == kind]
    return out[:n]


# --------------------------------------------------------------------------- helpers


def test_joint_step_is_exact_inverse_kinematics():
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = (rng.uniform(5, 20), rng.uniform(-180, 180), rng.uniform(-20, 80))
        dv = rng.normal(0, 0.5, 3)
        dr, dp, dh = rcm.joint_step(q, dv)
        q2 = (q[0] + dr, q[1] + dh, q[2] + dp)
        np.testing.assert_allclose(rcm.tip_offset(q2), rcm.tip_offset(q) + dv, atol=1e-9)


def test_rcm_jacobian_matches_finite_differences():
    q = np.array(JOINTS)
    J = rcm.rcm_jacobian(tuple(q))
    for i in range(3):
        dq = np.zeros(3)
        dq[i] = 1e-6
        fd = (rcm.tip_offset(tuple(q + dq)) - rcm.tip_offset(tuple(q - dq))) / 2e-6
        np.testing.assert_allclose(J[:, i], fd, atol=1e-6)


def test_jacobian_from_moves_and_broyden_secant():
    rng = np.random.default_rng(0)
    J = rng.normal(0, 40, (2, 3))
    dvs = rng.normal(0, 0.3, (3, 3))
    np.testing.assert_allclose(jacobian.jacobian_from_moves(dvs, dvs @ J.T), J, atol=1e-9)
    with pytest.raises(ValueError, match="span"):
        jacobian.jacobian_from_moves(np.array([[1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0]]), np.zeros((3, 2)))
    J0 = J + rng.normal(0, 5, (2, 3))
    dv = rng.normal(0, 0.3, 3)
    J1 = jacobian.broyden_update(J0, dv, J @ dv)
    np.testing.assert_allclose(J1 @ dv, J @ dv, atol=1e-9)  # the secant condition
    assert np.array_equal(jacobian.broyden_update(J0, np.zeros(3), np.ones(2)), J0)  # no move, no update


def test_fit_ray_end_recovers_the_end_of_a_curved_path_and_the_offset_scale():
    end = np.array([1.0, -2.0, -17.5])
    w1, w2 = np.array([0.02, -0.03, -0.05]), np.array([1e-4, 0.0, -2e-4])
    d = -np.array([60.0, 45.0, 33.0, 24.0, 17.0, 13.0])
    P = end + d[:, None] * w1 + (d * d)[:, None] * w2
    fit = depth.fit_ray_end(P, d)
    assert fit.quadratic and fit.n == 6
    np.testing.assert_allclose(fit.end, end, atol=1e-9)
    # samples pushed off the path along known directions by an unknown common scale β
    rng = np.random.default_rng(1)
    O = rng.normal(0, 1.0, P.shape)
    fit2 = depth.fit_ray_end(P + 0.03 * O, d, offsets=O, beta_prior=0.0, beta_prior_weight=0.0)
    np.testing.assert_allclose(fit2.end, end, atol=1e-8)
    assert fit2.beta == pytest.approx(0.03, abs=1e-8)
    assert depth.fit_ray_end(P[:1], d[:1]) is None


def test_fit_ray_end_in_perspective_recovers_a_straight_line_seen_by_a_pinhole():
    # a light ray's samples 1-4 mm above its end, seen by a camera 112 mm above the end (the benchmark's microscope)
    Z, f = 112.0, 4474.0
    end = np.array([1.0, -2.0, -11.0])
    u = np.array([0.5, 0.3, 1.0]) / np.linalg.norm([0.5, 0.3, 1.0])
    cam_z = end[2] + Z

    def img(p):
        return f * p[:2] / (cam_z - p[2])

    P = end + np.linspace(1.0, 4.0, 8)[:, None] * u
    v = img(P[-1]) - img(end)
    d = -np.array([(img(p) - img(end)) @ v for p in P]) / np.linalg.norm(v)
    exact = depth.fit_ray_end(P, d, quadratic_min_n=10**9, perspective_mm=Z)
    np.testing.assert_allclose(exact.end, end, atol=1e-6)
    assert not exact.quadratic and exact.gamma == pytest.approx(float(exact.w1[2]) / Z, rel=1e-4)
    np.testing.assert_allclose(exact.at(float(d[3])), P[3], atol=1e-6)
    affine = depth.fit_ray_end(P, d, quadratic_min_n=10**9)
    assert abs(affine.end[2] - end[2]) > 0.02  # the perspective bends the line: the affine end is 0.035 mm off
    assert abs(depth.fit_ray_end(P, d, quadratic_min_n=10**9, perspective_mm=2 * Z).end[2] - end[2]) > 0.01
    with pytest.raises(ControlConfigError, match="retinal_perspective_mm"):
        ServoConfig(retinal_perspective_mm=5.0).validate()


def test_ray_exit_and_hidden_below():
    c, r = 255.5, 243.2
    assert ray_exit_distance(np.array([c, c]), np.array([1.0, 0.0]), c, r) == pytest.approx(r)
    assert ray_exit_distance(np.array([c + 300, c]), np.array([1.0, 0.0]), c, r) == 0.0
    tip = np.array([200.0, 200.0])
    occ = 17.0
    assert hidden_below_px(tip, np.array([1.0, 0.0]), np.array([-200.0, 200.0]), occ) == occ  # away from the shaft
    assert hidden_below_px(tip, np.array([-1.0, 0.0]), np.array([-200.0, 200.0]), occ) == math.inf  # along it
    u = np.array([-math.cos(0.5), math.sin(0.5)])
    assert hidden_below_px(tip, u, np.array([-200.0, 200.0]), occ) == pytest.approx(occ / math.sin(0.5))


# --------------------------------------------------------------------------- config


def test_config_is_validated_by_name():
    assert make_controller({"name": "servo"}).name == "servo"
    with pytest.raises(ControlConfigError, match="standoff_mm"):
        make_controller({"name": "servo", "standoff_mm": -1.0})
    with pytest.raises(ControlConfigError, match="unknown controller config key"):
        make_controller({"name": "servo", "stand_off": 0.1})
    with pytest.raises(ControlConfigError, match="max_step_mm"):
        ServoConfig(max_step_mm=5.0).validate()
    with pytest.raises(ControlConfigError, match="waypoint_max_frac"):
        ServoConfig(waypoint_max_frac=0.2).validate()  # below waypoint_frac


def test_waypoint_reach_bounds():
    from eyels.control.servo import _waypoint_reach

    t = np.array([255.5, 200.0])
    far, near = t + np.array([0.0, -200.0]), t + np.array([0.0, -80.0])  # the light tip's image, px at 512
    assert _waypoint_reach(CFG, 512, t, far) == pytest.approx(0.3 * 200.0)  # waypoint_frac
    assert _waypoint_reach(CFG, 512, t, near) == pytest.approx(50.0)  # waypoint_min_px (100 at 1024)
    half = dataclasses.replace(CFG, waypoint_max_frac=0.5)
    assert _waypoint_reach(half, 512, t, near) == pytest.approx(40.0)  # at most half-way to the light
    assert _waypoint_reach(half, 512, t, far) == pytest.approx(0.3 * 200.0)


# --------------------------------------------------------------------------- branches on constructed frames


def test_needs_joint_readings():
    cmd, _ = decide(CFG, _obs(joints=None), ServoMemory())
    assert cmd.abort and "joint" in cmd.abort


def test_missing_cannula_holds_then_gives_up():
    mem = ServoMemory()
    for i in range(CFG.lost_patience - 1):
        cmd, mem = decide(CFG, _obs(tip=None), mem)
        assert cmd.phase == "hold" and not cmd.is_motion and cmd.abort is None
    cmd, mem = decide(CFG, _obs(tip=None), mem)
    assert cmd.abort and "cannula not visible" in cmd.abort


def _after(q, cmd):
    return (q[0] + cmd.d_r_mm, q[1] + cmd.d_azimuth_deg, q[2] + cmd.d_polar_deg)


def test_first_three_frames_probe_down_then_sideways():
    mem = ServoMemory()
    cmds = []
    q = JOINTS
    for _ in range(3):
        cmd, mem = decide(CFG, _obs(joints=q), mem)
        cmds.append(cmd)
        q = _after(q, cmd)
    assert [c.phase for c in cmds] == ["probe"] * 3
    q = JOINTS
    # probe 1 lowers the tip, probes 2 and 3 keep its height
    v0 = rcm.tip_offset(q)
    v1 = rcm.tip_offset((q[0] + cmds[0].d_r_mm, q[1] + cmds[0].d_azimuth_deg, q[2] + cmds[0].d_polar_deg))
    assert v1[2] == pytest.approx(v0[2] - CFG.probe_mm, abs=1e-9)
    v2 = rcm.tip_offset(_after(_after(q, cmds[0]), cmds[1]))
    assert v2[2] == pytest.approx(v1[2], abs=1e-9) and abs(v2[0] - v1[0]) == pytest.approx(CFG.probe_mm)


def _tip_step(cmd) -> np.ndarray:
    """The tip's displacement (mm, trocar frame) that ``cmd`` makes from ``JOINTS``."""
    return rcm.tip_offset((JOINTS[0] + cmd.d_r_mm, JOINTS[1] + cmd.d_azimuth_deg, JOINTS[2] + cmd.d_polar_deg)) \
        - rcm.tip_offset(JOINTS)


def _probed_memory() -> ServoMemory:
    """A memory whose tip Jacobian is known (≈ an orthographic microscope, 41 px/mm)."""
    A = np.array([[41.0, 0.0, 0.5], [0.0, -41.0, 0.1]])
    return ServoMemory(A=tuple(A.ravel()), probes_a=((0,) * 3,) * 3)


def _shadow_probed_memory(**kw) -> ServoMemory:
    """``_probed_memory`` with the shadow's Jacobian known too and the shadow seen (``kw``: more fields)."""
    B = np.array([[60.0, 0.0, 20.0], [0.0, -60.0, 30.0]])
    return dataclasses.replace(_probed_memory(), B=tuple(B.ravel()), probes_b=((0,) * 3,) * 3, shadow_seen=True, **kw)


def test_enabling_shadow_descends_only_as_far_as_certified():
    # tip in the middle of the field of view, shadow not visible: it must lie beyond the rim along the
    # light line (or hide under the cannula), so a bounded descent is certified
    cmd, mem = decide(CFG, _obs(tip=(255.0, 200.0)), _probed_memory())
    assert cmd.phase == "enable_shadow"
    dv = _tip_step(cmd)
    assert -CFG.max_step_mm - 1e-9 <= dv[2] < 0.0
    # at the rim the certificate vanishes: no descent
    cmd, _ = decide(CFG, _obs(tip=(255.0, 495.0), light=(255.0, 100.0)), _probed_memory())
    dv = _tip_step(cmd)
    assert dv[2] >= -1e-12


def test_a_vanished_shadow_is_first_waited_for():
    mem = dataclasses.replace(_probed_memory(), shadow_seen=True, last_gap=80.0, phase="slide")
    cmd, mem = decide(CFG, _obs(tip=(255.0, 200.0)), mem)
    assert cmd.phase == "hold" and not cmd.is_motion  # one dropped frame: no blind motion


def test_shadow_lost_close_to_the_tip_retreats_upwards():
    mem = dataclasses.replace(_probed_memory(), shadow_seen=True, last_gap=10.0, phase="slide",
                              shadow_gone=CFG.dropout_frames)
    cmd, mem = decide(CFG, _obs(tip=(255.0, 200.0)), mem)
    assert cmd.phase == "retreat"
    dv = _tip_step(cmd)
    assert dv[2] > 0.0


@pytest.mark.parametrize("frac", [0.0, 0.25])
def test_a_retreats_sideways_part_is_bounded_by_its_rise(frac):
    # a tip Jacobian gone wrong (its image "moves" 130 px per mm of rise: a false tip that stays put while the
    # estimate drifts) asks for a retreat 0.8 mm sideways per 0.25 mm up; with retreat_lateral_frac the sideways
    # part is at most frac x the rise (the camera ray is near the vertical), without it the Jacobian's answer stands
    cfg = dataclasses.replace(CFG, retreat_lateral_frac=frac).validate()
    A = np.array([[41.0, 0.0, 120.0], [0.0, -41.0, 60.0]])
    mem = dataclasses.replace(_probed_memory(), A=tuple(A.ravel()), shadow_seen=True, last_gap=10.0, phase="slide",
                              shadow_gone=CFG.dropout_frames)
    cmd, _ = decide(cfg, _obs(tip=(255.0, 200.0)), mem)
    assert cmd.phase == "retreat"
    dv = _tip_step(cmd)
    rise = 0.5 * CFG.max_step_mm
    assert dv[2] == pytest.approx(rise, rel=1e-6)
    side = float(np.hypot(dv[0], dv[1]))
    if frac:
        assert side == pytest.approx(frac * rise, rel=1e-6)
    else:
        assert side > 3.0 * rise
    with pytest.raises(ControlConfigError, match="retreat_lateral_frac"):
        ServoConfig(retreat_lateral_frac=-0.1).validate()


@pytest.mark.parametrize("seen", [True, False])
def test_shadow_pixels_next_to_the_tip_without_a_shadow_tip_retreat(seen):
    # learned perception: the shadow's pixels merge with the cannula's (no shadow tip) 10 px from the tip —
    # it is low, whatever the last seen gap (80 px) or the rim certificate say; 60 px away it is not
    mem = dataclasses.replace(_probed_memory(), shadow_seen=seen, last_gap=80.0 if seen else None, phase="slide",
                              shadow_gone=CFG.dropout_frames)
    near, far = _obs(tip=(255.0, 200.0)), _obs(tip=(255.0, 200.0))
    near.info["shadow_gap_px"], far.info["shadow_gap_px"] = 10.0, 60.0
    cmd, _ = decide(CFG, near, mem)
    assert cmd.phase == "retreat"
    cmd, _ = decide(CFG, far, mem)
    assert cmd.phase != "retreat"


def test_repeated_retreats_without_samples_abort_as_degenerate_light():
    mem = dataclasses.replace(_probed_memory(), shadow_seen=True, last_gap=10.0, phase="slide",
                              retreats=CFG.max_retreats, retreat_ref=None, shadow_gone=CFG.dropout_frames)
    cmd, _ = decide(CFG, _obs(tip=(255.0, 200.0)), mem)
    assert cmd.abort and "degenerate light" in cmd.abort
    # a full sample window (max_samples): a new sample since the last retreat still restarts the count
    rows = tuple((0.1 * i, 0.0, 5.0 - 0.1 * i, 0.0, 0.0, 0.0, 1.0, 0.05, 0.02, 0.5, 0.0)
                 for i in range(CFG.max_samples + 1))
    full = dataclasses.replace(mem, samples=rows[1:])
    cmd, m = decide(CFG, _obs(tip=(255.0, 200.0)), dataclasses.replace(full, retreat_ref=rows[-2]))
    assert not cmd.abort and cmd.phase == "retreat" and m.retreats == 1
    cmd, _ = decide(CFG, _obs(tip=(255.0, 200.0)), dataclasses.replace(full, retreat_ref=rows[-1]))
    assert cmd.abort and "degenerate light" in cmd.abort


@pytest.mark.parametrize("patience", [0, 10])
@pytest.mark.parametrize("shadow", [None, (330.0, 300.0)])
def test_frames_without_a_new_light_ray_sample_abort_as_degenerate_light(patience, shadow):
    # the shadow seen and no new light-ray sample for sample_patience frames — a limit cycle of slide, shadow lost and
    # search (benchmark 200 on exact masks: 490 cycles until the step budget ran out), or a slide held where the
    # net's shadow tip lies across the light line (held-out 2028 episode 117: 1480 frames) — aborts as a degenerate
    # light (the wrapper's light move); a new sample since, or the option off, does not
    cfg = dataclasses.replace(CFG, sample_patience=patience)
    mem = _shadow_probed_memory(last_gap=80.0, phase="slide", shadow_gone=0 if shadow else CFG.dropout_frames,
                                unsampled=max(patience - 1, 0), unsampled_ref=None)
    obs = _obs(tip=(255.0, 200.0), shadow=shadow)
    cmd, m = decide(cfg, obs, mem)
    if patience:
        assert cmd.abort and "degenerate light" in cmd.abort and f"for {patience} frames" in cmd.abort
    else:
        assert cmd.abort is None and cmd.is_motion
    fresh = dataclasses.replace(mem, samples=((0.0,) * 9,))  # a sample since the count's: it starts again
    cmd, m = decide(cfg, obs, fresh)
    assert cmd.abort is None and cmd.is_motion and m.unsampled == 0
    with pytest.raises(ControlConfigError, match="sample_patience"):
        dataclasses.replace(CFG, sample_patience=3).validate()


def test_a_joint_that_does_not_move_aborts():
    v = tuple(rcm.tip_offset(JOINTS))
    mem = dataclasses.replace(_probed_memory(), prev=((255.0, 200.0), None, v, JOINTS), prev_dv=(0.3, 0.0, 0.0),
                              stalled_frames=CFG.limit_patience - 1, latency=0)
    cmd, _ = decide(CFG, _obs(tip=(255.0, 200.0)), mem)
    assert cmd.abort and "joint limit" in cmd.abort
    # the same frame after an executed command is fine
    mem = dataclasses.replace(mem, prev_dv=(0.0, 0.0, 0.0))
    cmd, _ = decide(CFG, _obs(tip=(255.0, 200.0)), mem)
    assert cmd.abort is None


def test_endgame_never_goes_below_the_floor():
    """Hidden shadow near the ray's end: descend towards the goal, never below end + min clearance."""
    v = rcm.tip_offset(JOINTS)
    end = v - np.array([0.0, 0.0, 0.3])  # the ray's end 0.3 mm below the tip
    w1 = np.array([0.01, 0.0, -0.04])  # d < 0 before the end, so the samples lie above it
    samples = tuple((*(end + d * w1), d, 0.0, 0.0, 0.0, 0.02) for d in (-60.0, -45.0, -32.0, -24.0, -18.0))
    mem = dataclasses.replace(_probed_memory(), shadow_seen=True, near_end=True, samples=samples, phase="slide")
    cmd, mem = decide(CFG, _obs(tip=(255.0, 200.0), target=(255.0, 200.0), ts=(255.0, 200.0)), mem)
    assert cmd.phase == "endgame" and mem.phase == "endgame"
    dv = _tip_step(cmd)
    floor = end[2] + CFG.min_clearance_mm
    assert v[2] + dv[2] >= floor - 1e-9 and dv[2] < 0.0
    assert mem.goal[2] == pytest.approx(end[2] + CFG.standoff_mm, abs=1e-3)


def test_a_light_ray_fit_too_uncertain_to_guard_licenses_no_descent():
    """Mid-slide with measured noise and a light-ray fit too uncertain to set a retinal floor: the descent
    is the visible gap's certificate, not unbounded (benchmark episode 255 touched the retina that way)."""
    from eyels.control.servo import _ray_fit, _thresholds

    cfg = ServoConfig(noise_px=2.0)  # expected keypoint noise: servo is noisy and careful
    v = rcm.tip_offset(JOINTS)
    end, w1 = v - np.array([0.0, 0.0, 4.0]), np.array([0.0, 0.0, -0.15])  # a steep ray, sampled far from its end
    samples = tuple((*(end + d * w1), d, 0.0, 0.0, 0.0, 0.02) for d in (-40.0, -30.0, -20.0))
    fit, unc = _ray_fit(cfg, _thresholds(cfg, 512), samples, noisy=True)
    assert fit is not None and fit.n == 3 and unc > cfg.noisy_max_unc_mm
    mem = _shadow_probed_memory(samples=samples, phase="slide")
    target = np.array([260.0, 280.0])  # retinal: the target shadow on the target
    u_t = (target - np.array([297.0, 25.0])) / np.linalg.norm(target - np.array([297.0, 25.0]))
    shadow = target + 20.0 * u_t  # beyond the target shadow along the light line: the servo wants to descend
    cmd, _ = decide(cfg, _obs(tip=(255.0, 288.0), shadow=tuple(shadow), target=tuple(target), ts=tuple(target)), mem)
    assert cmd.phase == "slide"
    dv = _tip_step(cmd)
    tip, light = np.array([255.0, 288.0]), np.array([297.0, 25.0])
    gap = float((shadow - tip) @ ((tip - light) / np.linalg.norm(tip - light)))  # ≈ 11 px
    h_cert = gap / (cfg.k_max_px_per_mm * 512 / 1024)
    assert -cfg.descent_frac * h_cert - 1e-9 <= dv[2] < 0.0


def test_floating_arrival_when_both_errors_vanish():
    mem = _shadow_probed_memory()
    cmd, _ = decide(CFG, _obs(tip=(260.0, 280.0), shadow=(300.0, 330.0)), mem)
    assert cmd.arrive
    cmd, _ = decide(CFG, _obs(tip=(262.0, 280.0), shadow=(300.0, 330.0)), mem)
    assert not cmd.arrive and cmd.is_motion


def test_floating_arrival_ignores_a_shadow_bias_across_the_light_line_only():
    # measured keypoints may be inconsistent (a segmenter's bias): across the light line no motion removes it
    mem = _shadow_probed_memory()
    u = np.array([260.0 - 297.0, 280.0 - 25.0])
    u /= np.linalg.norm(u)
    across, ts = np.array([-u[1], u[0]]), np.array([300.0, 330.0])
    cmd, _ = decide(CFG, _obs(tip=(260.0, 280.0), shadow=tuple(ts + 1.5 * across)), mem)
    assert cmd.arrive
    cmd, _ = decide(CFG, _obs(tip=(260.0, 280.0), shadow=tuple(ts + 1.5 * u)), mem)  # along: a depth error
    assert not cmd.arrive
    cmd, _ = decide(CFG, _obs(tip=(260.0, 280.0), shadow=tuple(ts + 10.0 * across)), mem)  # beyond on_ray_px
    assert not cmd.arrive


def test_along_line_samples_take_the_tight_threshold_along_the_light_line_only():
    from eyels.control.servo import _on_ray

    u = np.array([0.6, 0.8])
    across = np.array([-0.8, 0.6])
    # a 5 px offset across the line: a keypoint inconsistency, within the loose threshold
    assert _on_ray(5.0 * across, u, 2.0, 6.0, along_only=True)
    assert not _on_ray(5.0 * across, u, 2.0, 6.0, along_only=False)
    assert not _on_ray(7.0 * across, u, 2.0, 6.0, along_only=True)  # beyond the loose one
    # along the line it is a depth error: the tight threshold either way
    assert not _on_ray(3.0 * u, u, 2.0, 6.0, along_only=True)
    assert _on_ray(1.5 * u + 1.0 * across, u, 2.0, 6.0, along_only=True)


@pytest.mark.parametrize("on", [False, True])
def test_floating_endgame_counts_the_whole_light_ray_as_near_its_end(on):
    # a floating target: the tip on the light line far above the target, its shadow on the target shadow,
    # with a tip-shadow gap far beyond 3 × the occlusion radius
    cfg = dataclasses.replace(CFG, floating_endgame=on)
    mem = _shadow_probed_memory()
    light, target = np.array([297.0, 25.0]), np.array([260.0, 280.0])
    tip = target + 0.5 * (light - target)
    _, mem = decide(cfg, _obs(tip=tuple(tip), shadow=(300.0, 330.0)), mem)
    assert mem.last_gap > 3.0 * 34.0 / 2
    assert mem.near_end is on


def test_probe_missing_axes_probes_the_axis_no_recorded_move_covers():
    from eyels.control.servo import _probe_axis

    z, x, y = ((0.0, 0.0, -0.2), (0.0, 0.0)), ((0.2, 0.0, 0.0), (0.0, 0.0)), ((0.0, -0.2, 0.0), (0.0, 0.0))
    assert _probe_axis((), 0, 0.2) == 0
    assert _probe_axis((z, x), 2, 0.2) == 2  # y is missing
    # z, x, z (a y probe lost the shadow, the round began again): y, not z as k % 3 would give
    assert _probe_axis((z, x, z), 3, 0.2) == 2
    assert _probe_axis((x, y), 5, 0.2) == 0
    assert _probe_axis((z, x, y), 4, 0.2) == 1  # all covered: the plain round


@pytest.mark.parametrize("on", [False, True])
def test_probe_missing_axes_keeps_moves_that_do_not_span_yet(on):
    # three recorded shadow probes z, x, z: no Jacobian yet. Without the option they are dropped and probing
    # starts over at z; with it they are kept and the next probe goes along y
    cfg = dataclasses.replace(CFG, probe_missing_axes=on)
    mem = _probed_memory()
    z, x = ((0.0, 0.0, -0.2), (0.0, 3.0)), ((0.2, 0.0, 0.0), (12.0, 0.0))
    mem = dataclasses.replace(mem, probes_b=(z, x, z), probes_b_issued=3, shadow_seen=True)
    cmd, mem = decide(cfg, _obs(tip=(200.0, 200.0), shadow=(240.0, 260.0)), mem)
    assert cmd.phase == "probe_shadow" and mem.B is None
    assert len(mem.probes_b) == (3 if on else 0)
    dv = _tip_step(cmd)
    assert bool(abs(dv[1]) > 0.1) is on and bool(abs(dv[2]) > 0.1) is (not on)


@pytest.mark.parametrize("on", [False, True])
def test_floating_stub_shadow_counts_for_floating_targets_only(on):
    from eyels.control.robust import RobustConfig, RobustController
    from eyels.control.servo import ServoController, keeps_stub_shadow

    cfg = dataclasses.replace(CFG, floating_stub_shadow=on)
    stub = dataclasses.replace(_obs(shadow=(240.0, 300.0)), info={"shadow_stub": True})
    retinal = dataclasses.replace(stub, target_shadow=stub.target.copy())
    assert keeps_stub_shadow(cfg, stub) is on and keeps_stub_shadow(cfg, retinal) is False
    _, mem = decide(cfg, stub, _probed_memory())
    assert mem.shadow_seen is on
    _, mem = decide(cfg, retinal, _probed_memory())
    assert mem.shadow_seen is False
    # the robust wrapper (on for learned perception) passes the stub on exactly when servo keeps it
    seen = []
    ctrl = RobustController(ServoController(cfg), RobustConfig())
    inner_decide = ctrl.inner.decide
    ctrl.inner.decide = lambda o, m: (seen.append(o.shadow_tip is not None), inner_decide(o, m))[1]
    ctrl.decide(stub, ctrl.init_memory(stub))
    assert seen == [on]


def test_a_retinal_targets_rim_stub_counts_by_the_target_shadow_away_from_the_tip_with_the_option():
    """Benchmark 55 / 441 / 453: a retinal target 20–35 px (at 512) inside the rim, where the shadow's band leaves
    the view right behind its cap. With ``retinal_stub_px`` a rim stub counts while it lies that near the target
    shadow and that far from the cannula tip (nearer the tip the cannula covers part of its cap; far from the
    target shadow it is the shadow entering the view; a stub on the light line is no cap fit)."""
    from eyels.control.servo import keeps_stub_shadow

    base = _obs(tip=(200.0, 250.0), shadow=(255.0, 285.0), ts=(260.0, 280.0))  # 7 px from ts, 65 from the tip
    rim = dataclasses.replace(base, info={"shadow_stub": True, "shadow_stub_kind": "rim"})
    near_tip = dataclasses.replace(rim, tip=np.array([240.0, 275.0]))  # 18 px from the tip at 512: 36 at 1024
    far_ts = dataclasses.replace(rim, shadow_tip=np.array([300.0, 330.0]))  # 64 px from ts at 512
    on_line = dataclasses.replace(rim, info={"shadow_stub": True, "shadow_stub_kind": "light_line"})
    off = dataclasses.replace(CFG, floating_stub_shadow=True)
    on = dataclasses.replace(off, retinal_stub_px=60.0)
    assert keeps_stub_shadow(off, rim) is False and keeps_stub_shadow(on, rim) is True
    assert not any(keeps_stub_shadow(on, o) for o in (near_tip, far_ts, on_line))
    _, mem = decide(on, rim, _probed_memory())
    assert mem.shadow_seen is True
    _, mem = decide(on, on_line, _probed_memory())
    assert mem.shadow_seen is False
    with pytest.raises(ValueError, match="retinal_stub_px"):
        dataclasses.replace(CFG, retinal_stub_px=-1.0).validate()


def _light_line():
    """The default frame's light line at its target (260, 280): (the unit direction from the light, the unit across
    it, a retinal target shadow 0.3 px off the target, a tip on the line 30 % of the way back to the light), px."""
    light, target = np.array([297.0, 25.0]), np.array([260.0, 280.0])
    u = (target - light) / np.linalg.norm(target - light)
    return u, np.array([-u[1], u[0]]), target + np.array([0.0, 0.3]), target + 0.3 * (light - target)


def _across_line_frames() -> tuple[Observation, Observation]:
    """A segmenter's keypoints with the shadow on the light line's depth but 7 px (at 512) across it, beyond
    on_ray_px (6 px): (a floating target's frame with the tip on the target, a retinal target's frame with the tip
    on the light line short of it)."""
    _, across, ts_r, tip = _light_line()
    floating = _obs(tip=(260.0, 280.0), shadow=tuple(np.array([300.0, 330.0]) + 7.0 * across))
    retinal = _obs(tip=tuple(tip), shadow=tuple(ts_r + 7.0 * across), ts=tuple(ts_r))
    return floating, retinal


@pytest.mark.parametrize("kind,px", [("floating", 0.0), ("floating", 16.0), ("retinal", 0.0), ("retinal", 20.0)])
def test_an_across_line_bound_widens_one_kind_of_target_and_leaves_the_other_alone(kind, px):
    # floating_across_px (benchmark 139 / 414): within 16 px at 1024 the floating target arrives.
    # retinal_across_px (benchmark 143 / 154 / 401: by the target shadow the net's shadow tip lay 7–9 px at 512
    # across the light line, no sample, no progress, 1500 frames): within 20 px the retinal frame is a sample
    key = f"{kind}_across_px"
    cfg = dataclasses.replace(CFG, along_line_samples=True, tight_samples=True, **{key: px})
    mem = _shadow_probed_memory()
    floating, retinal = _across_line_frames()
    own, other = (floating, retinal) if kind == "floating" else (retinal, floating)
    cmd, m = decide(cfg, own, mem)
    if kind == "floating":
        assert cmd.arrive is (px > 0)
    else:
        assert len(m.samples) == len(mem.samples) + (1 if px else 0)
    assert decide(cfg, other, mem) == decide(dataclasses.replace(cfg, **{key: 0.0}), other, mem)
    with pytest.raises(ValueError, match=key):
        dataclasses.replace(cfg, **{key: -1.0}).validate()


@pytest.mark.parametrize("patience", [0, 2])
def test_floating_guard_patience_sets_aside_a_floor_the_shadow_keeps_asking_to_pass(patience):
    # a floating target whose light-ray fit ends 0.3 mm above the tip (its floor 0.2 mm above it), while the
    # shadow lies beyond the target shadow along the light line: the image asks for descent, the floor holds
    cfg = dataclasses.replace(CFG, floating_guard_patience=patience)
    v = rcm.tip_offset(JOINTS)
    end, w1 = v + np.array([0.0, 0.0, 0.3]), np.array([0.01, 0.0, -0.04])
    samples = tuple((*(end + d * w1), d, 0.0, 0.0, 0.0, 0.02) for d in (-60.0, -45.0, -32.0, -24.0, -18.0))
    mem = _shadow_probed_memory(samples=samples, phase="slide", latency=0)  # (a robot without latency: no waits)
    mem0 = mem
    light, target, ts = np.array([297.0, 25.0]), np.array([260.0, 280.0]), np.array([300.0, 330.0])
    u_t = (target - light) / np.linalg.norm(target - light)
    obs = _obs(tip=(255.0, 250.0), shadow=tuple(ts + 20.0 * u_t))
    phases = []
    for _ in range(4):
        cmd, mem = decide(cfg, obs, mem)
        phases.append(cmd.phase)
    assert phases[:2] == ["guard", "guard"]
    assert phases[2:] == (["slide", "slide"] if patience else ["guard", "guard"])
    dv = _tip_step(cmd)
    assert (dv[2] < 0.0) if patience else (dv[2] > 0.0)  # set aside: down, as the shadow asks; held: up to the floor
    # a retinal target's floor is never set aside
    ts_r = target + np.array([0.0, 0.3])
    mem_r = mem0
    obs_r = _obs(tip=(255.0, 250.0), shadow=tuple(ts_r + 20.0 * u_t), ts=tuple(ts_r))
    phases = []
    for _ in range(4):
        cmd, mem_r = decide(cfg, obs_r, mem_r)
        phases.append(cmd.phase)
    assert phases == ["guard"] * 4 and mem_r.guarded == 0  # (never counted: never set aside)


# --------------------------------------------------------------------------- closed loop on benchmark scenes


def _run(k: int, **ctrl):
    scene = _benchmark_scene(k)
    res = run_scene(scene, make_controller({"name": "servo", **ctrl}), OraclePerception(), max_steps=300)
    return scene, res


@pytest.mark.parametrize("kind", ["floating", "retinal"])
def test_converges_on_benchmark_scenes(kind):
    for k in _first_of_kind(kind, 3):
        scene, res = _run(k)
        assert res.outcome == "success", (k, res.reason)
        assert res.metrics["min_clearance"] > 0.0
        assert res.steps <= 60
        if kind == "floating":
            assert abs(res.metrics["dz"]) < 0.01
        else:
            assert abs(res.metrics["clearance"] - CFG.standoff_mm) < 0.05


def test_standoff_changes_where_it_stops():
    k = _first_of_kind("retinal", 1)[0]
    _, res = _run(k, standoff_mm=0.4, min_clearance_mm=0.2)
    assert res.outcome == "success" and res.metrics["clearance"] == pytest.approx(0.4, abs=0.05)


def test_extrapolated_retina_matches_the_truth():
    """The light ray's fitted end (trocar frame, from joints only) against the true target, before arrival."""
    errs = []
    for k in _first_of_kind("retinal", 4):
        scene = _benchmark_scene(k)
        op = SceneOracle()
        rng = np.random.default_rng(0)
        op.reset(scene, rng)
        robot = SimRobot(scene.rcm, scene.pose)
        ctrl = make_controller({"name": "servo"})
        mem = ctrl.init_memory(None)
        goal = None
        for _ in range(200):
            obs = dataclasses.replace(op.observe(scene.with_pose(robot.pose), rng), joints=robot.joints())
            cmd, mem = ctrl.decide(obs, mem)
            if mem.phase == "endgame" and goal is None:
                goal = np.array(mem.goal)
            if cmd.arrive or cmd.abort:
                break
            robot.move(cmd)
        assert goal is not None, k
        truth = np.asarray(scene.target.xyz) - np.asarray(scene.rcm) + [0.0, 0.0, CFG.standoff_mm]
        errs.append(abs(goal[2] - truth[2]))
    assert max(errs) < 0.05 and float(np.mean(errs)) < 0.03, errs


def test_unreachable_target_is_lost_not_stuck():
    """Scene 11 lies 22.6 mm from its trocar: with r_max 22 mm the robot cannot get there."""
    scene = _benchmark_scene(11)
    assert np.linalg.norm(np.asarray(scene.target.xyz) - scene.rcm) > 22.0
    res = run_scene(scene, make_controller({"name": "servo"}), OraclePerception(), max_steps=300,
                    robot={"r_max_mm": 22.0})
    assert res.outcome == "lost" and "joint limit" in res.reason


def test_retinal_floor_lies_above_both_light_ray_fits_with_measured_noise():
    """A curved light ray sampled far from its end: the careful (linear) fit ends lower than the plain
    (quadratic) one. With measured keypoint noise the floor's uncertainty lifts it above both; without
    noise (oracle keypoints) or with floor_two_fits off it is the fit's own."""
    from eyels.control.servo import ServoConfig, _ray_fit, _thresholds, _two_fits_unc

    end = np.array([1.0, -2.0, -17.5])
    w1, w2 = np.array([0.0, 0.0, -0.01]), np.array([0.0, 0.0, 1e-4])  # steeper far from the end
    d = -np.array([80.0, 70.0, 60.0, 50.0, 40.0, 30.0])
    P = end + d[:, None] * w1 + (d * d)[:, None] * w2
    samples = tuple((*p, float(q), 0.0, 0.0, 0.0, 0.01, 0.001, 0.05) for p, q in zip(P, d))
    cfg = ServoConfig()
    th = _thresholds(cfg, 512)
    careful, unc_c = _ray_fit(cfg, th, samples, noisy=True)
    plain, unc_p = _ray_fit(cfg, th, samples, noisy=False)
    assert careful.end[2] + unc_c < plain.end[2] + unc_p  # the linear fit extrapolates too low here
    u = _two_fits_unc(cfg, th, samples, True, careful, unc_c, sigma=0.5)
    assert careful.end[2] + u == pytest.approx(plain.end[2] + unc_p)
    assert _two_fits_unc(cfg, th, samples, True, careful, unc_c, sigma=0.05) == unc_c  # below two_fits_sigma_px
    capped = ServoConfig(two_fits_max_sigma_px=2.0)  # 1 px at 512
    assert _two_fits_unc(capped, th, samples, True, careful, unc_c, sigma=1.5) == unc_c
    assert _two_fits_unc(capped, th, samples, True, careful, unc_c, sigma=0.5) == u
    with pytest.raises(ControlConfigError, match="two_fits_max_sigma_px"):
        ServoConfig(two_fits_max_sigma_px=0.1).validate()
    off = ServoConfig(floor_two_fits=False)
    assert _two_fits_unc(off, th, samples, True, careful, unc_c, sigma=0.5) == unc_c
    # an other fit less certain than two_fits_max_alt_unc_mm is not used; within it, it is
    assert _two_fits_unc(ServoConfig(two_fits_max_alt_unc_mm=0.5 * unc_p), th, samples, True, careful, unc_c,
                         sigma=0.5) == unc_c
    assert _two_fits_unc(ServoConfig(two_fits_max_alt_unc_mm=2.0 * unc_p), th, samples, True, careful, unc_c,
                         sigma=0.5) == u
    with pytest.raises(ControlConfigError, match="two_fits_max_alt_unc_mm"):
        ServoConfig(two_fits_max_alt_unc_mm=-1.0).validate()
    # the plain fit already the higher: unchanged
    assert _two_fits_unc(cfg, th, samples, False, plain, unc_p, sigma=0.5) == unc_p


def _ray_samples(end, w1, ds) -> tuple:
    """Exact light-ray sample rows along end + d·w1 (mm) at image distances ``ds`` (px): no offset, 0.02 mm std,
    taken along the ray (not in the endgame)."""
    return tuple((*(end + d * w1), d, 0.0, 0.0, 0.0, 0.02, 0.0, 0.0, 0.0) for d in ds)


def _retinal_endgame():
    """A retinal target's endgame: a light-ray fit ending 0.3 mm below the tip, from samples 24–60 px (0.96–2.4 mm
    above that end); (end, samples, memory, target px, the light line's unit direction)."""
    v = rcm.tip_offset(JOINTS)
    end, w1 = v - np.array([0.0, 0.0, 0.3]), np.array([0.01, 0.0, -0.04])
    samples = _ray_samples(end, w1, (-60.0, -45.0, -32.0, -24.0))
    mem = _shadow_probed_memory(near_end=True, samples=samples, phase="endgame")
    target, light = np.array([260.0, 280.0]), np.array([297.0, 25.0])
    return end, samples, mem, target, (target - light) / np.linalg.norm(target - light)


@pytest.mark.parametrize("on", [False, True])
def test_endgame_samples_take_the_shadow_beyond_the_target_as_a_sample_at_the_end(on):
    """Endgame, retinal target, the tip's image on the target and its shadow 14 px beyond it along the light line:
    with ``endgame_samples`` a light-ray sample at d = 0 (flagged as the endgame's) whose offset lies along the
    camera ray; without it none. A shadow off the light line gives none either way."""
    cfg = dataclasses.replace(CFG, endgame_samples=on)
    end, samples, mem, target, u_t = _retinal_endgame()
    _, out = decide(cfg, _obs(tip=tuple(target), shadow=tuple(target + 14.0 * u_t), target=tuple(target),
                              ts=tuple(target)), mem)
    assert len(out.samples) == len(samples) + (1 if on else 0)
    if on:
        new = out.samples[-1]
        assert abs(new[3]) < 1e-9 and new[10] == 1.0 and np.linalg.norm(new[4:7]) > 0.0
    across = np.array([-u_t[1], u_t[0]])
    _, off = decide(cfg, _obs(tip=tuple(target), shadow=tuple(target + 14.0 * u_t + 10.0 * across),
                              target=tuple(target), ts=tuple(target)), mem)
    assert len(off.samples) == len(samples)


def _floating_endgame():
    """A floating target's endgame on a light-ray fit ending 0.3 mm below the tip (``_retinal_endgame``'s), its
    target shadow 60 px beyond the target along the light line; (fit end, memory, target, target shadow, u_t)."""
    end, _, mem, target, u_t = _retinal_endgame()
    return end, mem, target, target + 60.0 * u_t, u_t


def test_a_floating_endgame_shadow_seen_beyond_the_target_shadow_lowers_the_goal():
    """Floating endgame, the tip's image on the target: a shadow 20 px (at 512) beyond the target shadow along the
    light line puts the goal 20 / k_z below the tip (k_z from the shadow's Jacobian: 0.6 mm here, below the fit's
    0.3), and the next frame without a shadow keeps it; off, or with the shadow short of the target shadow, or a stub,
    the goal stays the fit's end."""
    on = dataclasses.replace(CFG, floating_endgame_shadow_px=12.0)
    end, mem, target, ts, u_t = _floating_endgame()
    v = rcm.tip_offset(JOINTS)
    beyond = _obs(tip=tuple(target), shadow=tuple(ts + 20.0 * u_t), target=tuple(target), ts=tuple(ts))
    _, out = decide(on, beyond, mem)
    k_z = 20.0 / (v[2] - out.goal[2])
    assert out.endgame_goal_z == pytest.approx(out.goal[2]) and out.goal[2] < end[2] - 0.1
    assert 20.0 < k_z < 60.0  # (B's k_z along the camera ray: a plausible px per mm)
    _, later = decide(on, _obs(tip=tuple(target), shadow=None, target=tuple(target), ts=tuple(ts)), out)
    assert later.goal[2] == pytest.approx(out.goal[2])
    _, off = decide(CFG, beyond, mem)
    assert off.goal[2] == pytest.approx(end[2]) and off.endgame_goal_z is None
    short = _obs(tip=tuple(target), shadow=tuple(ts - 20.0 * u_t), target=tuple(target), ts=tuple(ts))
    _, s_out = decide(on, short, mem)
    assert s_out.goal[2] == pytest.approx(end[2]) and s_out.endgame_goal_z is None
    stub = dataclasses.replace(beyond, info={"shadow_stub_kind": "light_line_cap"})
    _, st_out = decide(on, stub, mem)
    assert st_out.goal[2] == pytest.approx(end[2])
    with pytest.raises(ControlConfigError, match="floating_endgame_shadow_px"):
        dataclasses.replace(CFG, floating_endgame_shadow_px=-1.0).validate()


@pytest.mark.parametrize("on", [False, True])
def test_retinal_cert_check_drops_a_light_ray_fit_ending_above_the_certified_retina(on):
    """A retinal target, a light-ray fit whose end lies 0.1 mm below the tip while the shadow shows 60 px from the
    tip (at 512: the retina at least 60 / k_max = 1 mm below it). With ``retinal_cert_check`` the fit sets no goal
    (the slide goes on, on the gap's certificate); without it its goal stands, and with the tip already below the floor
    it lands there, on the joints (benchmark episode 265: 2.7 mm above the retina)."""
    cfg = dataclasses.replace(CFG, retinal_cert_check=on)
    v = rcm.tip_offset(JOINTS)
    end, w1 = v - np.array([0.0, 0.0, 0.1]), np.array([0.01, 0.0, -0.002])
    samples = _ray_samples(end, w1, (-60.0, -45.0, -32.0, -24.0))
    mem = _shadow_probed_memory(samples=samples, phase="slide")
    target, light = np.array([260.0, 280.0]), np.array([297.0, 25.0])
    u_t = (target - light) / np.linalg.norm(target - light)
    tip = target - 60.0 * u_t  # on the light line, 60 px short of the target; its shadow on the target
    cmd, out = decide(cfg, _obs(tip=tuple(tip), shadow=tuple(target), target=tuple(target), ts=tuple(target)), mem)
    assert (out.goal is None) is on
    assert (cmd.phase == "endgame") is not on


def test_a_retinal_noise_floor_applies_to_retinal_targets_only():
    cfg = ServoConfig(retinal_noise_floor_px=0.2).validate()
    assert noise_floor_px(cfg, retinal=True) == 0.2 and noise_floor_px(cfg, retinal=False) == cfg.noise_floor_px
    default = ServoConfig()
    assert noise_floor_px(default, retinal=True) == noise_floor_px(default, retinal=False) == default.noise_floor_px
    with pytest.raises(ControlConfigError, match="retinal_noise_floor_px"):
        ServoConfig(retinal_noise_floor_px=-0.1).validate()


def test_extrapolation_unc_is_a_fraction_of_the_extrapolated_height_ramped_by_the_nearest_sample():
    """``extrapolation_unc``: ``extrap_unc_frac`` × the height below the lowest sample (1 mm here: the samples
    descend 0.01 mm per px, the nearest 100 px from the end, a 50 px span: no ramp), a quarter of it with the
    nearest sample at 1/8 of a 100 px span (2 · 12.5 / 100), and 0 when off."""
    end, w1 = np.array([0.0, 0.0, -10.0]), np.array([0.0, 0.0, 0.01])
    far = _ray_samples(end, w1, (100.0, 125.0, 150.0))
    near = _ray_samples(end, w1, (12.5, 60.0, 112.5))
    on = dataclasses.replace(CFG, extrap_unc_frac=0.15)
    for samples, want in ((far, 0.15 * 1.0), (near, 0.15 * 0.125 * 0.25)):
        S_ = np.array(samples)
        fit = depth.fit_ray_end(S_[:, :3], S_[:, 3], quadratic_min_n=10**9)
        assert extrapolation_unc(on, samples, fit) == pytest.approx(want, rel=1e-6)
        assert extrapolation_unc(CFG, samples, fit) == 0.0
    with pytest.raises(ControlConfigError, match="extrap_unc_frac"):
        dataclasses.replace(CFG, extrap_unc_frac=1.5).validate()


def test_extrap_unc_frac_raises_the_retinal_goal_above_a_long_extrapolation():
    """A retinal target in the endgame, its light-ray fit ending 0.3 mm below the tip from samples 0.96–2.4 mm
    above that end: with ``extrap_unc_frac`` 0.15 the floor (and the goal on it) lies at least 0.15 × 0.96 mm plus
    the clearance above the end — higher than the linear fit's own 5 % give without it (benchmark episode 513:
    a fit 0.19 mm too low from samples 1.8–3.4 mm above the retina)."""
    end, samples, mem, target, u_t = _retinal_endgame()
    obs = _obs(tip=tuple(target), shadow=tuple(target + 14.0 * u_t), target=tuple(target), ts=tuple(target))
    goals = {}
    for frac in (0.0, 0.15):
        _, out = decide(dataclasses.replace(CFG, extrap_unc_frac=frac), obs, mem)
        goals[frac] = np.array(out.goal)
    assert goals[0.15][2] >= end[2] + CFG.min_clearance_mm + 0.15 * 0.96 - 1e-6
    assert goals[0.15][2] > goals[0.0][2] + 0.05


def test_retinal_perspective_mm_fits_a_retinal_targets_light_ray_in_perspective():
    """Light-ray samples on a line seen from 112 mm above its end (d = its image distance, w1_z·d / 112 of bend):
    with ``retinal_perspective_mm`` = 112 a retinal target's fit ends on the end (the free d² term, fitted once the
    samples cover the way, does not), and a floating target's fit keeps the d² term."""
    from eyels.control.servo import _ray_fit, _thresholds

    end, samples, mem, target, u_t = _retinal_endgame()
    w1 = np.array([0.01, 0.0, -0.04])
    ds = np.array([-60.0, -50.0, -40.0, -32.0, -24.0, -18.0, -12.0])
    bent = tuple((*(end + d / (1.0 + w1[2] * d / 112.0) * w1), d, 0.0, 0.0, 0.0, 0.02, 0.0, 0.0, 0.0) for d in ds)
    th = _thresholds(CFG, 512)
    persp, _ = _ray_fit(CFG, th, bent, perspective_mm=112.0)
    plain, _ = _ray_fit(CFG, th, bent)
    assert not persp.quadratic and plain.quadratic
    np.testing.assert_allclose(persp.end, end, atol=1e-6)
    assert abs(plain.end[2] - end[2]) > 1e-4
    mem = dataclasses.replace(mem, samples=bent)
    cfg = dataclasses.replace(CFG, retinal_perspective_mm=112.0)
    goals = {}
    for name, c in (("on", cfg), ("off", CFG)):
        for kind, ts in (("retinal", target), ("floating", target + 40.0 * u_t)):
            _, out = decide(c, _obs(tip=tuple(target), shadow=None, target=tuple(target), ts=tuple(ts)), mem)
            goals[name, kind] = None if out.goal is None else np.array(out.goal)
    assert goals["on", "floating"] is not None and np.array_equal(goals["on", "floating"], goals["off", "floating"])
    assert goals["on", "retinal"] is not None and not np.array_equal(goals["on", "retinal"], goals["off", "retinal"])


@pytest.mark.parametrize("tight", [False, True])
def test_tight_samples_keep_a_low_lights_light_ray_samples_on_the_ray(tight):
    """Benchmark scene 203 under the robustness sweep's light (−1, 2, −3): B is probed near the light's height,
    the loose threshold samples a slide that trails the target shadow by 4.4 px and the fit ends 0.17 mm below the
    retina (a contact); with the tight one (the default) the samples wait for the shadow and it lands."""
    from eyels.studies.robustness import light_scene

    assert CFG.tight_samples
    scene = light_scene(_benchmark_scene(203), "light_4", 203, S.SceneConfig())
    res = run_scene(scene, make_controller({"name": "servo", "tight_samples": tight}), OraclePerception(),
                    max_steps=300)
    if tight:
        assert res.outcome == "success", res.reason
        assert abs(res.metrics["clearance"] - CFG.standoff_mm) < 0.05
    else:
        assert res.outcome == "contact", res.reason


def test_tight_samples_bound_the_shadows_along_line_error_only():
    """With exact keypoints tight_samples bounds a sample's along-line shadow error by sample_px (2 px at 512, the
    depth error) and leaves its across-line part to on_ray_px (6 px): the net's keypoints, judged exact below the noise
    floor, lie a few px across the line (a stalled demo otherwise)."""
    u, across, ts_r, tip = _light_line()
    mem = _shadow_probed_memory()

    def new_samples(cfg, offset) -> int:
        obs = _obs(tip=tuple(tip), shadow=tuple(ts_r + offset), ts=tuple(ts_r))
        return len(decide(cfg, obs, mem)[1].samples) - len(mem.samples)

    loose = dataclasses.replace(CFG, tight_samples=False)
    assert new_samples(CFG, 4.0 * across) == 1 and new_samples(loose, 4.0 * across) == 1
    assert new_samples(CFG, 4.0 * u) == 0 and new_samples(loose, 4.0 * u) == 1
    assert new_samples(CFG, 1.0 * u) == 1
