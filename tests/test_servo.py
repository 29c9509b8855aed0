"""The servo controller: helpers, each phase / safety branch on constructed observations (the core inside the
shield), the phase table, and convergence on benchmark scenes."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import pytest

from eyels import geometry as g
from eyels import scene as S
from eyels.contracts import Command, Observation, ShadowQuality, TargetKind, TaskSpec, View
from eyels.control import depth, jacobian, rcm
from eyels.control.base import ControlConfigError
from eyels.control.registry import make_controller
from eyels.control.servo import TRANSITIONS, Phase, ServoConfig, ServoController, ServoMemory, keeps_stub
from eyels.control.servo import law
from eyels.control.servo.estimator import estimate, on_ray
from eyels.control.servo.fit import extrapolation_unc, gap_floor, ray_fit, retinal_floor
from eyels.control.servo.phases import cert_check, next_phase
from eyels.control.shield import (Certificate, Limits, ShieldConfig, ShieldMemory, apply, certify, hidden_below_px,
                                  limits)
from eyels.geometry import ray_exit_distance
from eyels.runner import run_scene
from eyels.sim.oracle import OraclePerception
from eyels.sim.robot import SimRobot
from eyels.studies.robustness import light_scene
from helpers import SceneOracle, task_of

CFG = ServoConfig()
SHIELD = ShieldConfig()
JOINTS = (12.0, -5.0, 40.0)
VIEW = View(512, (255.5, 255.5), 243.2)
FLOATING, RETINAL = TaskSpec(TargetKind.FLOATING, VIEW), TaskSpec(TargetKind.RETINAL, VIEW)
K_MAX = SHIELD.k_max_px_per_mm * 512 / 1024  # the shield's px per mm of height at 512 px


def _obs(tip=(200.0, 250.0), shadow=None, joints=JOINTS, target=(260.0, 280.0), ts=(300.0, 330.0),
         light=(297.0, 25.0), trocar=(-230.0, 255.0), size=512, quality=None, gap_px=None) -> Observation:
    return Observation(size=size, tip=None if tip is None else np.array(tip, float),
                       tip_dir=None if tip is None else np.array([1.0, 0.0]),
                       shadow_tip=None if shadow is None else np.array(shadow, float),
                       shadow_dir=None if shadow is None else np.array([1.0, 0.0]),
                       target=np.array(target, float), target_shadow=np.array(ts, float),
                       light_tip=np.array(light, float), trocar=np.array(trocar, float), joints=joints,
                       shadow_quality=quality, shadow_gap_px=gap_px)


@dataclass
class Step:
    cmd: Command  # what left the shield
    mem: ServoMemory
    smem: ShieldMemory
    lim: Limits | None
    core: Command  # what the core's law asked for


def _step(obs: Observation, mem: ServoMemory, smem: ShieldMemory = ShieldMemory(), cfg: ServoConfig = CFG,
          shield: ShieldConfig = SHIELD) -> Step:
    """One frame of the core servo inside the shield, as :class:`RobustController` runs it past its gate: certify,
    plan, the limits of the plan's safety, the phase's law, the shield's cut (and the core told of it)."""
    core = ServoController(cfg)
    cert, smem = certify(shield, smem, obs)
    mem, p = core.plan(obs, mem, cert)
    z = None if obs.joints is None else float(rcm.tip_offset(obs.joints)[2])
    lim = limits(shield, cert, core.safety(mem, p), z)
    raw, mem = core.act(obs, mem, p, lim)
    out = apply(shield, raw, obs.joints, lim)
    if out is not raw:
        mem = core.commanded(mem, out)
    return Step(out, mem, smem, lim, raw)


def _benchmark_scene(k: int) -> S.Scene:
    return S.sample_scene(S.episode_rng(S.BENCHMARK_SEED, k), S.SceneConfig())


def _first_of_kind(kind: str, n: int) -> list[int]:
    out = [k for k in range(40) if _benchmark_scene(k).target.kind == kind]
    return out[:n]


def _after(q, cmd):
    return (q[0] + cmd.d_r_mm, q[1] + cmd.d_azimuth_deg, q[2] + cmd.d_polar_deg)


def _tip_step(cmd, q=JOINTS) -> np.ndarray:
    """The tip's displacement (mm, trocar frame) that ``cmd`` makes from ``q``."""
    return rcm.tip_offset(_after(q, cmd)) - rcm.tip_offset(q)


def _probed_memory(retinal: bool = False, **kw) -> ServoMemory:
    """A memory whose tip Jacobian is known (≈ an orthographic microscope, 41 px/mm)."""
    A = np.array([[41.0, 0.0, 0.5], [0.0, -41.0, 0.1]])
    return ServoMemory(retinal=retinal, A=tuple(A.ravel()), probes_a=((0,) * 3,) * 3, **kw)


def _shadow_probed_memory(retinal: bool = False, **kw) -> ServoMemory:
    """``_probed_memory`` with the shadow's Jacobian known too and the shadow seen (``kw``: more fields)."""
    B = np.array([[60.0, 0.0, 20.0], [0.0, -60.0, 30.0]])
    return dataclasses.replace(_probed_memory(retinal), B=tuple(B.ravel()), probes_b=((0,) * 3,) * 3,
                               shadow_seen=True, **kw)


def _seen_shield(gap: float, shield: ShieldConfig = SHIELD, q=JOINTS, tip=(255.0, 200.0)) -> ShieldMemory:
    """The shield's memory of a shadow seen ``gap`` px beyond the tip along the light line at joints ``q`` (which
    certified gap / k_max mm there)."""
    tip = np.asarray(tip, float)
    u = g.unit_2d(tip - np.array([297.0, 25.0]))
    cert, smem = certify(shield, ShieldMemory(), _obs(tip=tuple(tip), shadow=tuple(tip + gap * u), joints=q))
    assert cert.visible and cert.h == pytest.approx(gap / K_MAX)
    return smem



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


def test_waypoint_reach_bounds():
    t = np.array([255.5, 200.0])
    far, near = t + np.array([0.0, -200.0]), t + np.array([0.0, -80.0])  # the light tip's image, px at 512
    assert law.waypoint_reach(CFG, 512, t, far) == pytest.approx(0.3 * 200.0)  # waypoint_frac
    assert law.waypoint_reach(CFG, 512, t, near) == pytest.approx(40.0)  # at most waypoint_max_frac (0.5) of the way
    wide = dataclasses.replace(CFG, waypoint_max_frac=0.9)
    assert law.waypoint_reach(wide, 512, t, near) == pytest.approx(50.0)  # waypoint_min_px (100 at 1024)
    assert law.waypoint_reach(wide, 512, t, far) == pytest.approx(0.3 * 200.0)


def test_on_ray_bounds_along_the_light_line_tightly_and_across_it_loosely():
    u = np.array([0.6, 0.8])
    across = np.array([-0.8, 0.6])
    # a 5 px offset across the line: a keypoint inconsistency, within the loose bound
    assert on_ray(5.0 * across, u, 2.0, 6.0)
    assert not on_ray(7.0 * across, u, 2.0, 6.0)  # beyond the loose one
    # along the line it is a depth error: the tight bound
    assert not on_ray(3.0 * u, u, 2.0, 6.0)
    assert on_ray(1.5 * u + 1.0 * across, u, 2.0, 6.0)


def test_probe_axis_probes_the_axis_no_recorded_move_covers():
    z, x, y = ((0.0, 0.0, -0.2), (0.0, 0.0)), ((0.2, 0.0, 0.0), (0.0, 0.0)), ((0.0, -0.2, 0.0), (0.0, 0.0))
    assert law.probe_axis((), 0, 0.2) == 0
    assert law.probe_axis((z, x), 2, 0.2) == 2  # y is missing
    # z, x, z (a y probe lost the shadow, the round began again): y, not z as k % 3 would give
    assert law.probe_axis((z, x, z), 3, 0.2) == 2
    assert law.probe_axis((x, y), 5, 0.2) == 0
    assert law.probe_axis((z, x, y), 4, 0.2) == 1  # all covered: the plain round


# --------------------------------------------------------------------------- config


