"""The paper's controller, branch by branch, on observations whose right answer the geometry fixes.

Scenes are built so the 3-D truth decides the answer (a trajectory passing 1 mm above the target
must turn down, a tip 1 mm beyond it must back out, ...); the Observation comes from the oracle, so
the controller sees only pixels.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from eyels import geometry as g
from eyels.control.base import ControlConfigError
from eyels.control import rcm
from eyels.control.registry import make_controller
from eyels.control.robust import RobustController
from eyels.control.shield import Safety
from eyels.contracts import Command, TargetKind, TaskSpec, View
from eyels.control.paper import PaperConfig, PaperController, PaperMemory, decide, horizontal_correction
from helpers import SceneOracle
from eyels.scene import SceneConfig, episode_rng, sample_scene

ALG1 = PaperMemory(phase="shadow_align", shadow_seen=True)


def _scene(k: int = 0, size: int = 512, kind: str | None = None):
    cfg = SceneConfig(image_size=size)
    for j in range(k, k + 200):
        s = sample_scene(episode_rng(7, j), cfg)
        if kind is None or s.target.kind == kind:
            return s
    raise AssertionError("no scene of that kind")


def _aimed(scene, aim: np.ndarray, along_mm: float):
    """The scene with the shaft aimed at ``aim`` and the tip ``along_mm`` from it along the shaft
    (negative = short of it, positive = beyond it)."""
    rcm = np.asarray(scene.rcm)
    u = (aim - rcm) / np.linalg.norm(aim - rcm)
    return scene.with_pose(g.pose_from_tip(rcm, aim + along_mm * u))


def _camera_ray_point(scene, p: np.ndarray, s_mm: float) -> np.ndarray:
    """The point ``s_mm`` from p along the camera ray through p (towards the camera if s > 0):
    every such point projects onto the same pixel as p (the target's vertical line l_t^v)."""
    c = scene.camera.position
    return p + s_mm * (c - p) / np.linalg.norm(c - p)


def _floating_case():
    """A floating target with visible cannula shadow when the shaft is aimed at it from 1.5 mm short."""
    for j in range(400):
        s = sample_scene(episode_rng(11, j), SceneConfig())
        if s.target.kind != "floating" or g.tip_clearance(np.asarray(s.target.xyz)) < 2.0:
            continue
        per = SceneOracle(occlusion=False)
        ok = True
        for s_mm, along in ((1.0, -1.5), (-1.0, -1.5), (0.0, -1.0), (0.0, 1.0)):
            aim = _camera_ray_point(s, np.asarray(s.target.xyz), s_mm)
            sc = _aimed(s, aim, along)
            per.reset(sc, None)
            o = per.observe(sc)
            if not (o.cannula_visible and o.shadow_visible):
                ok = False
                break
        if ok:
            return s
    raise AssertionError("no usable floating scene")


@pytest.fixture(scope="module")
def floating_scene():
    return _floating_case()


def _obs(scene, occlusion: bool = False):
    per = SceneOracle(occlusion=occlusion)
    per.reset(scene, None)
    return per.observe(scene)


CFG = PaperConfig()


def test_trajectory_above_target_turns_down(floating_scene):
    s = floating_scene
    aim = _camera_ray_point(s, np.asarray(s.target.xyz), +1.0)  # passes 1 mm above the target
    cmd, mem = decide(CFG, _obs(_aimed(s, aim, -1.5)), ALG1)
    assert cmd.phase == "shadow_align" and cmd.d_polar_deg == pytest.approx(+0.5) and cmd.d_r_mm == 0.0
    assert mem.esp is not None


def test_trajectory_below_target_turns_up(floating_scene):
    s = floating_scene
    aim = _camera_ray_point(s, np.asarray(s.target.xyz), -1.0)  # passes 1 mm below the target
    cmd, _ = decide(CFG, _obs(_aimed(s, aim, -1.5)), ALG1)
    assert cmd.phase == "shadow_align" and cmd.d_polar_deg == pytest.approx(-0.5)


def test_on_trajectory_short_of_target_inserts(floating_scene):
    s = floating_scene
    cmd, _ = decide(CFG, _obs(_aimed(s, np.asarray(s.target.xyz), -1.0)), ALG1)
    assert cmd.phase == "insert" and cmd.d_r_mm == pytest.approx(+0.067) and cmd.d_polar_deg == 0.0


def test_tip_beyond_target_backs_out(floating_scene):
    s = floating_scene
    cmd, _ = decide(CFG, _obs(_aimed(s, np.asarray(s.target.xyz), +1.0)), ALG1)
    assert cmd.phase == "insert" and cmd.d_r_mm == pytest.approx(-0.067)


def test_tip_at_target_arrives(floating_scene):
    s = floating_scene
    cmd, _ = decide(CFG, _obs(_aimed(s, np.asarray(s.target.xyz), 0.0)), ALG1)
    assert cmd.arrive and not cmd.is_motion


def test_tip_over_its_shadow_goes_up_and_out():
    """Tip 0.05 mm above the retina: its shadow sits under it → safety, even though other branches apply."""
    for j in range(200):
        s = sample_scene(episode_rng(3, j), SceneConfig())
        rcm = np.asarray(s.rcm)
        foot = np.array([s.target.xyz[0] - 1.5, s.target.xyz[1], 0.0])
        foot[2] = float(g.retina_z(foot[0], foot[1])) + 0.05
        sc = s.with_pose(g.pose_from_tip(rcm, foot))
        o = _obs(sc)
        if o.shadow_visible and o.cannula_visible:
            break
    d = math.dist(o.tip, o.shadow_tip)
    assert d <= g.px_scale(512) * CFG.sigma_app
    cmd, mem = decide(CFG, o, ALG1)
    assert cmd.phase == "safety" and cmd.d_r_mm < 0 and cmd.d_polar_deg < 0
    assert mem.safety_steps == 1


def test_safety_has_priority_over_vertical_branch():
    """Constructed pixels: p_esp far from ts (a ΔV branch) but tip on its shadow → safety wins."""
    o = _synthetic(tip=(200.0, 250.0), tip_dir=(1.0, 0.0), cs=(203.0, 252.0), cs_dir=(0.6, 0.8),
                   target=(260.0, 250.0), ts=(262.0, 300.0), lp=(300.0, 20.0), trocar=(-200.0, 250.0))
    cmd, _ = decide(CFG, o, ALG1)
    assert cmd.phase == "safety"
    far = replace(o, shadow_tip=np.array([150.0, 300.0]))
    cmd2, _ = decide(CFG, far, ALG1)
    assert cmd2.phase == "shadow_align"


def _synthetic(tip, tip_dir, cs, cs_dir, target, ts, lp, trocar, size=512):
    from eyels.contracts import Observation

    a = lambda v: None if v is None else np.asarray(v, float)  # noqa: E731
    return Observation(size=size, tip=a(tip), tip_dir=a(tip_dir), shadow_tip=a(cs), shadow_dir=a(cs_dir),
                       target=a(target), target_shadow=a(ts), light_tip=a(lp), trocar=a(trocar))


def test_horizontal_alignment_turns_towards_target():
    """The ΔH sign the controller picks reduces the image angle between trocar→tip and trocar→target."""
    s = _scene(0)
    per = SceneOracle()
    checked = 0
    for daz in (-6.0, -3.5, 3.5, 6.0):
        sc = s.with_pose(g.step_pose(s.pose, d_azimuth_deg=daz))
        per.reset(sc, None)
        o = per.observe(sc)

        def angle(ob):
            a, b = ob.tip - ob.trocar, ob.target - ob.trocar
            return abs(math.atan2(a[0] * b[1] - a[1] * b[0], a @ b))

        cmd, _ = decide(CFG, o, PaperMemory())
        if cmd.d_azimuth_deg == 0.0:
            continue
        assert cmd.phase == "align_h" and cmd.d_r_mm == 0.0 and cmd.d_polar_deg == 0.0
        o2 = per.observe(sc.with_pose(g.step_pose(sc.pose, d_azimuth_deg=cmd.d_azimuth_deg)))
        assert angle(o2) < angle(o)
        checked += 1
    assert checked >= 3


def test_distance_alignment_side_matches_angle_side():
    th = PaperController().cfg
    from eyels.control.paper import _thresholds

    t = _thresholds(th, 512)
    trocar, target = (-200.0, 250.0), (250.0, 250.0)
    for dy in (-20.0, 20.0):
        far = horizontal_correction((0.0, 250.0 + dy), (1.0, 0.0), target, trocar, t)  # angle regime
        near = horizontal_correction((240.0, 250.0 + dy), (1.0, 0.0), target, trocar, t)  # distance regime
        assert far == near != 0
    assert horizontal_correction((240.0, 250.4), (1.0, 0.0), target, trocar, t) == 0  # within 1 px at 512


def test_enabling_shadow_rotates_down_and_inserts():
    o = _synthetic(tip=(100.0, 250.0), tip_dir=(1.0, 0.0), cs=None, cs_dir=None, target=(300.0, 250.0),
                   ts=(310.0, 300.0), lp=(300.0, 20.0), trocar=(-200.0, 250.0))
    cmd, mem = decide(CFG, o, PaperMemory())
    assert cmd.phase == "enable_shadow" and cmd.d_polar_deg == pytest.approx(0.5) and cmd.d_r_mm == pytest.approx(0.067)
    assert mem.phase == "enable_shadow" and mem.enable_ref_px == pytest.approx(300.0)
    # the tip's image fell back towards the trocar: hold_view withholds ΔV, the insertion catches up
    back = replace(o, tip=np.array([95.0, 250.0]))
    cmd2, _ = decide(CFG, back, mem)
    assert cmd2.d_polar_deg == 0.0 and cmd2.d_r_mm > 0
    lit = PaperConfig(enable_compensation="concurrent")
    cmd3, _ = decide(lit, back, mem)
    assert cmd3.d_polar_deg > 0 and cmd3.d_r_mm > 0
    # beyond the target (in the image, from the trocar): rotate down without inserting
    beyond = replace(o, tip=np.array([320.0, 250.0]))
    cmd4, _ = decide(CFG, beyond, PaperMemory(phase="enable_shadow"))
    assert cmd4.d_polar_deg > 0 and cmd4.d_r_mm == 0.0


def test_lost_shadow_hold_then_abort():
    cfg = PaperConfig(on_shadow_lost="hold", lost_patience=3)
    o = _synthetic(tip=(200.0, 250.0), tip_dir=(1.0, 0.0), cs=None, cs_dir=None, target=(260.0, 250.0),
                   ts=(262.0, 300.0), lp=(300.0, 20.0), trocar=(-200.0, 250.0))
    mem = ALG1
    cmds = []
    for _ in range(3):
        c, mem = decide(cfg, o, mem)
        cmds.append(c)
    assert [c.phase for c in cmds] == ["hold", "hold", "lost"]
    assert not any(c.is_motion for c in cmds) and "shadow lost" in cmds[-1].abort


def test_lost_shadow_reenable_or_safety_by_where_it_vanished():
    cfg = PaperConfig(on_shadow_lost="reenable")
    o = _synthetic(tip=(200.0, 250.0), tip_dir=(1.0, 0.0), cs=None, cs_dir=None, target=(260.0, 250.0),
                   ts=(262.0, 300.0), lp=(300.0, 20.0), trocar=(-200.0, 250.0))
    far = replace(ALG1, last_shadow_gap_px=80.0)  # vanished far from the cannula (e.g. the rim)
    c, _ = decide(cfg, o, far)
    assert c.phase == "enable_shadow" and c.d_polar_deg > 0
    near = replace(ALG1, last_shadow_gap_px=5.0)  # vanished under the cannula: overlap
    c, _ = decide(cfg, o, near)
    assert c.phase == "safety" and c.d_r_mm < 0 and c.d_polar_deg < 0


def test_parallel_lines_and_invisible_cannula_hold():
    o = _synthetic(tip=(200.0, 250.0), tip_dir=(1.0, 0.0), cs=(200.0, 300.0), cs_dir=(0.0, 1.0),
                   target=(260.0, 250.0), ts=(262.0, 300.0), lp=(262.0, 0.0), trocar=(-200.0, 250.0))
    # l_lp->t vertical through col 260-262 and the shadow line vertical at col 200: nearly parallel
    o = replace(o, target=np.array([262.0, 250.0]), light_tip=np.array([262.0, 0.0]))
    c, mem = decide(CFG, o, ALG1)
    assert c.phase == "hold" and mem.esp is None and mem.lost_frames == 1
    gone = replace(o, tip=None, tip_dir=None)
    mem = ALG1
    for _ in range(CFG.lost_patience):
        c, mem = decide(CFG, gone, mem)
    assert c.phase == "lost" and "cannula not visible" in c.abort


def test_decisions_do_not_depend_on_frame_size(floating_scene):
    """Thresholds scale with the frame size: the same geometry at 512 and 1024 px decides the same."""
    s = floating_scene
    for s_mm, along in ((1.0, -1.5), (-1.0, -1.5), (0.0, -1.0), (0.0, 1.0), (0.0, 0.0)):
        base = _aimed(s, _camera_ray_point(s, np.asarray(s.target.xyz), s_mm), along)
        big = replace(base, camera=g.Camera.fitting(1024, base.camera.z_mm))
        c1, _ = decide(CFG, _obs(base), ALG1)
        c2, _ = decide(CFG, _obs(big), ALG1)
        assert c1 == c2


def test_distance_alignment_dithers_with_paper_steps():
    """DESIGN §6 trap, measured: near the target a 0.5° ΔH moves the line by more than σ_dis, so ΔH flips."""
    s = _scene(0)
    tgt = np.asarray(s.target.xyz)
    sc = _aimed(s, tgt, -0.4)  # tip 0.4 mm short of the target: distance-based regime
    sc = sc.with_pose(g.step_pose(sc.pose, d_azimuth_deg=0.3))
    per = SceneOracle()
    per.reset(sc, None)
    mem = PaperMemory()
    signs = []
    for _ in range(12):
        o = per.observe(sc)
        assert math.dist(o.tip, o.target) <= g.px_scale(512) * CFG.sigma_close
        c, mem = decide(CFG, o, mem)
        signs.append(np.sign(c.d_azimuth_deg))
        sc = sc.with_pose(g.step_pose(sc.pose, d_azimuth_deg=c.d_azimuth_deg))
    assert 0 not in signs[2:] and mem.h_flips >= 8


def test_registry_and_config_errors():
    c = make_controller({"name": "paper", "sigma_app": 10})
    assert isinstance(c, RobustController) and c.name == "paper"  # every core inside the shared agent
    assert isinstance(c.core, PaperController) and c.core.cfg.sigma_app == 10.0
    with pytest.raises(ControlConfigError, match="valid names: .*paper"):
        make_controller({"name": "nope"})
    with pytest.raises(ControlConfigError, match="sigma_ap"):
        make_controller({"name": "paper", "sigma_ap": 10})
    with pytest.raises(ControlConfigError, match="delta_r_mm"):
        make_controller({"name": "paper", "delta_r_mm": -1})
    with pytest.raises(ControlConfigError, match="lost_patience"):
        make_controller({"name": "paper", "lost_patience": 2.5})
    with pytest.raises(ControlConfigError, match="on_shadow_lost"):
        make_controller({"name": "paper", "on_shadow_lost": "pray"})


def test_command_label_and_signs():
    assert Command(d_r_mm=0.067, d_polar_deg=-0.5).label() == "R+ V-"
    assert Command(phase="hold").label() == "hold [hold]"
    assert Command(arrive=True).label().startswith("StartiOCT")
    assert not Command().is_motion


def test_blind_retreat_under_the_cannula_is_bounded():
    cfg = PaperConfig(on_shadow_lost="reenable", lost_patience=4)
    o = _synthetic(tip=(200.0, 250.0), tip_dir=(1.0, 0.0), cs=None, cs_dir=None, target=(260.0, 250.0),
                   ts=(262.0, 300.0), lp=(300.0, 20.0), trocar=(-200.0, 250.0))
    mem = replace(ALG1, last_shadow_gap_px=5.0)
    phases = []
    for _ in range(4):
        c, mem = decide(cfg, o, mem)
        phases.append(c.phase)
    assert phases == ["safety"] * 3 + ["lost"] and "under the cannula" in c.abort


TASK = TaskSpec(TargetKind.FLOATING, View(512, (255.5, 255.5), 243.2))


def test_core_protocol():
    """The paper's core: no estimate of the retina (no floor: the shield's certificate guards it), it acts by
    :func:`decide`, keeps no record of what the shield let through, steers by p_esp, and its light may be moved."""
    core = PaperController()
    assert core.uses_esp is True and core.moves_light is True
    mem = core.init_memory(TASK)
    assert mem == PaperMemory()
    o = _synthetic(tip=(100.0, 250.0), tip_dir=(1.0, 0.0), cs=None, cs_dir=None, target=(300.0, 250.0),
                   ts=(310.0, 300.0), lp=(300.0, 20.0), trocar=(-200.0, 250.0))
    mem2, plan = core.plan(o, mem, None)
    assert mem2 is mem and plan is None
    assert core.safety(mem, plan) == Safety() and core.safety(mem, plan).floor_z == -math.inf
    assert core.act(o, mem, plan, None) == decide(core.cfg, o, mem)
    assert core.commanded(ALG1, Command(d_r_mm=-0.1, phase="guard")) is ALG1


def test_needs_and_waits_for_the_shadow():
    """A missing shadow stops the paper (the shared hold) once one was seen — unless it was last seen within
    σ_merge of the cannula's image, where the paper's own safety retreat handles it; before its first shadow it
    waits for one (descends blindly: the enabling shadow)."""
    core = PaperController()
    o = _synthetic(tip=(200.0, 250.0), tip_dir=(1.0, 0.0), cs=None, cs_dir=None, target=(260.0, 250.0),
                   ts=(262.0, 300.0), lp=(300.0, 20.0), trocar=(-200.0, 250.0))
    assert core.needs_shadow(PaperMemory(shadow_seen=True, last_shadow_gap_px=200.0), o)
    assert core.needs_shadow(PaperMemory(shadow_seen=True), o)  # seen, gap unknown
    assert not core.needs_shadow(PaperMemory(shadow_seen=True, last_shadow_gap_px=5.0), o)
    assert not core.needs_shadow(PaperMemory(), o)
    # σ_merge = 40 px at 1024: a 30 px gap is beyond it at 512 px, within it at 1024 px
    seen30 = PaperMemory(shadow_seen=True, last_shadow_gap_px=30.0)
    assert core.needs_shadow(seen30, o) and not core.needs_shadow(seen30, replace(o, size=1024))
    assert core.waits_for_shadow(PaperMemory()) and not core.waits_for_shadow(ALG1)


def test_robust_disabled_is_the_paper_as_published():
    """``controller.robust.enabled: false`` runs the core alone: the commands are :func:`decide`'s, frame by frame,
    where the shared agent's shield changes them (the tip's image by the light tip's, no shadow seen yet: no blind
    descent is certified, the enabling shadow's ΔV down and ΔR in are cut to a level step)."""
    o = _synthetic(tip=(250.0, 250.0), tip_dir=(1.0, 0.0), cs=None, cs_dir=None, target=(300.0, 250.0),
                   ts=(310.0, 300.0), lp=(230.0, 290.0), trocar=(-200.0, 250.0))  # tip–light tip 45 px (< 50 at 512)
    o = replace(o, joints=(10.0, 0.0, 40.0))
    published = make_controller({"name": "paper", "robust": {"enabled": False}})
    shared = make_controller({"name": "paper"})
    m_pub, m_sh, mem = published.init_memory(TASK), shared.init_memory(TASK), PaperMemory()
    for _ in range(3):
        want, mem = decide(CFG, o, mem)
        got, m_pub = published.decide(o, m_pub)
        assert got == want and want.phase == "enable_shadow" and want.d_polar_deg > 0 and want.d_r_mm > 0
        assert m_pub.inner == mem
        cmd, m_sh = shared.decide(o, m_sh)
        assert cmd.phase == "guard" and cmd != want
        q = o.joints
        after = rcm.tip_offset((q[0] + cmd.d_r_mm, q[1] + cmd.d_azimuth_deg, q[2] + cmd.d_polar_deg))
        assert after[2] == pytest.approx(rcm.tip_offset(q)[2], abs=1e-6)  # no descent
        wanted = rcm.tip_offset((q[0] + want.d_r_mm, q[1] + want.d_azimuth_deg, q[2] + want.d_polar_deg))
        assert wanted[2] < rcm.tip_offset(q)[2] - 0.05  # the paper's step descends ...
        np.testing.assert_allclose(after[:2], wanted[:2], atol=1e-9)  # ... the shield keeps its lateral part only
