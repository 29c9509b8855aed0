"""Light control: separability and room from the image, the allowed placements, the truth-free walk of the light
probe (on a toy world of marks and joint readings), and light_control=auto in the closed loop."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pytest

from eyels import geometry as g
from eyels.closed_loop import compose_config
from eyels.contracts import Command, Observation, TargetKind, TaskSpec, View
from eyels.control import rcm
from eyels.control.light import (CRAMPED, LightControlConfig, LightControlConfigError, allowed, approach_room, cramped,
                                 light_control_config_from, light_sine, probe_image_distance, score,
                                 separability, shadow_rim_room, start_walk, walk_step)
from eyels.control.robust import RobustConfig, RobustController
from eyels.control.shield import Safety
from eyels.perception.temporal import TemporalConfig
from eyels.runner import EpisodeOptions, _Worker, make_payload, run_episode
from eyels.scene import SceneConfig, episode_rng, sample_scene
from eyels.sim.light_probe import degenerate_scene, degenerate_set, light_joints
from eyels.sim.marks import hand_marks
from helpers import SceneOracle, task_of

AUTO = LightControlConfig(mode="auto")
SIZE = 512
C = (SIZE - 1) / 2.0
VIEW = View(SIZE, (C, C), 0.95 * SIZE / 2.0)
RETINAL = TaskSpec(TargetKind.RETINAL, VIEW)
FLOATING = TaskSpec(TargetKind.FLOATING, VIEW)


def _run(overrides, scene, k: int, max_steps: int, record: bool = True):
    """Benchmark scene k (or a variant ``scene``) in the closed loop of ``overrides`` (oracle perception)."""
    payload, _ = make_payload(compose_config(overrides))
    w = _Worker(payload)
    return run_episode(w.env, w.controller, w.perception, EpisodeOptions(max_steps, record=record), episode=k,
                       seed=1926, scene=scene)


def _frame(target=(300.0, 256.0), target_shadow=None, light=(420.0, 262.0), trocar=(-200.0, 256.0),
           tip=(150.0, 256.0), joints=(10.0, 0.0, 40.0), light_joints=None, light_trocar=None) -> Observation:
    """A constructed frame: the cannula's image on the row 256 from the trocar, through the tip, to the target."""
    a = lambda v: None if v is None else np.asarray(v, float)  # noqa: E731
    return Observation(size=SIZE, tip=a(tip), tip_dir=None if tip is None else np.array([1.0, 0.0]), shadow_tip=None,
                       shadow_dir=None, target=a(target), target_shadow=a(target if target_shadow is None
                                                                             else target_shadow),
                       light_tip=a(light), trocar=a(trocar), joints=joints, light_joints=light_joints,
                       light_trocar=a(light_trocar))


# --------------------------------------------------------------------------- image measurements


def test_light_sine():
    trocar = np.array([0.0, 0.0])
    s, c = light_sine((10.0, 0.0), (20.0, 0.0), trocar)  # light ahead on the line: shadow falls back under it
    assert s == pytest.approx(0.0) and c == pytest.approx(1.0)
    s, c = light_sine((10.0, 0.0), (10.0, 10.0), trocar)
    assert s == pytest.approx(1.0) and c == pytest.approx(0.0)
    s, c = light_sine((10.0, 0.0), (-10.0, 0.0), trocar)  # behind the trocar: along the line, shadow ahead
    assert s == pytest.approx(0.0) and c == pytest.approx(-1.0)
    assert light_sine((10.0, 0.0), (10.0, 0.0), trocar) == (0.0, 1.0)  # undefined: fully degenerate


