"""The metric controller: calibration-derived constants, the triangulated tip against the truth, convergence."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from eyels import geometry as g
from eyels import scene as S
from eyels.runner import run_scene
from eyels.contracts import Command, TargetKind, TaskSpec, View
from eyels.control import rcm
from eyels.control.base import ControlConfigError
from eyels.control.registry import make_controller
from eyels.control.metric import (MetricConfig, MetricController, MetricMemory, decide, episode_constants, plan,
                                  safety, tip_estimate)
from eyels.control.robust import RobustController
from eyels.control.shield import Safety
from eyels.sim.oracle import OraclePerception
from eyels.sim.robot import SimRobot
from helpers import SceneOracle


def _scene(k: int) -> S.Scene:
    return S.sample_scene(S.episode_rng(S.BENCHMARK_SEED, k), S.SceneConfig())


def _kind(kind: str, n: int) -> list[int]:
    return [k for k in range(40) if _scene(k).target.kind == kind][:n]


def _obs_at(scene: S.Scene, pose: g.Pose):
    op = SceneOracle()
    rng = np.random.default_rng(0)
    op.reset(scene, rng)
    robot = SimRobot(scene.rcm, pose)
    return dataclasses.replace(op.observe(scene.with_pose(pose), rng), joints=robot.joints())


def _pose_above_target(scene: S.Scene, h: float) -> g.Pose:
    t = np.asarray(scene.target.xyz) + [0.0, 0.0, h]
    return g.pose_from_tip(np.asarray(scene.rcm), t)


#: each refinement off (the metric controller as first published), so a test turns on the one it is about
BARE = MetricConfig(tip_source="triangulate", offset_window=1, offset_arm=1, offset_rim_px=0.0, offset_freeze_px=0.0,
                    max_ray_gap_mm=0.0, arrive_check_px=0.0, trocar_source="mark")


def _task(scene: S.Scene) -> TaskSpec:
    size = int(scene.camera.size)
    return TaskSpec(TargetKind(scene.target.kind), View(size, ((size - 1) / 2.0,) * 2, 0.95 * size / 2.0))


def replace_kind(task: TaskSpec, kind: TargetKind) -> TaskSpec:
    return dataclasses.replace(task, kind=kind)


def _floating_above(h: float = 2.0):
    """The first floating benchmark scene, its oracle observation with the tip ``h`` mm above the target, and that
    tip's true position (mm)."""
    scene = _scene(_kind("floating", 1)[0])
    pose = _pose_above_target(scene, h)
    return scene, _obs_at(scene, pose), g.tip_position(np.asarray(scene.rcm), pose)


def test_defaults_are_the_refined_metric_controller():
    """The defaults are the former ``experiment=metric_learned`` settings: each refinement on."""
    cfg = MetricConfig()
    assert (cfg.tip_source, cfg.offset_window, cfg.offset_arm) == ("auto", 5, 3)
    assert (cfg.offset_rim_px, cfg.offset_freeze_px, cfg.max_ray_gap_mm, cfg.arrive_check_px) == (40.0, 60.0, 0.5, 40.0)
    assert make_controller({"name": "metric"}).core.cfg == cfg


def test_config_validation_names_the_key():
    c = make_controller({"name": "metric", "light_xyz": [1, 5.5, -1]})
    assert isinstance(c, RobustController) and isinstance(c.core, MetricController)
    assert c.core.cfg.light_xyz == (1.0, 5.5, -1.0)
    assert c.core.moves_light is False and c.core.uses_esp is False  # calibrated to the light: never moved
    with pytest.raises(ControlConfigError, match="light_error_mm"):
        make_controller({"name": "metric", "light_error_mm": -0.1})
    with pytest.raises(ControlConfigError, match="offset_gate_mm"):
        make_controller({"name": "metric", "offset_gate_mm": -1})
    with pytest.raises(ControlConfigError, match="offset_reacquire"):
        make_controller({"name": "metric", "offset_reacquire": 0})
    with pytest.raises(ControlConfigError, match="offset_freeze_px"):
        make_controller({"name": "metric", "offset_freeze_px": -5})
    with pytest.raises(ControlConfigError, match="offset_rim_px"):
        make_controller({"name": "metric", "offset_rim_px": 600})
    with pytest.raises(ControlConfigError, match="offset_arm"):
        make_controller({"name": "metric", "offset_arm": 0})
    with pytest.raises(ControlConfigError, match="tip_source"):
        make_controller({"name": "metric", "tip_source": "magic"})
    with pytest.raises(ControlConfigError, match="light_xyz"):
        make_controller({"name": "metric", "light_xyz": [1, 2]})