def test_config_is_validated_by_name():
    ctrl = make_controller({"name": "servo"})
    assert ctrl.name == "servo" and isinstance(ctrl.core, ServoController)
    with pytest.raises(ControlConfigError, match="standoff_mm"):
        make_controller({"name": "servo", "standoff_mm": -1.0})
    with pytest.raises(ControlConfigError, match="unknown controller config key"):
        make_controller({"name": "servo", "stand_off": 0.1})
    with pytest.raises(ControlConfigError, match="max_step_mm"):  # the step bound is the shield's
        make_controller({"name": "servo", "shield": {"max_step_mm": 5.0}})
    with pytest.raises(ControlConfigError, match="waypoint_max_frac"):
        ServoConfig(waypoint_max_frac=0.2).validate()  # below waypoint_frac
    with pytest.raises(ControlConfigError, match="min_clearance_mm"):
        ServoConfig(standoff_mm=0.05, min_clearance_mm=0.08).validate()  # a floor above the standoff
    with pytest.raises(ControlConfigError, match="sample_patience"):
        ServoConfig(sample_patience=3).validate()
    with pytest.raises(ControlConfigError, match="retreat_lateral_frac"):
        ServoConfig(retreat_lateral_frac=-0.1).validate()
    assert make_controller({"name": "servo", "shield": {"max_step_mm": 0.2}}).shield.max_step_mm == 0.2


@pytest.mark.parametrize("key", ["noise_px", "filter_gain", "retinal_perspective_mm", "endgame_samples",
                                 "retinal_noise_floor_px", "occluded_tip_px", "dead_reckoning", "tight_samples",
                                 "floating_endgame_shadow_px", "floating_guard_patience", "max_step_mm"])
def test_deleted_and_renamed_options_fail_by_name(key):
    with pytest.raises(ControlConfigError, match=key):
        make_controller({"name": "servo", key: 1.0})


def test_the_target_kind_comes_from_the_task_not_the_marks():
    ctrl = ServoController()
    assert ctrl.init_memory(RETINAL).retinal and not ctrl.init_memory(FLOATING).retinal
    wrapped = make_controller({"name": "servo"})
    assert wrapped.init_memory(RETINAL).inner.retinal and not wrapped.init_memory(FLOATING).inner.retinal


# --------------------------------------------------------------------------- branches on constructed frames


def test_the_core_inside_the_shield_is_what_the_wrapper_runs():
    """``_step`` (the core, then the shield) gives the robust wrapper's command, gate and light control off: on a
    search frame, a retreat and a retinal slide the shield cuts at the floor."""
    ctrl = make_controller({"name": "servo", "robust": {"temporal": {"enabled": False},
                                                        "light_control": {"mode": "off"}}})
    v = rcm.tip_offset(JOINTS)
    samples = _ray_samples(v + np.array([0.0, 0.0, 0.3]), np.array([0.01, 0.0, -0.04]), (-60.0, -45.0, -32.0, -24.0))
    light, target = np.array([297.0, 25.0]), np.array([260.0, 280.0])
    u_t = (target - light) / np.linalg.norm(target - light)
    ts_r = target + np.array([0.0, 0.3])
    cases = [(_obs(tip=(255.0, 200.0)), _probed_memory(), ShieldMemory(), "enable_shadow"),
             (_obs(tip=(255.0, 200.0)), _probed_memory(shadow_seen=True, phase="slide", shadow_gone=1),
              _seen_shield(10.0), "retreat"),
             (_obs(tip=(255.0, 250.0), shadow=tuple(ts_r + 20.0 * u_t), ts=tuple(ts_r)),
              _shadow_probed_memory(True, samples=samples, phase="slide", latency=0), _seen_shield(120.0), "guard")]
    for obs, mem, smem, phase in cases:
        s = _step(obs, mem, smem)
        rmem = dataclasses.replace(ctrl.init_memory(RETINAL if mem.retinal else FLOATING), inner=mem, shield=smem,
                                   frames=5, shadow_seen=mem.shadow_seen)
        cmd, out = ctrl.decide(obs, rmem)
        assert s.cmd.phase == phase and cmd == s.cmd and out.inner == s.mem and out.shield == s.smem


def test_needs_joint_readings():
    s = _step(_obs(joints=None), ServoMemory())
    assert s.cmd.abort and "joint" in s.cmd.abort


def test_missing_cannula_holds_then_gives_up():
    mem = ServoMemory()
    for _ in range(CFG.lost_patience - 1):
        s = _step(_obs(tip=None), mem)
        mem = s.mem
        assert s.cmd.phase == "hold" and not s.cmd.is_motion and s.cmd.abort is None
    s = _step(_obs(tip=None), mem)
    assert s.cmd.abort and "cannula not visible" in s.cmd.abort


def test_the_wrapper_holds_a_missing_cannula_for_hold_patience_frames():
    ctrl = make_controller({"name": "servo", "robust": {"hold_patience": 3}})
    mem = ctrl.init_memory(FLOATING)
    for _ in range(2):
        cmd, mem = ctrl.decide(_obs(tip=None), mem)
        assert cmd.phase == "hold" and not cmd.is_motion and not cmd.abort
    cmd, _ = ctrl.decide(_obs(tip=None), mem)
    assert cmd.abort and "cannula not visible" in cmd.abort


A_TRUE = np.array([[41.0, 0.0, 0.5], [0.0, -41.0, 0.1]])  # ≈ an orthographic microscope, 41 px/mm


def _tip_px(q) -> tuple:
    """The tip's image at joints ``q`` under ``A_TRUE`` ((200, 250) at ``JOINTS``)."""
    return tuple(np.array([200.0, 250.0]) + A_TRUE @ (rcm.tip_offset(q) - rcm.tip_offset(JOINTS)))


def test_first_three_frames_probe_down_then_sideways():
    mem, smem = ServoMemory(), ShieldMemory()
    cmds, q = [], JOINTS
    for _ in range(3):
        s = _step(_obs(tip=_tip_px(q), joints=q), mem, smem)
        assert s.lim.max_down >= CFG.probe_mm  # the rim certifies the first probe's descent
        mem, smem = s.mem, s.smem
        cmds.append(s.cmd)
        q = _after(q, s.cmd)
    assert [c.phase for c in cmds] == ["probe"] * 3
    # probe 1 lowers the tip, probes 2 and 3 keep its height
    v0 = rcm.tip_offset(JOINTS)
    v1 = rcm.tip_offset(_after(JOINTS, cmds[0]))
    assert v1[2] == pytest.approx(v0[2] - CFG.probe_mm, abs=1e-9)
    v2 = rcm.tip_offset(_after(_after(JOINTS, cmds[0]), cmds[1]))
    assert v2[2] == pytest.approx(v1[2], abs=1e-9) and abs(v2[0] - v1[0]) == pytest.approx(CFG.probe_mm)
    # the fourth frame has the tip's Jacobian from the three moves
    s = _step(_obs(tip=_tip_px(q), joints=q), mem, smem)
    np.testing.assert_allclose(np.reshape(s.mem.A, (2, 3)), A_TRUE, atol=1e-6)
    assert s.cmd.phase == "enable_shadow"


def test_the_first_probe_rises_where_no_descent_is_certified():
    # the tip's image by the light tip's: its shadow could lie next to it at any height, nothing is certified
    s = _step(_obs(tip=(290.0, 60.0)), ServoMemory())
    assert s.lim.max_down == 0.0 and s.cmd.phase == "probe"
    assert _tip_step(s.cmd)[2] == pytest.approx(CFG.probe_mm, abs=1e-9)


def test_enabling_shadow_descends_only_as_far_as_certified():
    # tip in the middle of the field of view, shadow not visible: it must lie beyond the rim along the
    # light line (or hide under the cannula), so a bounded descent is certified
    tip = np.array([255.0, 200.0])
    s = _step(_obs(tip=tuple(tip)), _probed_memory())
    assert s.cmd.phase == "enable_shadow"
    u = g.unit_2d(tip - np.array([297.0, 25.0]))
    h = ray_exit_distance(tip, u, 255.5, 0.95 * 256.0) / K_MAX
    assert s.lim.max_down == pytest.approx(SHIELD.descent_frac * h)
    dv = _tip_step(s.cmd)
    assert -min(SHIELD.max_step_mm, SHIELD.descent_frac * h) - 1e-9 <= dv[2] < -0.1
    assert float(np.linalg.norm(dv)) == pytest.approx(SHIELD.max_step_mm)  # (towards the waypoint, a full step)
    # at the rim the certificate vanishes: no descent
    s = _step(_obs(tip=(255.0, 495.0), light=(255.0, 100.0)), _probed_memory())
    assert s.lim.max_down == 0.0 and _tip_step(s.cmd)[2] >= -1e-12