def test_separability():
    trocar, target, tip = (0.0, 0.0), (100.0, 0.0), (50.0, 0.0)
    lp = (200.0, 100.0 * math.tan(math.radians(30.0)))  # 30° off the cannula's line seen from the target
    s_target, s_tip = light_sine(target, lp, trocar)[0], light_sine(tip, lp, trocar)[0]
    assert s_target == pytest.approx(0.5) and s_tip == pytest.approx(lp[1] / math.hypot(150.0, lp[1]))
    assert separability(tip, target, lp, trocar) == pytest.approx(s_tip)  # the worse of the two
    assert separability(tip, target, lp, trocar, tip_sin=0.35, target_sin=0.5) == pytest.approx(1.0)
    assert separability(tip, target, lp, trocar, tip_sin=0.4, target_sin=0.5) == pytest.approx(s_tip / 0.4)
    assert separability(tip, target, lp, trocar, tip_sin=0.35, target_sin=0.6) == pytest.approx(0.5 / 0.6)


def test_degenerate_scenes_are_degenerate_and_score_below_one():
    for k, kind, scene in degenerate_set(6):
        m = hand_marks(scene)
        tip = g.project(scene.camera, scene.tip)
        assert light_sine(m.target, m.light_tip, m.trocar)[0] < 0.25, (k, kind)  # the detector's min_sin
        o = SceneOracle().observe(scene)
        assert score(o, tip, task_of(scene), AUTO) < 1.0, (k, kind)


def test_approach_room():
    cfg = LightControlConfig(fov_margin_px=0.0, fov_radius_frac=1.0)  # the view: radius 256 about 255.5 at 512 px
    c = 255.5
    assert approach_room((c, c), (c + 40.0, c), 512, cfg) == pytest.approx(40.0)  # the light tip comes first
    assert approach_room((c, c - 236.0), (c, c - 300.0), 512, cfg) == pytest.approx(20.0)  # the rim comes first
    assert approach_room((c, c), (c, c), 512, cfg) == 0.0


def test_shadow_rim_room():
    cfg = LightControlConfig()
    assert shadow_rim_room((C + 10.0, C), SIZE, cfg) == pytest.approx(0.95 * SIZE / 2.0 - 10.0)
    assert shadow_rim_room((C, C + 300.0), SIZE, cfg) < 0.0  # outside the view
    wide = replace(cfg, fov_radius_frac=1.0)
    assert shadow_rim_room((C + 10.0, C), SIZE, wide) == pytest.approx(SIZE / 2.0 - 10.0)


def test_probe_image_distance():
    assert probe_image_distance((5.0, 3.0), (10.0, 0.0), (0.0, 0.0)) == pytest.approx(3.0)  # beside the shaft
    assert probe_image_distance((13.0, 4.0), (10.0, 0.0), (0.0, 0.0)) == pytest.approx(5.0)  # past the tip
    assert probe_image_distance((-3.0, 4.0), (10.0, 0.0), (0.0, 0.0)) == pytest.approx(5.0)  # behind the trocar
    assert probe_image_distance((1.0, 1.0), (0.0, 0.0), (0.0, 0.0)) == pytest.approx(2 ** 0.5)  # a point probe


def test_score_rates_separability_room_and_the_rim():
    s = g.px_scale(SIZE)
    good = _frame(light=(420.0, 400.0))  # far off the cannula's line from the tip and the target
    assert score(good, good.tip, RETINAL, AUTO) >= 1.0
    assert score(_frame(), _frame().tip, RETINAL, AUTO) < 0.2  # the light tip 6 px off the line: degenerate
    # separability alone: the score is the worse of the two sines over their thresholds
    sep = separability(good.tip, good.target, good.light_tip, good.trocar, AUTO.separable_tip_sin, AUTO.separable_sin)
    assert score(good, good.tip, RETINAL, replace(AUTO, approach_room_px=0.0)) == pytest.approx(sep)
    # approach room: the light tip 40 px (at 512) from the target, 100 px at 1024 wanted
    near = _frame(light=(300.0, 296.0), tip=(280.0, 256.0))
    assert score(near, near.tip, RETINAL, AUTO) == pytest.approx(40.0 / (100.0 * s))
    assert score(near, near.tip, RETINAL, replace(AUTO, approach_room_px=0.0)) >= 1.0
    assert score(near, near.tip, RETINAL, replace(AUTO, start_room_px=40.0), start=True) >= 1.0  # start: its own
    # a floating target's shadow 10 px inside the rim: rated at the start only, and not for a retinal target
    rim = _frame(light=(420.0, 400.0), target_shadow=(C, C + 0.95 * C - 10.0))
    want = 10.0 / (AUTO.start_rim_px * s) + (0.95 * SIZE / 2.0 - 0.95 * C) / (AUTO.start_rim_px * s)
    assert score(rim, rim.tip, FLOATING, AUTO, start=True) == pytest.approx(want, abs=1e-9)
    assert score(rim, rim.tip, FLOATING, AUTO, start=False) >= 1.0
    assert score(rim, rim.tip, RETINAL, AUTO, start=True) >= 1.0