def test_episode_constants_recover_trocar_and_targets():
    cfg = MetricConfig()
    for k in _kind("floating", 2) + _kind("retinal", 2):
        scene = _scene(k)
        obs = _obs_at(scene, scene.pose)
        retinal = scene.target.kind == "retinal"
        mem = episode_constants(cfg, obs, retinal)
        np.testing.assert_allclose(mem.trocar, scene.rcm, atol=1e-6)
        np.testing.assert_allclose(mem.target, scene.target.xyz, atol=1e-6)
        assert mem.retinal == retinal


def test_the_targets_kind_comes_from_the_task_not_the_marks():
    """A floating target stated retinal is placed where its pixel's ray meets the retina (its shadow mark unread);
    the core's memory takes the kind from the task at reset."""
    scene = _scene(_kind("floating", 1)[0])
    obs = _obs_at(scene, scene.pose)
    as_retinal = episode_constants(MetricConfig(), obs, True)
    assert as_retinal.retinal and abs(g.tip_clearance(np.asarray(as_retinal.target))) < 1e-6
    assert float(np.linalg.norm(np.asarray(as_retinal.target) - scene.target.xyz)) > 0.5
    core = MetricController()
    assert core.init_memory(_task(scene)).retinal is False
    assert core.init_memory(replace_kind(_task(scene), TargetKind.RETINAL)).retinal is True
    mem, _ = plan(MetricConfig(), obs, core.init_memory(replace_kind(_task(scene), TargetKind.RETINAL)))
    np.testing.assert_allclose(mem.target, as_retinal.target, atol=1e-9)


def test_triangulated_tip_matches_the_truth_and_moves_with_the_light_error():
    _, obs, truth = _floating_above()
    assert obs.shadow_visible
    cfg = BARE
    mem = episode_constants(cfg, obs, False)
    P, mem2, fresh = tip_estimate(cfg, obs, mem)
    assert fresh and mem2.triangulated == 1
    np.testing.assert_allclose(P, truth, atol=1e-6)
    # a 1 mm light calibration error moves the triangulated tip (the first one passes the gate);
    # kinematics does not care
    bad = dataclasses.replace(cfg, light_error_mm=1.0, light_error_dir=(0.0, 1.0, 0.0))
    P_bad, _, _ = tip_estimate(bad, obs, episode_constants(bad, obs, False))
    assert 0.05 < float(np.linalg.norm(P_bad - truth)) < 2.0
    kin = dataclasses.replace(bad, tip_source="kinematics")
    P_kin, _, fresh_kin = tip_estimate(kin, obs, episode_constants(kin, obs, False))
    assert not fresh_kin
    np.testing.assert_allclose(P_kin, truth, atol=1e-6)


def test_hidden_shadow_dead_reckons_from_the_last_triangulation():
    scene = _scene(_kind("floating", 1)[0])
    cfg = MetricConfig()
    obs = _obs_at(scene, _pose_above_target(scene, 2.0))
    mem = dataclasses.replace(episode_constants(cfg, obs, False), offset=(0.0, 0.0, 0.25))
    hidden = dataclasses.replace(obs, shadow_tip=None, shadow_dir=None)
    P, _, fresh = tip_estimate(cfg, hidden, mem)
    truth = g.tip_position(np.asarray(scene.rcm), _pose_above_target(scene, 2.0))
    assert not fresh
    np.testing.assert_allclose(P, truth + [0.0, 0.0, 0.25], atol=1e-6)


def test_guard_limits_the_descent_near_the_retina():
    scene = _scene(_kind("retinal", 1)[0])
    cfg = MetricConfig()
    pose = _pose_above_target(scene, 0.3)
    obs = _obs_at(scene, pose)
    cmd, mem = decide(cfg, obs, MetricMemory(retinal=True))
    assert cmd.phase == "guard"  # 0.2 mm to descend, but at most half the 0.25 mm margin above the floor
    robot = SimRobot(scene.rcm, pose)
    robot.move(cmd)
    cl = g.tip_clearance(np.asarray(robot.tip()))
    assert 0.3 - 0.5 * (0.3 - cfg.min_clearance_mm) - 0.01 <= cl < 0.3