def test_a_vanished_shadow_is_first_waited_for():
    mem = _probed_memory(shadow_seen=True, last_gap=80.0, phase="slide")
    s = _step(_obs(tip=(255.0, 200.0)), mem, _seen_shield(120.0))
    assert s.cmd.phase == "hold" and not s.cmd.is_motion  # one dropped frame: no blind motion
    # the next frame without it is no dropout: the search descends within the dead-reckoned certificate
    s = _step(_obs(tip=(255.0, 200.0)), s.mem, s.smem)
    assert s.cmd.phase == "shadow_lost" and _tip_step(s.cmd)[2] < 0.0


def test_shadow_lost_close_to_the_tip_retreats_upwards():
    mem = _probed_memory(shadow_seen=True, phase="slide", shadow_gone=CFG.dropout_frames)
    s = _step(_obs(tip=(255.0, 200.0)), mem, _seen_shield(10.0))  # 10 px: 0.17 mm certified, below hidden_height_mm
    assert s.lim.retreat and s.cmd.phase == "retreat"
    assert _tip_step(s.cmd)[2] > 0.0
    # the same shadow last seen far from the tip, or a tip certified above hidden_height_mm: no retreat
    assert _step(_obs(tip=(255.0, 200.0)), mem, _seen_shield(120.0)).cmd.phase == "shadow_lost"
    high = dataclasses.replace(SHIELD, hidden_height_mm=0.1).validate()
    s = _step(_obs(tip=(255.0, 200.0)), mem, _seen_shield(10.0, high), shield=high)
    assert s.cmd.phase == "shadow_lost" and not s.lim.retreat


@pytest.mark.parametrize("frac", [0.0, 0.25])
def test_a_retreats_sideways_part_is_bounded_by_its_rise(frac):
    # a tip Jacobian gone wrong (its image "moves" 130 px per mm of rise: a false tip that stays put while the
    # estimate drifts) asks for a retreat 0.8 mm sideways per 0.25 mm up; with retreat_lateral_frac the sideways
    # part is at most frac x the rise (the camera ray is near the vertical), without it the Jacobian's answer stands
    cfg = dataclasses.replace(CFG, retreat_lateral_frac=frac).validate()
    A = np.array([[41.0, 0.0, 120.0], [0.0, -41.0, 60.0]])
    mem = dataclasses.replace(_probed_memory(), A=tuple(A.ravel()), shadow_seen=True, phase="slide",
                              shadow_gone=CFG.dropout_frames)
    s = _step(_obs(tip=(255.0, 200.0)), mem, _seen_shield(10.0), cfg)
    assert s.core.phase == "retreat"
    dv = _tip_step(s.core)
    rise = 0.5 * SHIELD.max_step_mm
    assert dv[2] == pytest.approx(rise, rel=1e-6)
    side = float(np.hypot(dv[0], dv[1]))
    if frac:
        assert side == pytest.approx(frac * rise, rel=1e-6) and s.cmd == s.core
    else:
        assert side > 3.0 * rise
        out = _tip_step(s.cmd)  # the shield bounds the step, still a rise
        assert s.cmd.phase == "guard" and out[2] > 0.0 and np.linalg.norm(out) <= SHIELD.max_step_mm + 1e-9


@pytest.mark.parametrize("seen", [True, False])
def test_shadow_pixels_next_to_the_tip_without_a_shadow_tip_retreat(seen):
    # learned perception: the shadow's pixels merge with the cannula's (no shadow tip) 10 px from the tip —
    # it is low, whatever the last seen gap (120 px) or the rim certificate say; 60 px away it is not
    mem = _probed_memory(shadow_seen=seen, phase="slide", shadow_gone=CFG.dropout_frames)
    smem = _seen_shield(120.0) if seen else ShieldMemory()
    s = _step(_obs(tip=(255.0, 200.0), gap_px=10.0), mem, smem)
    assert s.cmd.phase == "retreat" and _tip_step(s.cmd)[2] > 0.0
    s = _step(_obs(tip=(255.0, 200.0), gap_px=60.0), mem, smem)
    assert s.cmd.phase == ("shadow_lost" if seen else "enable_shadow") and _tip_step(s.cmd)[2] < 0.0


def _rows(n: int) -> tuple:
    """``n`` light-ray sample rows along a ray (11 columns: x y z, d, offset xyz, β, std mm, tip std px, gap px)."""
    return tuple((0.1 * i, 0.0, 5.0 - 0.1 * i, -10.0 - i, 0.0, 0.0, 1.0, 0.05, 0.02, 0.5, 30.0 + i)
                 for i in range(n))


def test_repeated_retreats_without_samples_abort_as_degenerate_light():
    obs, smem = _obs(tip=(255.0, 200.0)), _seen_shield(10.0)
    mem = _probed_memory(shadow_seen=True, phase="slide", retreats=CFG.max_retreats, retreat_ref=None,
                         shadow_gone=CFG.dropout_frames)
    s = _step(obs, mem, smem)
    assert s.cmd.abort and "degenerate light" in s.cmd.abort
    # a full sample window (max_samples): a new sample since the last retreat still restarts the count
    rows = _rows(CFG.max_samples + 1)
    full = dataclasses.replace(mem, samples=rows[1:])
    s = _step(obs, dataclasses.replace(full, retreat_ref=rows[-2]), smem)
    assert not s.cmd.abort and s.cmd.phase == "retreat" and s.mem.retreats == 1
    s = _step(obs, dataclasses.replace(full, retreat_ref=rows[-1]), smem)
    assert s.cmd.abort and "degenerate light" in s.cmd.abort
    # the wrapper takes the core's degenerate-light verdict as its own (light control off: lost)
    ctrl = make_controller({"name": "servo", "robust": {"temporal": {"enabled": False},
                                                        "light_control": {"mode": "off"}}})
    rmem = dataclasses.replace(ctrl.init_memory(FLOATING), inner=mem, shield=smem, frames=5, shadow_seen=True)
    cmd, _ = ctrl.decide(obs, rmem)
    assert cmd.abort and "degenerate light" in cmd.abort and cmd.phase == "lost"


@pytest.mark.parametrize("shadow", [None, (330.0, 300.0)])
def test_frames_without_a_new_light_ray_sample_abort_as_degenerate_light(shadow):
    # the shadow seen and no new light-ray sample for sample_patience frames — a limit cycle of slide, shadow lost and
    # search, or a slide held where the net's shadow tip lies across the light line — aborts as a degenerate light
    # (the wrapper's light move); a new sample since does not
    patience = 10
    cfg = dataclasses.replace(CFG, sample_patience=patience)
    mem = _shadow_probed_memory(last_gap=80.0, phase="slide", shadow_gone=0 if shadow else CFG.dropout_frames,
                                unsampled=patience - 1, unsampled_ref=None)
    obs = _obs(tip=(255.0, 200.0), shadow=shadow)
    s = _step(obs, mem, _seen_shield(120.0), cfg)
    assert s.cmd.abort and "degenerate light" in s.cmd.abort and f"for {patience} frames" in s.cmd.abort
    fresh = dataclasses.replace(mem, samples=_rows(1))  # a sample since the count's: it starts again
    s = _step(obs, fresh, _seen_shield(120.0), cfg)
    assert s.cmd.abort is None and s.cmd.is_motion and s.mem.unsampled == 0
    s = _step(obs, dataclasses.replace(mem, unsampled=patience - 3), _seen_shield(120.0), cfg)  # not yet
    assert s.cmd.abort is None and s.mem.unsampled == patience - 2


def test_a_joint_that_does_not_move_aborts():
    v = tuple(rcm.tip_offset(JOINTS))
    mem = _probed_memory(prev=((255.0, 200.0), None, v, JOINTS), prev_dv=(0.3, 0.0, 0.0),
                         stalled_frames=CFG.limit_patience - 1, latency=0)
    s = _step(_obs(tip=(255.0, 200.0)), mem)
    assert s.cmd.abort and "joint limit" in s.cmd.abort
    # the same frame after an executed command is fine
    s = _step(_obs(tip=(255.0, 200.0)), dataclasses.replace(mem, prev_dv=(0.0, 0.0, 0.0)))
    assert s.cmd.abort is None


def test_a_step_the_shield_cut_is_what_the_core_expects_to_see_executed():
    """A descent the shield shortens: the core records the shortened step (else it reads as a robot not following)."""
    mem = _probed_memory(retinal=True)
    shield = dataclasses.replace(SHIELD, max_step_mm=0.05).validate()
    s = _step(_obs(tip=(255.0, 200.0)), mem, ShieldMemory(), CFG, shield)
    assert s.core.phase == "enable_shadow"
    assert s.mem.prev_dv == (s.cmd.d_r_mm, s.cmd.d_polar_deg, s.cmd.d_azimuth_deg)
    assert float(np.linalg.norm(_tip_step(s.cmd))) <= 0.05 + 1e-9