def test_cramped_asks_for_room_at_the_first_frame():
    near = _frame(light=(300.0, 296.0))  # 40 px at 512 towards the light tip (< 50)
    why = cramped(near, RETINAL, AUTO)
    assert why and why.startswith(CRAMPED) and "towards the light tip" in why
    assert cramped(near, RETINAL, replace(AUTO, start_room_px=0.0)) is None
    assert cramped(_frame(light=(300.0, 380.0)), RETINAL, AUTO) is None  # 124 px of room
    # a floating target's shadow by the view's rim: its cannula shadow's cap must stand there
    rim = _frame(light=(300.0, 380.0), target_shadow=(C, C + 0.95 * C - 10.0))
    why = cramped(rim, FLOATING, AUTO)
    assert why and why.startswith(CRAMPED) and "rim" in why
    assert cramped(rim, RETINAL, AUTO) is None  # a retinal target's marks: the light cannot move its shadow
    assert cramped(rim, FLOATING, replace(AUTO, start_rim_px=0.0)) is None


def _on_shaft_joints(cannula=(10.0, 0.0, 40.0), light_trocar_mm=(3.0, 8.0, -2.0), frac=0.5):
    """Light-probe joint readings that put its tip on the cannula's shaft (``frac`` of the way to the tip)."""
    p = frac * rcm.tip_offset(cannula) - np.asarray(light_trocar_mm)
    r = float(np.linalg.norm(p))
    return r, math.degrees(math.atan2(p[1], p[0])), math.degrees(math.asin(-p[2] / r))


def test_allowed_reads_the_image_and_the_joints():
    ok = _frame(light=(420.0, 400.0))
    assert allowed(ok, FLOATING, AUTO)
    # the image: the target shadow outside the view (less fov_margin_px) ...
    assert not allowed(replace(ok, target_shadow=np.array([C, C + 0.95 * C - 5.0])), FLOATING, AUTO)
    assert allowed(replace(ok, target_shadow=np.array([C, C + 0.95 * C - 15.0])), FLOATING, AUTO)
    # ... the light probe's image (its trocar's mark to its tip's) across the target
    across = replace(ok, light_trocar=np.array([300.0, 100.0]), light_tip=np.array([300.0, 400.0]))
    assert not allowed(across, FLOATING, AUTO)
    assert allowed(replace(across, light_trocar=None), FLOATING, AUTO)  # not marked: not judged
    assert allowed(across, FLOATING, replace(AUTO, probe_clear_px=0.0))
    beside = replace(across, light_trocar=np.array([340.0, 100.0]), light_tip=np.array([340.0, 400.0]))
    assert allowed(beside, FLOATING, AUTO)  # 40 px at 512 > 30
    # the joints: the light tip on the cannula's shaft, from both joint readings and the robots' registration
    task = replace(FLOATING, light_trocar_mm=(3.0, 8.0, -2.0))
    on = replace(ok, light_joints=_on_shaft_joints())
    assert not allowed(on, task, AUTO)
    assert allowed(on, FLOATING, AUTO)  # no registration: not judged
    assert allowed(replace(on, joints=None), task, AUTO)
    assert allowed(on, task, replace(AUTO, cannula_clearance_mm=0.0))
    off = replace(ok, light_joints=(8.0, 90.0, 10.0))
    tip = np.asarray(task.light_trocar_mm) + rcm.tip_offset(off.light_joints)
    assert g.segment_points_distance(np.zeros(3), rcm.tip_offset(off.joints), tip[None])[0] > 1.0
    assert allowed(off, task, AUTO)