def test_holds_then_aborts_without_the_cannula():
    scene = _scene(0)
    obs = dataclasses.replace(_obs_at(scene, scene.pose), tip=None, tip_dir=None)
    cfg = MetricConfig(lost_patience=2)
    cmd, mem = decide(cfg, obs, MetricMemory(retinal=scene.target.kind == "retinal"))
    assert cmd.phase == "hold" and not cmd.is_motion
    cmd, mem = decide(cfg, obs, mem)
    assert cmd.abort and "cannula" in cmd.abort


@pytest.mark.parametrize("kind", ["floating", "retinal"])
def test_converges_with_exact_calibration(kind):
    for k in _kind(kind, 3):
        res = run_scene(_scene(k), make_controller({"name": "metric"}), OraclePerception(), max_steps=200)
        assert res.outcome == "success", res.reason
        assert res.metrics["min_clearance"] > 0.0
        if kind == "floating":
            assert abs(res.metrics["dz"]) < 0.005
        else:
            assert res.metrics["clearance"] == pytest.approx(0.10, abs=0.005)


@pytest.mark.parametrize("tip_source", ["triangulate", "auto"])
def test_light_error_degrades_retinal_standoff_of_a_triangulated_tip_only(tip_source):
    k = _kind("retinal", 1)[0]
    out = []
    bare = {f.name: getattr(BARE, f.name) for f in dataclasses.fields(BARE) if f.name not in ("light_xyz",
                                                                                              "light_error_dir")}
    # a triangulated retinal tip needs its shadow (the shared agent holds when it hides under the cannula at the
    # end, then lost): the core alone shows what the light error does to it
    robust = {"enabled": tip_source != "triangulate"}
    for err in (0.0, 1.0):
        res = run_scene(_scene(k), make_controller({"name": "metric", **bare, "light_error_mm": err, "robust": robust,
                                                    "tip_source": tip_source, "light_error_dir": [0.0, 1.0, 0.0]}),
                        OraclePerception(), max_steps=200)
        out.append(abs(res.metrics["clearance"] - 0.10) if res.outcome == "success" else np.inf)
    if tip_source == "triangulate":
        assert out[0] < 0.005 < out[1]
    else:  # auto: a retinal target's tip from the joints, its position from its pixel: no light in either
        assert out[0] < 0.005 and out[1] < 0.005


def _shifted_shadow(obs, px: float):
    """The observation with its shadow tip moved ``px`` pixels along the shadow's direction."""
    d = np.asarray(obs.shadow_dir, dtype=float)
    return dataclasses.replace(obs, shadow_tip=tuple(np.asarray(obs.shadow_tip, float) + px * d / np.linalg.norm(d)))


def test_offset_gate_rejects_a_jump_then_reacquires_when_it_persists():
    _, obs, truth = _floating_above()
    cfg = BARE
    mem = episode_constants(cfg, obs, False)
    _, mem, fresh = tip_estimate(cfg, obs, mem)
    assert fresh and np.linalg.norm(mem.offset) < 1e-6
    bad = _shifted_shadow(obs, 15.0)
    jump = g.triangulate(mem.camera, bad.tip, bad.shadow_tip, cfg.light, cfg.eye_radius_mm, cfg.min_sin).point - truth
    assert float(np.linalg.norm(jump)) > cfg.offset_gate_mm  # the shifted shadow tip is an outlier
    for i in range(cfg.offset_reacquire - 1):  # rejected: the tip stays where the joints and the old offset put it
        P, mem, fresh = tip_estimate(cfg, bad, mem)
        assert not fresh and len(mem.rejected) == i + 1
        np.testing.assert_allclose(P, truth, atol=1e-6)
    P, mem, fresh = tip_estimate(cfg, bad, mem)  # the same jump every frame: it becomes the estimate
    assert fresh and mem.rejected == ()
    np.testing.assert_allclose(P, truth + jump, atol=1e-6)
    off = dataclasses.replace(cfg, offset_gate_mm=0.0)  # gate off: the old behaviour, every triangulation taken
    P, _, fresh = tip_estimate(off, bad, episode_constants(off, obs, False))
    assert fresh
    np.testing.assert_allclose(P, truth + jump, atol=1e-6)