def _ray_samples(end, w1, ds) -> tuple:
    """Exact light-ray sample rows along end + d·w1 (mm) at image distances ``ds`` (px): no offset, 0.02 mm std."""
    return tuple((*(end + d * w1), d, 0.0, 0.0, 0.0, 0.02, 0.0, 0.0, 40.0 - d) for d in ds)


def test_endgame_never_goes_below_the_floor():
    """Hidden shadow near the ray's end (a retinal target): descend towards the goal, never below end + min
    clearance — the floor is the shield's, which governs alone while the shadow hides by design."""
    v = rcm.tip_offset(JOINTS)
    end = v - np.array([0.0, 0.0, 0.3])  # the ray's end 0.3 mm below the tip
    w1 = np.array([0.01, 0.0, -0.04])  # d < 0 before the end, so the samples lie above it
    samples = _ray_samples(end, w1, (-60.0, -45.0, -32.0, -24.0, -18.0))
    mem = _shadow_probed_memory(retinal=True, near_end=True, samples=samples, phase="slide")
    s = _step(_obs(tip=(255.0, 200.0), target=(255.0, 200.0), ts=(255.0, 200.0)), mem, _seen_shield(10.0))
    assert s.cmd.phase == "endgame" and s.mem.phase == "endgame"
    assert not s.lim.retreat and s.lim.floor_z >= end[2] + CFG.min_clearance_mm - 1e-9
    dv = _tip_step(s.cmd)
    assert v[2] + dv[2] >= end[2] + CFG.min_clearance_mm - 1e-9 and dv[2] < 0.0
    assert -dv[2] <= s.lim.max_down + 1e-9
    assert s.mem.goal[2] == pytest.approx(end[2] + CFG.standoff_mm, abs=1e-3)
    # a floating target's endgame: its goal is the fit's end itself, and the shield's floor the one the tip–shadow
    # gaps extrapolate to (no hand mark enters), which governs while the shadow hides by design
    s = _step(_obs(tip=(255.0, 200.0), target=(255.0, 200.0), ts=(290.0, 250.0)),
              dataclasses.replace(mem, retinal=False), _seen_shield(10.0))
    assert s.cmd.phase == "endgame" and s.mem.goal[2] == pytest.approx(end[2], abs=1e-3)
    assert s.lim.floor_z == pytest.approx(gap_floor(CFG, 10.0, samples)) and not s.lim.retreat
    assert s.lim.cert.hidden  # (the certificate alone would have retreated)


def test_a_light_ray_fit_too_uncertain_to_guard_licenses_no_descent():
    """Mid-slide with a rough robot (measured actuation noise: careful fits) and a light-ray fit too uncertain to set a
    retinal floor: the descent is the visible gap's certificate, not unbounded."""
    v = rcm.tip_offset(JOINTS)
    end, w1 = v - np.array([0.0, 0.0, 4.0]), np.array([0.0, 0.0, -0.15])  # a steep ray, sampled far from its end
    # three samples with measured noise (0.2 mm each, the tip 1 px), far from the end
    samples = tuple((*r[:8], 0.2, 1.0, r[10]) for r in _ray_samples(end, w1, (-40.0, -30.0, -20.0)))
    fit, unc = ray_fit(CFG, 10.0, samples, careful=True)
    assert fit is not None and fit.n == 3 and unc > CFG.noisy_max_unc_mm
    mem = _shadow_probed_memory(retinal=True, samples=samples, phase="slide", act_sq=6 * 0.2**2, act_n=6)
    target, light = np.array([260.0, 280.0]), np.array([297.0, 25.0])
    u_t = (target - light) / np.linalg.norm(target - light)
    shadow = target + 20.0 * u_t  # beyond the target shadow along the light line: the servo wants to descend
    tip = np.array([255.0, 288.0])
    s = _step(_obs(tip=tuple(tip), shadow=tuple(shadow), target=tuple(target), ts=tuple(target)), mem)
    assert s.cmd.phase in ("slide", "guard") and s.lim.floor_z == -math.inf
    gap = float((shadow - tip) @ ((tip - light) / np.linalg.norm(tip - light)))  # ≈ 11 px
    h_cert = gap / K_MAX
    dv = _tip_step(s.cmd)
    assert -SHIELD.descent_frac * h_cert - 1e-9 <= dv[2] < 0.0


def test_floating_arrival_when_both_errors_vanish():
    mem = _shadow_probed_memory()
    assert _step(_obs(tip=(260.0, 280.0), shadow=(300.0, 330.0)), mem).cmd.arrive
    s = _step(_obs(tip=(262.0, 280.0), shadow=(300.0, 330.0)), mem)
    assert not s.cmd.arrive and s.cmd.is_motion
    # a retinal target never arrives on the image: its shadow hides under the cannula, the endgame lands it
    assert not _step(_obs(tip=(260.0, 280.0), shadow=(300.0, 330.0)), _shadow_probed_memory(True)).cmd.arrive


def test_floating_arrival_ignores_a_shadow_bias_across_the_light_line_only():
    # measured keypoints may be inconsistent (a segmenter's bias): across the light line no motion removes it
    mem = _shadow_probed_memory()
    u = np.array([260.0 - 297.0, 280.0 - 25.0])
    u /= np.linalg.norm(u)
    across = np.array([-u[1], u[0]])
    ts = np.array([260.0, 280.0]) + 50.0 * u  # the target shadow's mark on the light line (exact marks)
    o = {"tip": (260.0, 280.0), "ts": tuple(ts)}
    assert _step(_obs(shadow=tuple(ts + 1.5 * across), **o), mem).cmd.arrive
    assert not _step(_obs(shadow=tuple(ts + 1.5 * u), **o), mem).cmd.arrive  # along: a depth error
    # beyond floating_across_px (16 px at 1024: 8 at 512)
    assert not _step(_obs(shadow=tuple(ts + 10.0 * across), **o), mem).cmd.arrive
    # marks 6 px inconsistent (the target shadow's mark off the light line): the bound widens by 1.5 × that
    off = {"tip": (260.0, 280.0), "ts": tuple(ts + 6.0 * across)}
    assert _step(_obs(shadow=tuple(ts + 16.0 * across), **off), mem).cmd.arrive


@pytest.mark.parametrize("retinal", [False, True])
def test_a_floating_targets_whole_light_ray_counts_as_near_its_end(retinal):
    # the tip on the light line far above the target, its shadow on the target shadow, a tip-shadow gap far beyond
    # 3 × the occlusion radius: near the ray's end for a floating target (its shadow never hides there), not for a
    # retinal one (its shadow hides under the cannula by the end)
    mem = _shadow_probed_memory(retinal)
    light, target, ts = np.array([297.0, 25.0]), np.array([260.0, 280.0]), (300.0, 330.0)
    if retinal:
        ts = tuple(target)
    tip = target + 0.5 * (light - target)
    s = _step(_obs(tip=tuple(tip), shadow=ts, ts=ts), mem)
    assert s.mem.last_gap > 3.0 * 34.0 / 2
    assert s.mem.near_end is (not retinal)


def test_probe_shadow_keeps_moves_that_do_not_span_yet_and_probes_the_missing_axis():
    # three recorded shadow probes z, x, z: no Jacobian yet. They are kept and the next probe goes along y
    z, x = ((0.0, 0.0, -0.2), (0.0, 3.0)), ((0.2, 0.0, 0.0), (12.0, 0.0))
    mem = _probed_memory(probes_b=(z, x, z), probes_b_issued=3, shadow_seen=True)
    s = _step(_obs(tip=(200.0, 200.0), shadow=(240.0, 260.0)), mem)
    assert s.cmd.phase == "probe_shadow" and s.mem.B is None
    assert len(s.mem.probes_b) == 3 and s.mem.probes_b_issued == 4
    dv = _tip_step(s.cmd)
    assert abs(dv[1]) == pytest.approx(CFG.shadow_probe_mm) and abs(dv[2]) < 1e-9


def test_a_floating_targets_stub_shadow_counts_a_retinal_targets_only_by_the_target_shadow():
    stub = _obs(shadow=(240.0, 300.0), quality=ShadowQuality.LIGHT_LINE_CAP)
    assert keeps_stub(CFG, stub, retinal=False) and not keeps_stub(CFG, stub, retinal=True)
    assert keeps_stub(CFG, _obs(shadow=(240.0, 300.0), quality=ShadowQuality.FULL), retinal=True)
    assert _step(stub, _probed_memory()).mem.shadow_seen is True
    assert _step(stub, _probed_memory(retinal=True)).mem.shadow_seen is False
    # the wrapper passes the stub to the core, which keeps it exactly for the floating target
    ctrl = make_controller({"name": "servo", "robust": {"temporal": {"enabled": False},
                                                        "light_control": {"mode": "off"}}})
    for task, seen in ((FLOATING, True), (RETINAL, False)):
        m = ctrl.init_memory(task)
        m = dataclasses.replace(m, inner=_probed_memory(task.retinal), frames=5)
        _, m = ctrl.decide(stub, m)
        assert m.inner.shadow_seen is seen