# --------------------------------------------------------------------------- the walk, on a toy world


@dataclass
class Toy:
    """The light probe as the image and the joint readings show it: its tip's image moves ``az_px`` per degree of
    azimuth and ``pol_px`` per degree of polar from ``lp0`` (``bump``: towards the cannula's line by this many px
    per degree either way); ``forbidden(q)`` marks placements (q: the light's joint offsets, deg) as the image
    (the target's shadow out of view) or the joints (the light tip on the cannula's shaft) forbid them."""

    lp0: tuple = (420.0, 250.0)
    az_px: tuple = (0.0, -6.0)
    pol_px: tuple = (-3.0, 0.0)
    bump: float = 0.0
    forbidden: object = None
    how: str = "image"
    target_shadow: tuple | None = None

    def obs(self, q) -> Observation:
        lp = np.asarray(self.lp0) + q[1] * np.asarray(self.az_px) + q[2] * np.asarray(self.pol_px)
        if self.bump:
            lp[1] += self.bump * (abs(q[1]) + abs(q[2])) * (-1.0 if self.lp0[1] > 256.0 else 1.0)
        o = _frame(light=tuple(lp), target_shadow=self.target_shadow, light_joints=(8.0, 90.0 + q[1], 10.0 + q[2]))
        if self.forbidden is not None and self.forbidden(q):
            if self.how == "image":
                o = replace(o, target_shadow=np.array([C, C + 300.0]))
            else:
                o = replace(o, light_joints=_on_shaft_joints())
        return o


TOY_TASK = replace(RETINAL, light_trocar_mm=(3.0, 8.0, -2.0))


def _walk(toy: Toy, cfg: LightControlConfig = AUTO, start: bool = False, task: TaskSpec = TOY_TASK,
          frames: int = 1000):
    """Run a walk on ``toy``: (its end, the light's joint offsets then, the commands, the last Walk)."""
    q = np.zeros(3)
    o = toy.obs(q)
    w = start_walk(o, o.tip, "degenerate light: test", start)
    cmds = []
    for _ in range(frames):
        w, out = walk_step(w, o, task, cfg)
        if not isinstance(out, Command):
            return out, q, cmds, w
        cmds.append(out)
        q = q + np.asarray(out.light)
        o = toy.obs(q)
    raise AssertionError("the walk never ended")


def _step(axis: int, sign: int, deg: float = 2.0) -> Command:
    return Command(phase="light_walk", light=(0.0, sign * deg, 0.0) if axis == 0 else (0.0, 0.0, sign * deg))


def _is_light_step(cmd: Command, cfg: LightControlConfig) -> bool:
    """A light-probe step: no cannula motion, one joint of the probe by ±step_deg (azimuth or polar), r kept."""
    if cmd.is_motion or cmd.arrive or cmd.abort or cmd.phase != "light_walk" or cmd.light is None:
        return False
    dr, daz, dpol = cmd.light
    return dr == 0.0 and sorted(map(abs, (daz, dpol))) == [0.0, pytest.approx(cfg.step_deg)]


def test_a_good_light_needs_no_walk():
    scene = sample_scene(episode_rng(1926, 0), SceneConfig())
    q = light_joints(scene.light)
    o = replace(SceneOracle().observe(scene), light_joints=(q.r_mm, q.azimuth_deg, q.polar_deg))
    w = start_walk(o, o.tip, "why", start=True)
    w2, out = walk_step(w, o, task_of(scene), AUTO)
    assert out == "found" and w2.steps == 0
    degenerate = _frame()  # the light tip 6 px off the cannula's line ahead: a step first
    w2, out = walk_step(start_walk(degenerate, degenerate.tip, "why", False), degenerate, RETINAL, AUTO)
    assert isinstance(out, Command) and _is_light_step(out, AUTO) and w2.steps == 1


