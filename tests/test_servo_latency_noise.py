"""Servo under latency, keypoint noise and actuation noise: the estimators and the closed-loop behaviour."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from eyels import geometry as g
from eyels import scene as S
from eyels.runner import run_scene
from eyels.control import depth, jacobian, projective, rcm
from eyels.control.registry import make_controller
from eyels.control.servo import ServoConfig, ServoController, ServoMemory
from eyels.control.shield import ShieldConfig, ShieldMemory, apply, certify, limits
from eyels.perception.noisy import NoisyPerception
from eyels.contracts import Command, Observation
from eyels.sim.oracle import OraclePerception
from eyels.sim.robot import RobotConfig

JOINTS = (12.0, -5.0, 40.0)
SHIELD = ShieldConfig()
LIGHT = np.array([297.0, 25.0])


def _scene(k: int) -> S.Scene:
    return S.sample_scene(S.episode_rng(S.BENCHMARK_SEED, k), S.SceneConfig())


def _obs(tip=(200.0, 250.0), joints=JOINTS, shadow=None) -> Observation:
    return Observation(size=512, tip=np.array(tip, float), tip_dir=np.array([1.0, 0.0]),
                       shadow_tip=None if shadow is None else np.array(shadow, float),
                       shadow_dir=None if shadow is None else np.array([1.0, 0.0]), target=np.array([260.0, 280.0]),
                       target_shadow=np.array([300.0, 330.0]), light_tip=LIGHT, trocar=np.array([-230.0, 255.0]),
                       joints=joints)


def _step(obs: Observation, mem: ServoMemory, smem: ShieldMemory = ShieldMemory(),
          cfg: ServoConfig = ServoConfig()) -> tuple[Command, ServoMemory, ShieldMemory]:
    """One frame of the core servo inside the shield (as the robust wrapper runs it past its gate)."""
    core = ServoController(cfg)
    cert, smem = certify(SHIELD, smem, obs)
    mem, p = core.plan(obs, mem, cert)
    lim = limits(SHIELD, cert, core.safety(mem, p), float(rcm.tip_offset(obs.joints)[2]))
    cmd, mem = core.act(obs, mem, p, lim)
    out = apply(SHIELD, cmd, obs.joints, lim)
    return out, (mem if out is cmd else core.commanded(mem, out)), smem


def _after(q, cmd):
    return (q[0] + cmd.d_r_mm, q[1] + cmd.d_azimuth_deg, q[2] + cmd.d_polar_deg)


# --------------------------------------------------------------------------- estimators


def _camera_samples(n, noise, seed=0):
    sc = _scene(0)
    rcm_ = np.asarray(sc.rcm)
    rng = np.random.default_rng(seed)
    v0 = g.tip_position(rcm_, sc.pose) - rcm_
    V = v0 + rng.uniform(-1.5, 1.5, (n, 3))
    U = np.array([g.project(sc.camera, rcm_ + v) for v in V])
    return sc, rcm_, V, U, U + rng.normal(0.0, noise, U.shape)


def test_projective_fit_is_exact_without_noise_and_measures_the_noise():
    sc, rcm_, V, U, _ = _camera_samples(30, 0.0)
    fit = projective.fit_projective(V, U)
    assert fit.sigma_px < 0.05
    v = V.mean(axis=0) + np.array([0.3, -0.2, 0.4])
    np.testing.assert_allclose(fit.predict(v), g.project(sc.camera, rcm_ + v), atol=0.05)
    J = np.array([(g.project(sc.camera, rcm_ + v + e * 1e-4) - g.project(sc.camera, rcm_ + v - e * 1e-4)) / 2e-4
                  for e in np.eye(3)]).T
    np.testing.assert_allclose(fit.jacobian(v), J, rtol=0.02, atol=0.2)
    # with 2 px noise: σ is measured, and the model's prediction beats a single measurement
    _, _, V, U, Un = _camera_samples(120, 2.0, seed=1)
    fit = projective.fit_projective(V, Un)
    assert 1.6 < fit.sigma_px < 2.4
    err = np.linalg.norm(np.array([fit.predict(v) for v in V[:20]]) - U[:20], axis=1)
    assert float(np.median(err)) < 1.0 and fit.se(V[0]) < 1.5
    assert projective.fit_projective(V[:7], Un[:7]) is None  # under-determined


def test_camera_ray_maps_to_its_pixel_and_line_ray_end_finds_the_crossing():
    sc, rcm_, V, U, _ = _camera_samples(30, 0.0)
    fit = projective.fit_projective(V, U)
    px = np.array([250.0, 300.0])
    p0, d = projective.camera_ray(fit, px)
    for t in (-3.0, 0.0, 2.0):
        np.testing.assert_allclose(fit.predict(p0 + t * d), px, atol=1e-6)
    # a line through a known point of that ray, sampled with small noise: the crossing is that point
    X = p0 + 1.0 * d
    u = np.array([0.3, 0.2, -0.93]) / np.linalg.norm([0.3, 0.2, -0.93])
    pts = X + np.outer(np.linspace(-4.0, -1.0, 12), u)
    end, se, sin = projective.line_ray_end(pts, np.full(12, 0.002), (p0, d))
    np.testing.assert_allclose(end, X, atol=1e-6)
    assert 0.0 < sin <= 1.0 and np.all(se > 0)
    # nearly parallel lines meet uncertainly
    _, se_par, sin_par = projective.line_ray_end(X + np.outer(np.linspace(-4, -1, 12), d + 0.05 * u),
                                                 np.full(12, 0.002), (p0, d))
    assert sin_par < 0.1 and se_par[2] > 5 * se[2]


def test_local_affine_fit_recovers_an_affine_map_and_averages_noise():
    rng = np.random.default_rng(2)
    J = np.array([[40.0, 3.0, -8.0], [-2.0, -45.0, 10.0]])
    f0 = np.array([100.0, 200.0])
    V = rng.normal(0.0, 0.3, (60, 3))
    F = f0 + V @ J.T + rng.normal(0.0, 2.0, (60, 2))
    f, Jf, se = jacobian.local_affine_fit(V, F, np.zeros(3), sigma=2.0, curvature=1e-6)
    assert np.linalg.norm(f - f0) < 1.5 and se < 0.5
    np.testing.assert_allclose(Jf, J, atol=4.0)


def test_ray_fit_sample_sigma_propagates_linearly():
    d = np.linspace(-60.0, -15.0, 8)
    P = np.outer(d, [0.01, 0.0, -0.05]) + np.array([1.0, 2.0, -17.0])
    a = depth.fit_ray_end(P, d, quadratic_min_n=10**9, sample_sigma=np.full(8, 0.01))
    b = depth.fit_ray_end(P, d, quadratic_min_n=10**9, sample_sigma=np.full(8, 0.02))
    assert a.end_se_noise[2] > 0 and b.end_se_noise[2] == pytest.approx(2 * a.end_se_noise[2], rel=1e-6)
    np.testing.assert_allclose(a.end, [1.0, 2.0, -17.0], atol=1e-9)


# --------------------------------------------------------------------------- latency, frame by frame


def test_a_frame_that_cannot_show_the_last_move_is_waited_out():
    cmd, mem, smem = _step(_obs(), ServoMemory())  # the first probe
    assert cmd.is_motion and cmd.phase == "probe"
    # the robot has latency: the next frame still shows the old joints -> hold, no decision
    cmd2, mem2, smem2 = _step(_obs(), mem, smem)
    assert cmd2.phase == "wait" and not cmd2.is_motion and mem2.waits == 1
    assert len(mem2.tip_samples) == 2  # (the still frame is one more sample of the old pose)
    # now the move shows: a decision again, and the latency is known
    cmd3, mem3, _ = _step(_obs(joints=_after(JOINTS, cmd)), mem2, smem2)
    assert cmd3.phase == "probe" and cmd3.is_motion and mem3.latency == 1 and mem3.waits == 0
    # a robot without latency never waits: a frame with unchanged joints after a move goes to the stall check
    cmd4, mem4, _ = _step(_obs(), dataclasses.replace(mem, latency=0), smem)
    assert cmd4.phase != "wait" and mem4.stalled_frames == 1
    # at most max_latency_frames waits: then the frame is decided on
    waited = dataclasses.replace(mem2, waits=ServoConfig().max_latency_frames)
    assert _step(_obs(), waited, smem2)[0].phase != "wait"


def _lowered(q, dz: float):
    dr, dp, dh = rcm.joint_step(q, np.array([0.0, 0.0, -dz]))
    return q[0] + dr, q[1] + dh, q[2] + dp


def test_lost_shadow_descends_only_within_the_last_visible_certificate():
    """The shadow seen 120 px beyond the tip (2 mm certified), then gone 1.7 mm lower: the shield's dead reckoning
    certifies 0.3 mm, so the search descends at most descent_frac × 0.3 mm; never seen, the rim's certificate alone
    lets it go deeper."""
    A = np.array([[41.0, 0.0, 0.5], [0.0, -41.0, 0.1]])
    tip = np.array([255.0, 200.0])
    u = g.unit_2d(tip - LIGHT)
    _, seen = certify(SHIELD, ShieldMemory(), _obs(tip=tuple(tip), shadow=tuple(tip + 120.0 * u)))
    q = _lowered(JOINTS, 1.7)
    mem = ServoMemory(A=tuple(A.ravel()), probes_a=((0,) * 3,) * 3, shadow_seen=True, last_gap=120.0,
                      phase="slide", shadow_gone=5)
    cmd, _, _ = _step(_obs(tip=tuple(tip), joints=q), mem, seen)
    assert cmd.phase == "shadow_lost"
    v = rcm.tip_offset(q)
    dv = rcm.tip_offset(_after(q, cmd)) - v
    assert -SHIELD.descent_frac * 0.3 - 1e-9 <= dv[2] < -0.05
    blind, _, _ = _step(_obs(tip=tuple(tip), joints=q), mem, ShieldMemory())
    assert rcm.tip_offset(_after(q, blind))[2] - v[2] < dv[2] - 0.05  # the rim certificate alone goes deeper


# --------------------------------------------------------------------------- closed loop


def _run(k, perception, robot=RobotConfig(), steps=1500, **ctrl):
    return run_scene(_scene(k), make_controller({"name": "servo", **ctrl}), perception, max_steps=steps,
                     robot=dataclasses.asdict(robot), seed=1926, episode=k)


@pytest.mark.parametrize("k", [0, 4])
def test_latency_costs_frames_not_precision(k):
    base = _run(k, OraclePerception())
    lag = _run(k, OraclePerception(), RobotConfig(latency_frames=1))
    assert base.outcome == lag.outcome == "success"
    assert lag.steps >= 1.5 * base.steps
    assert abs(lag.metrics["dz"] - base.metrics["dz"]) < 0.01


def test_two_px_noise_and_one_frame_latency_land_without_contact():
    for k in (1, 2, 5):
        res = _run(k, NoisyPerception(OraclePerception(), noise_px=2.0), RobotConfig(latency_frames=1))
        assert res.outcome == "success", (k, res.reason)
        assert res.metrics["min_clearance"] > 0.02
        if res.kind == "floating":
            assert abs(res.metrics["dz"]) < 0.2
        else:
            assert 0.02 < res.metrics["clearance"] < 0.6


def test_noise_is_measured_from_the_tip_model():
    sc = _scene(1)
    ctrl = make_controller({"name": "servo"})
    noisy = run_scene(sc, ctrl, NoisyPerception(OraclePerception(), noise_px=2.0), max_steps=25)
    assert 1.3 < noisy.memory.sigma < 2.8
    exact = run_scene(sc, ctrl, OraclePerception(), max_steps=20)  # oracle keypoints: no noise measured
    assert exact.memory.sigma < 0.1


def test_actuation_noise_is_measured_and_keeps_clear():
    res = _run(3, OraclePerception(), RobotConfig(noise_frac=0.2))
    assert res.outcome == "success" and res.metrics["min_clearance"] > 0.0
    assert math.isfinite(res.metrics["dz"])