def test_a_retinal_targets_rim_stub_counts_by_the_target_shadow_away_from_the_tip():
    """A retinal target inside the rim, where the shadow's band leaves the view right behind its cap: a rim stub counts
    while it lies within ``retinal_stub_px`` of the target shadow and that far from the cannula tip (nearer the tip
    the cannula covers part of its cap; far from the target shadow it is the shadow entering the view; a stub on the
    light line is no cap fit); ``retinal_stub_px`` 0: never."""
    rim = _obs(tip=(200.0, 250.0), shadow=(255.0, 285.0), ts=(260.0, 280.0), quality=ShadowQuality.RIM)
    near_tip = dataclasses.replace(rim, tip=np.array([240.0, 275.0]))  # 18 px from the tip at 512: 36 at 1024
    far_ts = dataclasses.replace(rim, shadow_tip=np.array([300.0, 330.0]))  # 64 px from ts at 512
    on_line = dataclasses.replace(rim, shadow_quality=ShadowQuality.LIGHT_LINE)
    assert keeps_stub(CFG, rim, retinal=True)
    assert not keeps_stub(dataclasses.replace(CFG, retinal_stub_px=0.0), rim, retinal=True)
    assert not any(keeps_stub(CFG, o, retinal=True) for o in (near_tip, far_ts, on_line))
    assert _step(rim, _probed_memory(retinal=True)).mem.shadow_seen is True
    assert _step(on_line, _probed_memory(retinal=True)).mem.shadow_seen is False
    with pytest.raises(ControlConfigError, match="retinal_stub_px"):
        dataclasses.replace(CFG, retinal_stub_px=-1.0).validate()


def _light_line():
    """The default frame's light line at its target (260, 280): (the unit direction from the light, the unit across
    it, a retinal target shadow 0.3 px off the target, a tip on the line 30 % of the way back to the light), px."""
    light, target = np.array([297.0, 25.0]), np.array([260.0, 280.0])
    u = (target - light) / np.linalg.norm(target - light)
    return u, np.array([-u[1], u[0]]), target + np.array([0.0, 0.3]), target + 0.3 * (light - target)


def test_samples_bound_the_shadows_along_line_error_tightly_and_its_across_line_part_loosely():
    """With exact keypoints a sample's along-line shadow error is bounded by sample_px (2 px at 512, the depth error)
    and its across-line part by the target kind's across bound (10 px at 512 for a retinal one)."""
    u, across, ts_r, tip = _light_line()
    mem = _shadow_probed_memory(retinal=True)

    def new_samples(offset) -> int:
        obs = _obs(tip=tuple(tip), shadow=tuple(ts_r + offset), ts=tuple(ts_r))
        return len(_step(obs, mem).mem.samples) - len(mem.samples)

    assert new_samples(4.0 * across) == 1
    assert new_samples(4.0 * u) == 0
    assert new_samples(1.0 * u) == 1
    assert new_samples(12.0 * across) == 0


def _across_line_frames() -> tuple[Observation, Observation]:
    """A segmenter's keypoints with the shadow on the light line's depth but 7 px (at 512) across it: (a floating
    target's frame with the tip on the target, a retinal target's frame with the tip on the light line short of it)."""
    u, across, ts_r, tip = _light_line()
    ts_f = np.array([260.0, 280.0]) + 50.0 * u  # the floating target's shadow mark on the light line (exact marks)
    floating = _obs(tip=(260.0, 280.0), shadow=tuple(ts_f + 7.0 * across), ts=tuple(ts_f))
    retinal = _obs(tip=tuple(tip), shadow=tuple(ts_r + 7.0 * across), ts=tuple(ts_r))
    return floating, retinal


@pytest.mark.parametrize("kind,px", [("floating", 1.0), ("floating", 16.0), ("retinal", 1.0), ("retinal", 20.0)])
def test_an_across_line_bound_widens_one_kind_of_target_and_leaves_the_other_alone(kind, px):
    # floating_across_px: within 16 px at 1024 the floating target arrives. retinal_across_px (the net's shadow tip
    # 7–9 px at 512 across the light line by the target shadow: no sample, no progress): within 20 px it is a sample
    key = f"{kind}_across_px"
    cfg = dataclasses.replace(CFG, **{key: px})
    floating, retinal = _across_line_frames()
    f_mem, r_mem = _shadow_probed_memory(False), _shadow_probed_memory(True)
    if kind == "floating":
        assert _step(floating, f_mem, cfg=cfg).cmd.arrive is (px > 7.0 * 2)
        other, o_mem = retinal, r_mem
    else:
        assert len(_step(retinal, r_mem, cfg=cfg).mem.samples) == (1 if px > 7.0 * 2 else 0)
        other, o_mem = floating, f_mem
    a, b = _step(other, o_mem, cfg=cfg), _step(other, o_mem, cfg=dataclasses.replace(cfg, **{key: 1.0}))
    assert (a.cmd, a.mem) == (b.cmd, b.mem)
    with pytest.raises(ValueError, match=key):
        dataclasses.replace(cfg, **{key: 0.5}).validate()


@pytest.mark.parametrize("patience", [2, 1000])
def test_guard_patience_sets_aside_a_floating_floor_the_shadow_keeps_asking_to_pass(patience):
    # a floating target whose light-ray fit ends 0.3 mm above the tip (its floor 0.2 mm above it), while the
    # shadow lies beyond the target shadow along the light line: the image asks for descent, the floor holds it
    # (the slide rises to it) until guard_patience frames passed without a new light-ray sample
    cfg = dataclasses.replace(CFG, guard_patience=patience)
    v = rcm.tip_offset(JOINTS)
    end, w1 = v + np.array([0.0, 0.0, 0.3]), np.array([0.01, 0.0, -0.04])
    samples = _ray_samples(end, w1, (-60.0, -45.0, -32.0, -24.0, -18.0))
    mem = _shadow_probed_memory(samples=samples, phase="slide", latency=0)  # (a robot without latency: no waits)
    light, target, ts = np.array([297.0, 25.0]), np.array([260.0, 280.0]), np.array([300.0, 330.0])
    u_t = (target - light) / np.linalg.norm(target - light)
    obs = _obs(tip=(255.0, 250.0), shadow=tuple(ts + 20.0 * u_t))
    rises, guarded = [], []
    for _ in range(4):
        s = _step(obs, mem, _seen_shield(120.0), cfg)
        mem = dataclasses.replace(s.mem, prev=None, prev_dv=None)  # the same frame again (not a stalled robot)
        rises.append(_tip_step(s.cmd)[2] > 0.0)
        guarded.append(mem.guarded)
    assert rises[:2] == [True, True] and guarded[:2] == [1, 2]
    assert rises[2:] == ([False, False] if patience == 2 else [True, True])  # set aside: down, as the shadow asks


def test_a_retinal_floor_is_the_shields_and_never_set_aside():
    # the retinal twin of the floating case above: the floor (the fit's end + clearance) lies above the tip
    cfg = dataclasses.replace(CFG, guard_patience=1)
    v = rcm.tip_offset(JOINTS)
    end, w1 = v + np.array([0.0, 0.0, 0.3]), np.array([0.01, 0.0, -0.04])
    samples = _ray_samples(end, w1, (-60.0, -45.0, -32.0, -24.0, -18.0))
    mem = _shadow_probed_memory(retinal=True, samples=samples, phase="slide", latency=0)
    light, target = np.array([297.0, 25.0]), np.array([260.0, 280.0])
    u_t = (target - light) / np.linalg.norm(target - light)
    ts_r = target + np.array([0.0, 0.3])
    obs = _obs(tip=(255.0, 250.0), shadow=tuple(ts_r + 20.0 * u_t), ts=tuple(ts_r))
    for _ in range(4):
        s = _step(obs, mem, _seen_shield(120.0), cfg)
        mem = dataclasses.replace(s.mem, prev=None, prev_dv=None)
        assert s.lim.floor_z > v[2] and s.cmd.phase == "guard"
        assert rcm.tip_offset(_after(JOINTS, s.cmd))[2] >= s.lim.floor_z - 1e-9
        assert mem.guarded == 0  # (never counted: never set aside)