def test_the_walk_steps_the_light_probe_to_a_good_allowed_placement():
    toy = Toy()  # the light tip 6 px off the line (above it); +azimuth moves it up, away from the line
    out, q, cmds, w = _walk(toy)
    assert out == "found"
    assert all(_is_light_step(c, AUTO) for c in cmds)
    assert [c.light for c in cmds] == [(0.0, 2.0, 0.0)] * len(cmds)  # straight away from the line
    assert q[1] == pytest.approx(2.0 * len(cmds)) and q[0] == q[2] == 0.0
    o = toy.obs(q)
    assert light_sine(o.target, o.light_tip, o.trocar)[0] >= AUTO.separable_sin
    assert light_sine(o.tip, o.light_tip, o.trocar)[0] >= AUTO.separable_tip_sin
    assert allowed(o, TOY_TASK, AUTO) and score(o, o.tip, TOY_TASK, AUTO) >= 1.0
    # the first placement that scores: one step less did not
    prev = toy.obs(q - [0.0, 2.0, 0.0])
    assert score(prev, prev.tip, TOY_TASK, AUTO) < 1.0
    # bigger steps, fewer frames
    out3, q3, cmds3, _ = _walk(toy, replace(AUTO, step_deg=4.0))
    assert out3 == "found" and len(cmds3) < len(cmds) and all(_is_light_step(c, replace(AUTO, step_deg=4.0))
                                                              for c in cmds3)


@pytest.mark.parametrize("how", ["image", "joints"])
def test_the_walk_respects_allowed(how):
    """Placements 1–3 steps out along +azimuth are forbidden (by the image or the joints): a walk ends its leg at the
    first one and finds a placement the other way (across the cannula's line); ``walk_through_steps`` = 5 walks
    through them to the nearer one. Every placement it stops on is allowed."""
    toy = Toy(forbidden=lambda q: 0.0 < q[1] <= 6.0, how=how)
    assert not allowed(toy.obs(np.array([0.0, 2.0, 0.0])), TOY_TASK, AUTO)
    out, q, cmds, _ = _walk(toy, replace(AUTO, walk_through_steps=0))
    assert out == "found" and q[1] < 0.0 and allowed(toy.obs(q), TOY_TASK, AUTO)
    assert cmds[0].light == (0.0, 2.0, 0.0) and cmds[1].light == (0.0, -2.0, 0.0)  # one step out, back, other way
    out5, q5, cmds5, _ = _walk(toy, replace(AUTO, walk_through_steps=5))
    assert out5 == "found" and q5[1] > 6.0 and allowed(toy.obs(q5), TOY_TASK, AUTO)
    assert all(c.light == (0.0, 2.0, 0.0) for c in cmds5) and len(cmds5) < len(cmds)
    # a forbidden placement that scores is not taken
    every = Toy(forbidden=lambda q: True, how=how)
    out, q, _, _ = _walk(every, replace(AUTO, walk_through_steps=2, max_steps=40))
    assert out == "none" and np.allclose(q, 0.0)


def test_the_walk_goes_back_to_the_start_when_no_placement_scores_better():
    """Every way makes the light worse (the start is the best placement, yet below 1): each leg ends after its score
    fell 3 frames in a row, walking back before the next; a degenerate light's request tries all four ways twice
    (the second pass on separability alone), a first-frame request once. The probe ends where it started."""
    toy = Toy(lp0=(420.0, 226.0), az_px=(0.0, 0.0), pol_px=(0.0, 0.0), bump=3.0)
    o = toy.obs(np.zeros(3))
    assert score(o, o.tip, TOY_TASK, AUTO) < 1.0
    for start, passes in ((False, 2), (True, 1)):
        out, q, cmds, w = _walk(toy, start=start)
        assert out == "none" and np.allclose(q, 0.0) and all(_is_light_step(c, AUTO) for c in cmds)
        ways = {tuple(np.sign(c.light)) for c in cmds}
        assert ways == {(0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)}
        assert w.fallback is (passes == 2) and w.steps == len(cmds)
        # the first step (towards the line) walked back at once, then per way and pass: the leg's first placement,
        # 3 falling, 4 back
        assert cmds[:2] == [_step(0, 1), _step(0, -1)] and len(cmds) == 2 + passes * 4 * 2 * 4
    # a budget of max_steps frames: the walk stops there and still walks back
    far = Toy(az_px=(0.0, -0.5), pol_px=(0.0, 0.0))  # too slow to get anywhere in 10 frames
    out, q, cmds, w = _walk(far, replace(AUTO, max_steps=10))
    assert out == "none" and np.allclose(q, 0.0)
    assert cmds == [_step(0, 1)] * 10 + [_step(0, -1)] * 10 and w.steps == 20