def test_offset_gate_armed_late_lets_good_triangulations_replace_a_bad_first_one():
    _, obs, truth = _floating_above()
    bad = _shifted_shadow(obs, 15.0)  # the first triangulation off by more than the gate
    for arm, recovered in ((1, False), (2, True)):
        cfg = dataclasses.replace(BARE, offset_arm=arm)
        mem = episode_constants(cfg, obs, False)
        _, mem, fresh = tip_estimate(cfg, bad, mem)
        assert fresh and float(np.linalg.norm(mem.offset)) > cfg.offset_gate_mm
        P, mem, fresh = tip_estimate(cfg, obs, mem)  # a good one: rejected by an armed gate, taken by one not armed
        assert fresh is recovered
        assert (float(np.linalg.norm(P - truth)) < 1e-6) is recovered


def test_offset_freeze_holds_the_offset_while_the_shadow_tip_is_near_the_target_shadow():
    _, obs, truth = _floating_above()
    cfg = dataclasses.replace(BARE, offset_freeze_px=60.0, offset_gate_mm=0.0)
    scale = obs.size / 1024.0
    bad = _shifted_shadow(obs, 3.0)
    near = dataclasses.replace(bad, target_shadow=tuple(np.asarray(bad.shadow_tip) + [40.0 * scale, 0.0]))
    far = dataclasses.replace(bad, target_shadow=tuple(np.asarray(bad.shadow_tip) + [80.0 * scale, 0.0]))
    mem = episode_constants(cfg, near, False)
    _, mem, fresh = tip_estimate(cfg, near, mem)
    assert fresh  # the first triangulation is taken even near the target shadow
    _, mem, _ = tip_estimate(cfg, obs, episode_constants(cfg, obs, False))  # a good first one, then:
    P, mem2, fresh = tip_estimate(cfg, near, mem)
    assert not fresh and mem2.offset == mem.offset  # frozen: the joints carry the good offset
    np.testing.assert_allclose(P, truth, atol=1e-6)
    P, _, fresh = tip_estimate(cfg, far, mem)
    assert fresh and float(np.linalg.norm(P - truth)) > 1e-3  # beyond 60 px the (shifted) shadow is triangulated


def test_auto_tip_source_uses_the_joints_for_retinal_targets_and_the_light_for_floating_ones():
    for kind, kinematic in (("retinal", True), ("floating", False)):
        scene = _scene(_kind(kind, 1)[0])
        pose = _pose_above_target(scene, 1.5)
        obs = _obs_at(scene, pose)
        assert obs.shadow_visible
        truth = g.tip_position(np.asarray(scene.rcm), pose)
        retinal = kind == "retinal"
        ctrl = make_controller({"name": "metric", "tip_source": "auto"}).core
        mem = episode_constants(ctrl.cfg, obs, retinal)
        P, mem, fresh = tip_estimate(ctrl.cfg, _shifted_shadow(obs, 6.0), mem)
        assert fresh is not kinematic
        assert (float(np.linalg.norm(P - truth)) < 1e-6) is kinematic  # a misplaced shadow moves only a triangulation
        # the shared agent holds on a missing shadow only for a retinal target's triangulated tip
        assert ctrl.needs_shadow(mem, obs) is False
        assert ctrl.never_needs_shadow(_task(scene)) is kinematic
        tri = make_controller({"name": "metric", "tip_source": "triangulate"}).core
        _, mem_t, _ = tip_estimate(tri.cfg, obs, episode_constants(tri.cfg, obs, retinal))
        assert tri.needs_shadow(mem_t, obs) is kinematic
        assert tri.needs_shadow(episode_constants(tri.cfg, obs, retinal), obs) is False  # no shadow seen yet
        assert tri.never_needs_shadow(_task(scene)) is False and tri.waits_for_shadow(mem_t) is False


def test_offset_rim_skips_triangulations_of_a_shadow_tip_at_the_view_rim():
    _, obs, _ = _floating_above()
    cfg = dataclasses.replace(BARE, offset_rim_px=40.0)
    mem = episode_constants(cfg, obs, False)
    c, r = mem.camera.center, g.fov_radius_px(mem.camera)
    scale = obs.size / 1024.0
    for inset, taken in ((20.0, False), (60.0, True)):  # px at 1024 inside the rim
        at = dataclasses.replace(obs, shadow_tip=(c + r - inset * scale, c))
        _, m, fresh = tip_estimate(cfg, at, mem)
        assert fresh is taken and (m.triangulated == 1) is taken
    _, m, fresh = tip_estimate(BARE, dataclasses.replace(obs, shadow_tip=(c + r - 20.0 * scale, c)), mem)
    assert fresh  # off: taken
    _, m, fresh = tip_estimate(MetricConfig(), dataclasses.replace(obs, shadow_tip=(c + r - 20.0 * scale, c)), mem)
    assert not fresh  # on by default (40 px)