def _retinal_endgame():
    """A retinal target's endgame: a light-ray fit ending 0.3 mm below the tip, from samples 24–60 px (0.96–2.4 mm
    above that end); (end, samples, memory, target px, the light line's unit direction)."""
    v = rcm.tip_offset(JOINTS)
    end, w1 = v - np.array([0.0, 0.0, 0.3]), np.array([0.01, 0.0, -0.04])
    samples = _ray_samples(end, w1, (-60.0, -45.0, -32.0, -24.0))
    mem = _shadow_probed_memory(retinal=True, near_end=True, samples=samples, phase="endgame")
    target, light = np.array([260.0, 280.0]), np.array([297.0, 25.0])
    return end, samples, mem, target, (target - light) / np.linalg.norm(target - light)


def test_the_endgame_takes_no_light_ray_samples():
    """Endgame, the tip's image on the target and its shadow 14 px beyond it along the light line: no sample (the
    shadow's cap by the cannula is no depth measurement), and the endgame is sticky."""
    end, samples, mem, target, u_t = _retinal_endgame()
    s = _step(_obs(tip=tuple(target), shadow=tuple(target + 14.0 * u_t), target=tuple(target), ts=tuple(target)), mem,
              _seen_shield(120.0))
    assert len(s.mem.samples) == len(samples) and s.cmd.phase in ("endgame", "guard") and s.mem.phase == "endgame"
    # the same frame in the slide is a sample
    s = _step(_obs(tip=tuple(target + 0.5 * u_t), shadow=tuple(target + 0.5 * u_t), target=tuple(target),
                   ts=tuple(target)), dataclasses.replace(mem, phase="slide", near_end=False), _seen_shield(120.0))
    assert len(s.mem.samples) == len(samples) + 1


def _floating_endgame():
    """A floating target's endgame on a light-ray fit ending 0.3 mm below the tip (``_retinal_endgame``'s), its
    target shadow 60 px beyond the target along the light line; (fit end, memory, target, target shadow, u_t)."""
    end, _, mem, target, u_t = _retinal_endgame()
    return end, dataclasses.replace(mem, retinal=False), target, target + 60.0 * u_t, u_t


def test_a_floating_endgame_shadow_seen_beyond_the_target_shadow_lowers_the_goal():
    """Floating endgame, the tip's image on the target: a shadow 20 px (at 512) beyond the target shadow along the
    light line puts the goal 20 / k_z below the tip (k_z from the shadow's Jacobian: below the fit's 0.3), and the next
    frame without a shadow keeps it; off (``endgame_shadow_px`` 0), or with the shadow short of the target shadow, or
    a stub, the goal stays the fit's end."""
    end, mem, target, ts, u_t = _floating_endgame()
    v = rcm.tip_offset(JOINTS)
    smem = _seen_shield(120.0)
    beyond = _obs(tip=tuple(target), shadow=tuple(ts + 20.0 * u_t), target=tuple(target), ts=tuple(ts),
                  quality=ShadowQuality.FULL)
    out = _step(beyond, mem, smem).mem
    k_z = 20.0 / (v[2] - out.goal[2])
    assert out.endgame_goal_z == pytest.approx(out.goal[2]) and out.goal[2] < end[2] - 0.1
    assert 20.0 < k_z < 60.0  # (B's k_z along the camera ray: a plausible px per mm)
    later = _step(_obs(tip=tuple(target), shadow=None, target=tuple(target), ts=tuple(ts)),
                  dataclasses.replace(out, prev=None, prev_dv=None), smem).mem
    assert later.goal[2] == pytest.approx(out.goal[2])
    off = _step(beyond, mem, smem, dataclasses.replace(CFG, endgame_shadow_px=0.0)).mem
    assert off.goal[2] == pytest.approx(end[2]) and off.endgame_goal_z is None
    short = _obs(tip=tuple(target), shadow=tuple(ts - 20.0 * u_t), target=tuple(target), ts=tuple(ts),
                 quality=ShadowQuality.FULL)
    s_out = _step(short, mem, smem).mem
    assert s_out.goal[2] == pytest.approx(end[2]) and s_out.endgame_goal_z is None
    stub = dataclasses.replace(beyond, shadow_quality=ShadowQuality.LIGHT_LINE_CAP)
    assert _step(stub, mem, smem).mem.goal[2] == pytest.approx(end[2])
    with pytest.raises(ControlConfigError, match="endgame_shadow_px"):
        dataclasses.replace(CFG, endgame_shadow_px=-1.0).validate()


def test_a_floating_endgame_shadow_of_unstated_quality_is_a_full_fit():
    end, mem, target, ts, u_t = _floating_endgame()
    beyond = _obs(tip=tuple(target), shadow=tuple(ts + 20.0 * u_t), target=tuple(target), ts=tuple(ts))
    assert beyond.shadow_quality is None and not beyond.shadow_stub
    assert _step(beyond, mem, _seen_shield(120.0)).mem.endgame_goal_z is not None


@pytest.mark.parametrize("below_mm", [0.1, 1.5])
def test_a_retinal_light_ray_fit_ending_above_the_certified_retina_is_dropped(below_mm):
    """A retinal target, its shadow 60 px from the tip (at 512: the retina at least 60 / k_max = 1 mm below the tip):
    a light-ray fit ending 0.1 mm below the tip is wrong — no goal, no floor, the slide goes on on the certificate;
    one ending 1.5 mm below stands."""
    v = rcm.tip_offset(JOINTS)
    end, w1 = v - np.array([0.0, 0.0, below_mm]), np.array([0.0, 0.0, -below_mm / 60.0])  # the tip's at d = -60
    samples = _ray_samples(end, w1, (-60.0, -45.0, -32.0, -24.0))
    fit, _ = ray_fit(CFG, 10.0, samples)
    np.testing.assert_allclose(fit.end, end, atol=1e-9)  # (a good fit of its samples: the certificate drops it)
    mem = _shadow_probed_memory(retinal=True, samples=samples, phase="slide")
    target, light = np.array([260.0, 280.0]), np.array([297.0, 25.0])
    u_t = (target - light) / np.linalg.norm(target - light)
    tip = target - 60.0 * u_t  # on the light line, 60 px short of the target; its shadow on the target
    s = _step(_obs(tip=tuple(tip), shadow=tuple(target), target=tuple(target), ts=tuple(target)), mem)
    dropped = below_mm < 1.0
    assert (s.mem.goal is None) is dropped
    assert (s.lim.floor_z == -math.inf) is dropped
    if not dropped:
        assert s.lim.floor_z == pytest.approx(end[2] + CFG.min_clearance_mm, abs=0.1)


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
        assert extrapolation_unc(dataclasses.replace(CFG, extrap_unc_frac=0.0), samples, fit) == 0.0
    with pytest.raises(ControlConfigError, match="extrap_unc_frac"):
        dataclasses.replace(CFG, extrap_unc_frac=1.5).validate()