@pytest.mark.parametrize("side, away", [
    (+1, True), (+1, False), (-1, True), (-1, False)])
def test_the_first_way_moves_the_light_tip_away_from_the_cannulas_line(side, away):
    """The first step is +azimuth; if it moved the light tip's image towards the cannula's line it is walked back and
    the walk goes the other way, else it goes on."""
    toy = Toy(lp0=(420.0, 256.0 + 6.0 * side), az_px=(0.0, 6.0 * side * (1.0 if away else -1.0)))
    out, q, cmds, _ = _walk(toy)
    assert out == "found"
    assert cmds[0].light == (0.0, 2.0, 0.0)
    if away:
        assert all(c.light == (0.0, 2.0, 0.0) for c in cmds)
    else:
        assert cmds[1].light == (0.0, -2.0, 0.0) and all(c.light == (0.0, -2.0, 0.0) for c in cmds[1:])
    o = toy.obs(q)
    assert (o.light_tip[1] - 256.0) * side > 0  # on its own side of the line, never across it


# --------------------------------------------------------------------------- the shared agent walks the light


@dataclass(frozen=True)
class _Mem:
    calls: int = 0


class _Core:
    """A core that steps ΔH; ``waits``: it descends blindly until a shadow shows (the paper before its first)."""

    name = "core"
    uses_esp = False
    moves_light = True

    def __init__(self, waits: bool = False):
        self.waits = waits

    def init_memory(self, task):
        return _Mem()

    def plan(self, obs, mem, cert):
        return mem, None

    def safety(self, mem, plan):
        return Safety()

    def act(self, obs, mem, plan, lim):
        return Command(d_azimuth_deg=0.5, phase="move"), replace(mem, calls=mem.calls + 1)

    def needs_shadow(self, mem, obs):
        return False

    def waits_for_shadow(self, mem):
        return self.waits and mem.calls == 0

    def never_needs_shadow(self, task):
        return False

    def commanded(self, mem, cmd):
        return mem


def _agent_walk(core, toy: Toy, task=TOY_TASK, frames: int = 200):
    """The shared agent on ``toy`` from its first frame: (commands, the light's joint offsets, last memory)."""
    ctl = RobustController(core, RobustConfig(temporal=TemporalConfig(smooth=False)))
    m = ctl.init_memory(task)
    q, cmds = np.zeros(3), []
    for _ in range(frames):
        cmd, m = ctl.decide(toy.obs(q), m)
        cmds.append(cmd)
        if cmd.abort or (cmd.phase == "move"):
            break
        if cmd.light is not None:
            q = q + np.asarray(cmd.light)
    return cmds, q, m


def test_the_agent_walks_a_degenerate_light_then_restarts_the_core():
    cmds, q, m = _agent_walk(_Core(), Toy())
    walk = [c for c in cmds if c.phase == "light_walk"]
    assert cmds[0].phase == "light_walk" and walk == cmds[:len(walk)] and all(_is_light_step(c, AUTO) for c in walk)
    assert cmds[len(walk)].phase == "hold"  # the placement found: the core starts afresh on the next frame
    assert cmds[-1].phase == "move" and m.light_moves == 1 and m.light_steps == len(walk) and m.calls == 1
    o = Toy().obs(q)
    assert score(o, o.tip, TOY_TASK, AUTO) >= 1.0 and allowed(o, TOY_TASK, AUTO)
    # light control off: a degenerate light is lost at once, the probe never moves
    ctl = RobustController(_Core(), RobustConfig(temporal=TemporalConfig(smooth=False),
                                                 light_control=replace(AUTO, mode="off")))
    cmd, _ = ctl.decide(Toy().obs(np.zeros(3)), ctl.init_memory(TOY_TASK))
    assert cmd.abort.startswith("degenerate light") and cmd.light is None