def _across_shadow(obs, px: float):
    """The observation with its shadow tip moved ``px`` pixels across the light line through the cannula tip."""
    u = np.asarray(obs.tip, float) - np.asarray(obs.light_tip, float)
    n = np.array([-u[1], u[0]]) / np.linalg.norm(u)
    return dataclasses.replace(obs, shadow_tip=tuple(np.asarray(obs.shadow_tip, float) + px * n))


def test_max_ray_gap_refuses_a_shadow_pixel_off_the_tips_light_line():
    _, obs, truth = _floating_above()
    cfg = dataclasses.replace(BARE, max_ray_gap_mm=0.5, offset_gate_mm=0.0)
    mem = episode_constants(cfg, obs, False)
    tri = g.triangulate(mem.camera, obs.tip, obs.shadow_tip, cfg.light, cfg.eye_radius_mm, cfg.min_sin)
    assert tri.gap_mm < 1e-6  # exact keypoints: the camera ray and the light ray meet at the tip
    _, mem, fresh = tip_estimate(cfg, obs, mem)
    assert fresh
    far = _across_shadow(obs, 60.0)  # a dark blob beside the light line (benchmark episode 646: 115 px at 512)
    tri = g.triangulate(mem.camera, far.tip, far.shadow_tip, cfg.light, cfg.eye_radius_mm, cfg.min_sin)
    assert tri.well_conditioned and tri.gap_mm > cfg.max_ray_gap_mm
    assert float(np.linalg.norm(tri.point - truth)) > 0.5  # its midpoint is no tip
    P, mem2, fresh = tip_estimate(cfg, far, mem)
    assert not fresh and mem2.offset == mem.offset  # refused: the joints carry the last offset
    np.testing.assert_allclose(P, truth, atol=1e-6)
    near = _across_shadow(obs, 1.0)  # a keypoint's inconsistency of a pixel is still taken
    assert tip_estimate(cfg, near, mem)[2]
    assert tip_estimate(dataclasses.replace(cfg, max_ray_gap_mm=0.0), far, mem)[2]  # off: taken
    assert MetricConfig().max_ray_gap_mm == 0.5 and not tip_estimate(MetricConfig(), far, mem)[2]  # on by default
    with pytest.raises(ControlConfigError, match="max_ray_gap_mm"):
        make_controller({"name": "metric", "max_ray_gap_mm": -1})


def test_arrive_check_refuses_an_arrival_the_tips_image_contradicts():
    _, obs, _ = _floating_above(0.0)  # the tip at the target: an arrival
    base = dataclasses.replace(BARE, tip_source="kinematics")
    cmd, _ = decide(base, obs, MetricMemory())
    assert cmd.arrive
    chk = dataclasses.replace(base, arrive_check_px=40.0)
    assert decide(chk, obs, MetricMemory())[0].arrive  # the image agrees (the oracle's tip is on the goal's pixel)
    shift = 30.0 * obs.size / 512.0  # 60 px at 1024: the estimate says "arrived", the camera sees the tip elsewhere
    off = dataclasses.replace(obs, tip=(obs.tip[0] + shift, obs.tip[1]))
    assert decide(base, off, MetricMemory())[0].arrive  # off: the estimate alone decides
    # default (with the trocar from its mark: refitted from the tip's image, the estimate follows the image instead)
    assert decide(dataclasses.replace(MetricConfig(), tip_source="kinematics", trocar_source="mark"), off,
                  MetricMemory())[0].abort
    cmd, mem = decide(chk, off, MetricMemory())
    assert not cmd.arrive and "arrival refused" in cmd.abort and mem.phase == "lost"
    with pytest.raises(ControlConfigError, match="arrive_check_px"):
        make_controller({"name": "metric", "arrive_check_px": -1})