def test_retinal_floor_lies_above_both_light_ray_fits_and_the_extrapolation_with_measured_noise():
    """A curved light ray sampled far from its end: the careful (linear) fit ends lower than the plain (quadratic)
    one. With measured keypoint noise (σ above ``two_fits_sigma_px``) the floor lies above both, and at least
    ``extrap_unc_frac`` of the extrapolated height above the end; without noise it is the fit's own."""
    end = np.array([1.0, -2.0, -17.5])
    w1, w2 = np.array([0.0, 0.0, -0.01]), np.array([0.0, 0.0, 1e-4])  # steeper far from the end
    d = -np.array([80.0, 70.0, 60.0, 50.0, 40.0, 30.0])
    P = end + d[:, None] * w1 + (d * d)[:, None] * w2
    samples = tuple((*p, float(q), 0.0, 0.0, 0.0, 0.01, 0.001, 0.05, 40.0 - q) for p, q in zip(P, d))
    cfg = dataclasses.replace(CFG, extrap_unc_frac=0.0)
    wfit, noise = 10.0, 0.15  # (fit_weight_px and two_fits_sigma_px at 512)
    careful, unc_c = ray_fit(cfg, wfit, samples, careful=True)
    plain, unc_p = ray_fit(cfg, wfit, samples, careful=False)
    assert careful.end[2] + unc_c < plain.end[2] + unc_p  # the linear fit extrapolates too low here
    base = float(careful.end[2]) + cfg.min_clearance_mm
    both = retinal_floor(cfg, wfit, samples, True, careful, unc_c, sigma=0.5, noise_px=noise)
    assert both == pytest.approx(float(plain.end[2]) + unc_p + cfg.min_clearance_mm)
    assert retinal_floor(cfg, wfit, samples, True, careful, unc_c, sigma=0.05, noise_px=noise) == \
        pytest.approx(base + unc_c)  # exact keypoints: the fit's own
    # an other fit less certain than two_fits_max_alt_unc_mm is not used; within it, it is
    tight = dataclasses.replace(cfg, two_fits_max_alt_unc_mm=0.5 * unc_p)
    assert retinal_floor(tight, wfit, samples, True, careful, unc_c, 0.5, noise) == pytest.approx(base + unc_c)
    loose = dataclasses.replace(cfg, two_fits_max_alt_unc_mm=2.0 * unc_p)
    assert retinal_floor(loose, wfit, samples, True, careful, unc_c, 0.5, noise) == pytest.approx(both)
    # the plain fit already the higher: unchanged
    assert retinal_floor(cfg, wfit, samples, False, plain, unc_p, 0.5, noise) == \
        pytest.approx(float(plain.end[2]) + unc_p + cfg.min_clearance_mm)
    # extrap_unc_frac: with measured noise the floor lies that fraction of the extrapolated height above the end
    frac = dataclasses.replace(cfg, extrap_unc_frac=0.5, two_fits_max_alt_unc_mm=1e-9)
    height = float(P[:, 2].min() - careful.end[2])
    floor = retinal_floor(frac, wfit, samples, True, careful, unc_c, 0.5, noise)
    extra = extrapolation_unc(frac, samples, careful)
    assert extra == pytest.approx(0.5 * height * min(1.0, 2 * 30.0 / careful.span_px)) and extra > unc_c + 0.05
    assert floor == pytest.approx(base + extra)
    assert retinal_floor(frac, wfit, samples, True, careful, unc_c, 0.05, noise) == pytest.approx(base + unc_c)
    with pytest.raises(ControlConfigError, match="two_fits_max_alt_unc_mm"):
        ServoConfig(two_fits_max_alt_unc_mm=-1.0).validate()


# --------------------------------------------------------------------------- the phase table


def _est(mem: ServoMemory, obs: Observation):
    out, est = estimate(CFG, obs, mem)
    assert not isinstance(est, Command), est
    return out, est


def _situations():
    """(previous phase, memory, observation, certificate) of a few constructed frames, one or more per phase."""
    v = rcm.tip_offset(JOINTS)
    end, w1 = v - np.array([0.0, 0.0, 0.3]), np.array([0.01, 0.0, -0.04])
    samples = _ray_samples(end, w1, (-60.0, -45.0, -32.0, -24.0, -18.0))
    few = _ray_samples(end, w1, (-30.0, -26.0, -22.0))  # spanning little of what is left: widen
    light, target = np.array([297.0, 25.0]), np.array([260.0, 280.0])
    u_t = (target - light) / np.linalg.norm(target - light)
    free, hidden, none = Certificate(2.0, True), Certificate(0.0, False, True), Certificate(1.0)
    sh_on = _obs(tip=(255.0, 200.0), shadow=(300.0, 330.0))
    no_sh = _obs(tip=(255.0, 200.0))
    at = _obs(tip=(260.0, 280.0), shadow=(300.0, 330.0))
    end_frame = _obs(tip=tuple(target), target=tuple(target), ts=tuple(target))
    return [
        (Phase.PROBE, ServoMemory(), no_sh, none),
        (Phase.PROBE, _probed_memory(phase="probe"), no_sh, none),
        (Phase.PROBE, _probed_memory(phase="probe"), sh_on, free),
        (Phase.PROBE, _probed_memory(phase="probe"), _obs(tip=(255.0, 200.0), gap_px=5.0), hidden),
        (Phase.ENABLE_SHADOW, _probed_memory(phase="enable_shadow"), no_sh, none),
        (Phase.ENABLE_SHADOW, _probed_memory(phase="enable_shadow"), sh_on, free),
        (Phase.ENABLE_SHADOW, _probed_memory(phase="enable_shadow"), no_sh, hidden),
        (Phase.PROBE_SHADOW, _probed_memory(phase="probe_shadow", shadow_seen=True), sh_on, free),
        (Phase.PROBE_SHADOW, _shadow_probed_memory(phase="probe_shadow"), sh_on, free),
        (Phase.PROBE_SHADOW, _shadow_probed_memory(phase="probe_shadow", shadow_gone=1), no_sh, none),
        (Phase.SLIDE, _shadow_probed_memory(phase="slide"), sh_on, free),
        (Phase.SLIDE, _shadow_probed_memory(phase="slide"), at, free),
        (Phase.SLIDE, _shadow_probed_memory(phase="slide"), no_sh, none),
        (Phase.SLIDE, _shadow_probed_memory(phase="slide", shadow_gone=1), no_sh, hidden),
        (Phase.SLIDE, _shadow_probed_memory(True, phase="slide", near_end=True, samples=samples), end_frame, none),
        (Phase.SLIDE, _shadow_probed_memory(True, phase="slide", near_end=True, samples=few), end_frame, none),
        (Phase.WIDEN, _shadow_probed_memory(True, phase="widen", near_end=True, samples=few), end_frame, none),
        (Phase.WIDEN, _shadow_probed_memory(True, phase="widen", samples=few),
         _obs(tip=tuple(target - 30 * u_t), shadow=tuple(target), target=tuple(target), ts=tuple(target)), free),
        (Phase.ENDGAME, _shadow_probed_memory(True, phase="endgame", near_end=True, samples=samples), end_frame, none),
        (Phase.SHADOW_LOST, _shadow_probed_memory(phase="shadow_lost", shadow_gone=3), no_sh, none),
        (Phase.SHADOW_LOST, _shadow_probed_memory(phase="shadow_lost", shadow_gone=3), sh_on, free),
        (Phase.RETREAT, _shadow_probed_memory(phase="retreat", shadow_gone=3), no_sh, hidden),
        (Phase.RETREAT, _shadow_probed_memory(phase="retreat", shadow_gone=3), no_sh, none),
        (Phase.HOLD, _shadow_probed_memory(phase="hold"), no_sh, none),
        (Phase.HOLD, _shadow_probed_memory(phase="hold"), sh_on, free),
        (Phase.ARRIVE, _shadow_probed_memory(phase="arrive"), at, free),
    ]


def _next(was: Phase, mem: ServoMemory, obs: Observation, cert: Certificate):
    assert mem.phase == was.value
    mem, est = _est(mem, obs)
    est, mem = cert_check(CFG, mem, est, cert, obs.size)
    return next_phase(CFG, mem, est, cert, obs.size)[0]


def test_every_phase_next_phase_decides_is_one_the_table_allows_after_the_previous_one():
    seen: dict[Phase, set] = {}
    for i, (was, mem, obs, cert) in enumerate(_situations()):
        phase = _next(was, mem, obs, cert)
        assert not isinstance(phase, Command), (i, was, phase)
        assert phase in TRANSITIONS[was], (i, was, phase)
        seen.setdefault(was, set()).add(phase)
    # the situations are not vacuous: every phase was a previous phase, and they lead to every phase
    assert set(seen) == set(Phase)
    assert set().union(*seen.values()) == set(Phase)


def test_a_retreat_before_any_shadow_was_seen_may_go_back_to_enabling_it():
    mem = _probed_memory(phase="retreat")  # (PROBE and ENABLE_SHADOW may retreat: the table says so)
    phase = _next(Phase.RETREAT, mem, _obs(tip=(255.0, 200.0), gap_px=60.0), Certificate(1.0))
    assert phase is Phase.ENABLE_SHADOW
    assert phase in TRANSITIONS[Phase.RETREAT]


def test_a_floating_target_may_arrive_on_the_frame_its_shadow_jacobian_is_complete():
    mem = _shadow_probed_memory(phase="probe_shadow")
    phase = _next(Phase.PROBE_SHADOW, mem, _obs(tip=(260.0, 280.0), shadow=(300.0, 330.0)), Certificate(2.0, True))
    assert phase is Phase.ARRIVE
    assert phase in TRANSITIONS[Phase.PROBE_SHADOW]


def test_the_transition_table_is_closed_and_arrival_is_final():
    assert set(TRANSITIONS) == set(Phase)
    for was, nxt in TRANSITIONS.items():
        assert nxt <= set(Phase) and was in nxt, was  # (a phase may last)
    assert TRANSITIONS[Phase.ARRIVE] == {Phase.ARRIVE}
    assert Phase.ENDGAME not in TRANSITIONS[Phase.PROBE] | TRANSITIONS[Phase.ENABLE_SHADOW]  # no endgame unseen