def test_the_agent_gives_up_when_the_walk_finds_nothing():
    toy = Toy(lp0=(420.0, 226.0), az_px=(0.0, 0.0), pol_px=(0.0, 0.0), bump=3.0)
    cmds, q, m = _agent_walk(_Core(), toy)
    assert cmds[-1].abort.startswith("degenerate light") and np.allclose(q, 0.0) and m.light_moves == 0
    assert all(_is_light_step(c, AUTO) for c in cmds[:-1]) and m.calls == 0


def test_a_first_frame_walk_restarts_a_core_that_waits_for_its_shadow():
    cmds, _, m = _agent_walk(_Core(waits=True), Toy())
    assert not cmds[-1].abort and m.light_moves == 1


# --------------------------------------------------------------------------- config


def test_config_validation():
    base = sample_scene(episode_rng(1926, 3), SceneConfig())
    with pytest.raises(ValueError, match="kind"):
        degenerate_scene(base, "sideways")
    for key, bad in (("step_deg", 0.0), ("start_room_px", -1.0), ("start_rim_px", -1.0), ("probe_clear_px", -1.0),
                     ("walk_through_steps", -1), ("max_steps", 0), ("mode", "sometimes")):
        with pytest.raises(LightControlConfigError, match=key):
            light_control_config_from({key: bad})
    with pytest.raises(LightControlConfigError, match="unknown light_control"):
        light_control_config_from({"stepdeg": 1.0})
    with pytest.raises(LightControlConfigError, match="start_shadow_sep_px"):  # removed with the truth-based walk
        light_control_config_from({"start_shadow_sep_px": 48.0})
    assert light_control_config_from({"mode": False}).mode == "off"  # YAML's bare off
    assert light_control_config_from(None) == LightControlConfig() and LightControlConfig().mode == "auto"
    ctl = make_payload(compose_config(["light_control=off"]))[0]["controller"]
    assert ctl["robust"]["light_control"]["mode"] == "off"


# --------------------------------------------------------------------------- the closed loop


def _light_frames(res):
    """The recorded frames that stepped the light probe."""
    return [s for s in res.trajectory if s.command.light is not None]


def _leading_walk(res) -> int:
    """How many recorded frames from the first stepped the light probe (and nothing else)."""
    n = 0
    while n < len(res.trajectory) and res.trajectory[n].command.light is not None:
        n += 1
    return n


def test_light_control_recovers_degenerate_episodes():
    ahead = [(k, s) for k, kind, s in degenerate_set(6) if kind == "ahead"][:3]
    ok = 0
    for k, scene in ahead:
        stopped = _run(["controller=servo", "light_control=off"], scene, k, 600, record=False)
        assert stopped.outcome == "lost" and stopped.reason.startswith("degenerate light") and stopped.steps == 0
        res = _run(["controller=servo"], scene, k, 600)
        assert res.outcome != "contact"
        assert res.extra["light_moves"] >= 1 and res.scene.light.position != scene.light.position
        frames = _light_frames(res)
        assert frames and all(_is_light_step(s.command, AUTO) for s in frames)
        assert res.extra["light_steps"] == len(frames)
        n = _leading_walk(res)
        assert n == len(frames)  # a first-frame request: the walk before any cannula motion ...
        assert len({s.joints for s in res.trajectory[:n + 1]}) == 1  # ... which keeps the cannula where it is
        ok += res.outcome == "success"
    assert ok >= 2