def test_safety_reports_the_calibrated_sphere_below_the_tip_as_the_floor():
    """The floor (trocar frame, mm): the calibrated sphere under the estimated tip plus ``min_clearance_mm``; the
    shadow hides by design (the floor governs without it). A verdict (no estimate) reports none."""
    for kind in ("retinal", "floating"):
        scene = _scene(_kind(kind, 1)[0])
        obs = _obs_at(scene, _pose_above_target(scene, 0.8))
        cfg = MetricConfig()
        mem, p = plan(cfg, obs, MetricMemory(retinal=kind == "retinal"))
        P = np.asarray(p[0])
        truth = g.tip_position(np.asarray(scene.rcm), _pose_above_target(scene, 0.8))
        np.testing.assert_allclose(P, truth, atol=1e-6)
        sf = safety(cfg, mem, p)
        assert sf.expect_hidden is True
        want = float(g.retina_z(P[0], P[1])) + cfg.min_clearance_mm - scene.rcm[2]
        assert sf.floor_z == pytest.approx(want, abs=1e-9)
        z = float(rcm.tip_offset(tuple(obs.joints))[2])
        assert z - sf.floor_z == pytest.approx(g.tip_clearance(truth) - cfg.min_clearance_mm, abs=1e-6)
        assert MetricController(cfg).safety(mem, p) == sf
    assert safety(cfg, mem, Command(phase="hold")) == Safety()


def test_the_shield_holds_metric_to_its_floor():
    """With its own guard loosened (descent_frac 0.95) the metric core plans 0.2 mm down from 0.3 mm above a retinal
    target (goal: 0.1 mm standoff); the shared shield allows half the margin above its reported floor (0.125 mm):
    phase guard. The core alone takes the whole step."""
    scene = _scene(_kind("retinal", 1)[0])
    pose = _pose_above_target(scene, 0.3)
    obs = _obs_at(scene, pose)
    loose = {"name": "metric", "descent_frac": 0.95}
    task = _task(scene)

    def after(cmd):
        robot = SimRobot(scene.rcm, pose)
        robot.move(cmd)
        return g.tip_clearance(np.asarray(robot.tip()))

    alone = make_controller({**loose, "robust": {"enabled": False}})
    cmd, _ = alone.decide(obs, alone.init_memory(task))
    assert cmd.phase == "servo" and after(cmd) == pytest.approx(0.1, abs=1e-3)
    shared = make_controller(loose)
    cmd, m = shared.decide(obs, shared.init_memory(task))
    assert cmd.phase == "guard"
    assert after(cmd) == pytest.approx(0.3 - 0.5 * (0.3 - 0.05), abs=1e-3)


def test_the_trocar_is_refitted_from_the_tips_image_and_the_joints():
    """The trocar that puts the forward-kinematics tip on the camera ray through the tip's pixel is the true one; a
    trocar mark 4 px off (512 px frame) misplaces the mark-derived trocar by mm in depth where the sphere is steep,
    and one frame of the tip's image corrects it (``trocar_source: tip``)."""
    from eyels.control.metric import trocar_from_tip

    for k in _kind("retinal", 3):
        scene = _scene(k)
        obs = _obs_at(scene, scene.pose)
        cfg = MetricConfig()
        cam = g.Camera.fitting(int(obs.size), cfg.camera_z_mm, cfg.fov_fill, radius=cfg.eye_radius_mm)
        np.testing.assert_allclose(trocar_from_tip(cam, obs.tip, obs.joints, cfg.eye_radius_mm), scene.rcm, atol=1e-6)
        off = dataclasses.replace(obs, trocar=tuple(np.asarray(obs.trocar) + [4.0, -3.0]))
        mark, _ = plan(MetricConfig(trocar_source="mark"), off, MetricMemory(retinal=True))
        assert float(np.linalg.norm(np.asarray(mark.trocar) - scene.rcm)) > 0.05
        tip, _ = plan(cfg, off, MetricMemory(retinal=True))
        np.testing.assert_allclose(tip.trocar, scene.rcm, atol=1e-6)


@pytest.mark.parametrize("k", [6, 23])
def test_retinal_targets_with_hand_marks_2px_off_land_without_contact(k):
    """Benchmark retinal episodes that touched the retina with the trocar taken from its mark 2 px off (the floor is
    the sphere in the trocar's frame); the trocar refitted from the tip's image lands them at the standoff."""
    from eyels.closed_loop import compose_config
    from eyels.runner import make_payload, rerun_episode

    base = ["eval=benchmark", "perception=oracle", "controller=metric", "perception.mark_error_px=2"]
    payload, _ = make_payload(compose_config(base))
    r = rerun_episode(payload, k, record=False)
    assert r.kind == "retinal" and r.outcome == "success", r.reason
    assert r.metrics["clearance"] == pytest.approx(0.10, abs=0.01)
    payload, _ = make_payload(compose_config([*base, "controller.trocar_source=mark"]))
    assert rerun_episode(payload, k, record=False).outcome == "contact"