def _drive(scene, ctrl, steps: int = 200):
    """The closed loop of ``ctrl`` on ``scene`` with the oracle's view and an exact robot: (command, memory) per
    frame, until arrival, a verdict or ``steps`` frames."""
    op, rng = SceneOracle(), np.random.default_rng(0)
    op.reset(scene, rng)
    robot = SimRobot(scene.rcm, scene.pose)
    mem = ctrl.init_memory(task_of(scene))
    for _ in range(steps):
        obs = dataclasses.replace(op.observe(scene.with_pose(robot.pose), rng), joints=robot.joints())
        cmd, mem = ctrl.decide(obs, mem)
        yield cmd, mem
        if cmd.arrive or cmd.abort:
            return
        robot.move(cmd)


@pytest.mark.parametrize("k", [0, 1])
def test_a_closed_loop_only_takes_transitions_the_table_allows(k):
    """On a benchmark scene (floating, retinal) the phase each frame leaves the servo in follows the table."""
    frames = list(_drive(_benchmark_scene(k), make_controller({"name": "servo"})))
    assert frames[-1][0].arrive
    phases = [Phase(m.inner.phase) for _, m in frames]
    for a, b in zip(phases, phases[1:]):
        assert b in TRANSITIONS[a], (k, a, b)
    assert {Phase.PROBE, Phase.PROBE_SHADOW, Phase.SLIDE, Phase.ARRIVE} <= set(phases)
    if k == 1:  # (retinal: its shadow hides under the cannula at the end)
        assert Phase.ENDGAME in phases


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
        goal = cmd = None
        for cmd, mem in _drive(scene, make_controller({"name": "servo"})):
            if mem.phase == "endgame" and goal is None:
                goal = np.array(mem.goal)
        assert cmd.arrive, (k, cmd)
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


def test_a_low_lights_light_ray_samples_stay_on_the_ray():
    """Benchmark scene 203 under the robustness sweep's light (−1, 2, −3): B is probed near the light's height, a
    loose sample threshold samples a slide that trails the target shadow by 4.4 px and the fit ends below the retina
    (a contact); the tight along-line bound waits for the shadow and it lands."""
    scene = light_scene(_benchmark_scene(203), "light_4", 203, S.SceneConfig())
    res = run_scene(scene, make_controller({"name": "servo"}), OraclePerception(), max_steps=300)
    assert res.outcome == "success", res.reason
    assert abs(res.metrics["clearance"] - CFG.standoff_mm) < 0.05


@pytest.mark.parametrize("k", [0, 8, 15])
def test_floating_targets_land_with_hand_marks_4px_off(k):
    """Marks clicked 4 px off (512 px frame) put the target shadow's mark off the light line through the target's:
    the servo reads that inconsistency off the marks and widens its across-line bound by it (these episodes were
    lost for want of a light-ray sample before), and never touches the retina."""
    from eyels.closed_loop import compose_config
    from eyels.runner import make_payload, rerun_episode

    payload, _ = make_payload(compose_config(["eval=benchmark", "perception=oracle", "controller=servo",
                                              "perception.mark_error_px=4"]))
    r = rerun_episode(payload, k, record=False)
    assert r.kind == "floating" and r.outcome == "success", r.reason
    assert r.metrics["min_clearance"] > 0.0


def test_a_stub_quality_left_on_a_frame_whose_shadow_tip_was_taken_away_is_no_stub():
    """A gate that drops the shadow tip may leave its quality: the servo reads a frame without a shadow tip, no
    crash (the shipped learned loop met this on a benchmark episode)."""
    from eyels.contracts import ShadowQuality
    from eyels.control.servo import keeps_stub

    o = dataclasses.replace(_obs(shadow=None), shadow_quality=ShadowQuality.RIM)
    assert keeps_stub(CFG, o, True) and keeps_stub(CFG, o, False)


def test_the_innovation_gate_holds_a_jump_its_jacobian_cannot_explain_and_follows_a_persistent_one():
    """A keypoint is checked against its Jacobian's prediction from its last accepted frame: a move the Jacobian
    explains passes, a one-frame 60 px jump does not, and ``innovation_frames`` jumps in a row start a new track."""
    from eyels.control.servo.estimator import ServoMemory, _innovation_gate

    B = np.array([[200.0, 0.0, 50.0], [0.0, 200.0, 30.0]])
    v0, v1 = np.zeros(3), np.array([0.3, 0.0, -0.2])
    sh0 = np.array([300.0, 300.0])
    mem = ServoMemory(sh_ref=(tuple(sh0), tuple(v0)))
    follows = sh0 + B @ v1 + 2.0
    mem1, _, ok = _innovation_gate(CFG, mem, v1, np.zeros(2), follows, None, B, 0.0, 1024)
    assert ok and mem1.sh_rej == 0 and mem1.sh_ref[0] == tuple(follows)
    jumped = follows + np.array([60.0, 0.0])
    m = mem
    for i in range(CFG.innovation_frames):
        m, tip_ok, ok = _innovation_gate(CFG, m, v1, np.zeros(2), jumped, None, B, 0.0, 1024)
        assert tip_ok  # (no tip Jacobian yet: accepted)
        assert ok == (i == CFG.innovation_frames - 1), i
    assert m.sh_rej == 0 and m.sh_ref[0] == tuple(jumped)
    # measured noise widens the gate: the same jump passes at σ = 20 px
    _, _, ok = _innovation_gate(CFG, mem, v1, np.zeros(2), jumped, None, B, 20.0, 1024)
    assert ok


def test_an_outlier_shadow_tip_is_held_not_taken_as_a_light_ray_sample():
    """A fault-campaign episode (oracle keypoints, each jumping 20–80 px for a frame with probability 0.059): with the
    innovation gate off an outlier became a light-ray sample and the endgame descended onto the retina; the gate holds
    it and the episode lands."""
    from eyels.closed_loop import compose_config
    from eyels.runner import make_payload, rerun_episode

    base = ["perception=oracle", "controller=servo", "perception.outlier_prob=0.059", "eval.num_targets=50",
            "eval.seed=191", "eval.benchmark=false"]
    payload, _ = make_payload(compose_config(base))
    r = rerun_episode(payload, 25, record=False)
    assert r.outcome == "success", r.reason
    assert r.metrics["min_clearance"] > 0.03
    payload, _ = make_payload(compose_config([*base, "controller.innovation_px=1000", "controller.innovation_frac=10"]))
    assert rerun_episode(payload, 25, record=False).outcome == "contact"


@pytest.mark.parametrize("overrides, k", [
    # 2 px keypoint noise and a frame of latency: a gate armed before the tip's model measured the noise took noise
    # for the eye's motion (a 0.5 mm offset) and the endgame touched
    (["experiment=robust_noise2_latency1"], 741),
    # ... and a gate armed on a fit of as few frames as it has parameters (σ ≈ 0 at 10 frames): the same, once
    (["experiment=robust_noise2_latency1"], 183),
    # an 80 px outlier of the shadow tip mid-slide: steering on it (rejected, but kept for the law) descended 0.4 mm
    # and the shield, certifying from the same outlier, let the next steps down
    (["perception=oracle", "controller=servo", "eval.num_targets=100", "eval.seed=5", "eval.benchmark=false",
      "perception.outlier_prob=0.08"], 4),
])
def test_the_innovation_gate_under_noise_and_outliers_does_not_touch(overrides, k):
    from eyels.closed_loop import compose_config
    from eyels.runner import make_payload, rerun_episode

    payload, _ = make_payload(compose_config(overrides))
    r = rerun_episode(payload, k, record=False)
    assert r.outcome != "contact", r.reason
    assert r.metrics["min_clearance"] > 0.03


def test_an_outlier_then_a_poorly_predicted_move_is_no_eye_motion():
    """Fault campaign (oracle, outliers p = 0.074, eval.seed=1085, episode 48): a tip outlier, then the true tip after
    a slide its Jacobian predicted 20 px off, were taken for the eye's motion and every keypoint shifted by it — the
    endgame touched. The eye moved only if the rejected jumps agree and a shadow in view moved with them; it lands."""
    from eyels.closed_loop import compose_config
    from eyels.runner import make_payload, rerun_episode

    payload, _ = make_payload(compose_config(["perception=oracle", "controller=servo", "perception.outlier_prob=0.074",
                                              "eval.num_targets=50", "eval.seed=1085", "eval.benchmark=false"]))
    r = rerun_episode(payload, 48, record=False)
    assert r.outcome == "success", r.reason
    assert r.metrics["min_clearance"] > 0.03