def test_a_walk_with_no_better_placement_leaves_the_light_where_it_was():
    k, _, scene = degenerate_set(1)[0]
    res = _run(["controller=servo", "controller.robust.light_control.max_steps=1"], scene, k, 600)
    assert res.outcome == "lost" and res.reason.startswith("degenerate light") and res.extra["light_moves"] == 0
    lights = [s.command.light for s in _light_frames(res)]
    assert lights == [(0.0, 2.0, 0.0), (0.0, -2.0, 0.0)]  # one step out, one back
    np.testing.assert_allclose(res.scene.light.position, scene.light.position, atol=1e-9)


def test_light_control_makes_room_before_the_first_move():
    # benchmark target 95: retinal, the light tip's image 45 px (at 1024) from it by the view's rim
    k = 95
    scene = sample_scene(episode_rng(1926, k), SceneConfig())
    m = hand_marks(scene)
    size = scene.camera.size
    assert approach_room(m.target, m.light_tip, size, AUTO) < AUTO.start_room_px * g.px_scale(size)
    res = _run(["controller=servo"], scene, k, 600)
    n = _leading_walk(res)
    assert n >= 1 and n == len(_light_frames(res)) and res.extra["light_moves"] == 1
    assert [s.command.phase for s in res.trajectory[n:n + 2]] == ["hold", "probe"]  # the core restarted
    m2 = hand_marks(res.scene)
    assert approach_room(m2.target, m2.light_tip, size, AUTO) >= AUTO.start_room_px * g.px_scale(size)
    tip = g.project(scene.camera, scene.tip)
    assert separability(tip, m2.target, m2.light_tip, m2.trocar, AUTO.separable_tip_sin, AUTO.separable_sin) >= 1.0
    assert probe_image_distance(m2.target, m2.light_tip, m2.light_trocar) >= AUTO.probe_clear_px * g.px_scale(size)
    assert CRAMPED not in res.reason
    off = _run(["controller=servo", "light_control=off"], scene, k, 3)
    assert off.trajectory[0].command.phase == "probe" and off.extra["light_moves"] == 0
    assert off.scene.light == scene.light
    # no walk gets there in one light frame: back to the start, and the episode goes on
    res = _run(["controller=servo", "controller.robust.light_control.max_steps=1"], scene, k, 3)
    assert [s.command.phase for s in res.trajectory[:4]] == ["light_walk", "light_walk", "hold", "probe"]
    np.testing.assert_allclose(res.scene.light.position, scene.light.position, atol=1e-9)
    assert res.extra["light_moves"] == 0 and CRAMPED not in res.reason


def test_light_control_moves_a_floating_targets_shadow_off_the_rim():
    # benchmark 176: floating, its shadow 27.5 px (at 1024) inside the view's rim, where the net misses the cannula
    # shadow's cap; retinal 441 by the rim (its target there): the light cannot help, it stays
    scene = sample_scene(episode_rng(1926, 176), SceneConfig())
    size = scene.camera.size
    assert shadow_rim_room(hand_marks(scene).target_shadow, size, AUTO) < AUTO.start_rim_px * g.px_scale(size)
    res = _run(["controller=servo"], scene, 176, 100)  # (the light's budget: 100 frames)
    assert res.trajectory[0].command.phase == "light_walk" and res.extra["light_moves"] == 1
    m2 = hand_marks(res.scene)
    assert shadow_rim_room(m2.target_shadow, size, AUTO) >= AUTO.start_rim_px * g.px_scale(size)
    res = _run(["controller=servo", "controller.robust.light_control.start_rim_px=0"], scene, 176, 3)
    assert res.trajectory[0].command.phase == "probe" and res.scene.light == scene.light
    retinal = sample_scene(episode_rng(1926, 441), SceneConfig())
    assert shadow_rim_room(hand_marks(retinal).target, size, AUTO) < AUTO.start_rim_px * g.px_scale(size)
    res = _run(["controller=servo"], retinal, 441, 3)
    assert res.trajectory[0].command.phase == "probe" and res.scene.light == retinal.light


def test_light_control_never_moves_a_calibrated_light():
    k, kind, scene = degenerate_set(1)[0]
    res = _run(["controller=metric"], scene, k, 300)
    assert res.extra["light_moves"] == 0 and res.scene.light == scene.light
    assert not _light_frames(res)
