"""The light probe as an RCM instrument, separability, light_control=auto on degenerate scenes."""

from dataclasses import replace

import numpy as np
import pytest

from eyels import geometry as g
from eyels.closed_loop import compose_config
from eyels.control.light import (LightControlConfig, LightControlConfigError, approach_room, light_control_config_from,
                                 light_sine, probe_image_distance, separability, shadow_rim_room, shadow_separation)
from eyels.light_oracle import make_room, reposition
from eyels.runner import EpisodeOptions, _Worker, make_payload, run_episode
from eyels.sim.light_probe import aim_point, degenerate_scene, degenerate_set, light_joints
from eyels.sim.marks import hand_marks
from eyels.scene import SceneConfig, episode_rng, sample_scene

AUTO = LightControlConfig(mode="auto")


def _run(overrides, scene, k: int, max_steps: int, record: bool = False):
    """Benchmark scene k (or a variant ``scene``) in the closed loop of ``overrides``."""
    payload, _ = make_payload(compose_config(overrides))
    w = _Worker(payload)
    return run_episode(w.env, w.controller, w.perception, EpisodeOptions(max_steps, record=record), episode=k,
                       seed=1926, scene=scene)


def test_light_sine():
    trocar = np.array([0.0, 0.0])
    s, c = light_sine((10.0, 0.0), (20.0, 0.0), trocar)  # light ahead on the line: shadow falls back under it
    assert s == pytest.approx(0.0) and c == pytest.approx(1.0)
    s, c = light_sine((10.0, 0.0), (10.0, 10.0), trocar)
    assert s == pytest.approx(1.0) and c == pytest.approx(0.0)
    s, c = light_sine((10.0, 0.0), (-10.0, 0.0), trocar)  # behind the trocar: along the line, shadow ahead
    assert s == pytest.approx(0.0) and c == pytest.approx(-1.0)


def test_degenerate_scenes_are_degenerate_and_reposition_separates_them():
    moved = 0
    for k, kind, scene in degenerate_set(6):
        m = hand_marks(scene)
        tip = g.project(scene.camera, scene.tip)
        assert light_sine(m.target, m.light_tip, m.trocar)[0] < 0.25, (k, kind)  # the detector's min_sin
        move = reposition(scene, tip, AUTO)
        if move is None:
            continue
        moved += 1
        new = move.scene
        L = np.asarray(new.light.position)
        assert new.light.trocar == scene.light.trocar  # pivots about its own trocar
        assert np.linalg.norm(L) <= new.eye_radius - AUTO.margin_mm
        assert np.allclose(aim_point(new.light), aim_point(scene.light), atol=1e-6)  # beam still on its retina point
        m2 = hand_marks(new)
        assert separability(tip, m2.target, m2.light_tip, m2.trocar, AUTO.separable_tip_sin, AUTO.separable_sin) >= 1.0
        assert move.steps >= 1 and move.after > move.before
        assert light_joints(new.light).r_mm == pytest.approx(light_joints(scene.light).r_mm)
    assert moved >= 5


def test_a_normal_scene_needs_no_move():
    scene = sample_scene(episode_rng(1926, 0), SceneConfig())
    tip = g.project(scene.camera, scene.tip)
    move = reposition(scene, tip, AUTO)
    assert move is not None and move.steps == 0 and move.scene is scene


def test_approach_room():
    cfg = LightControlConfig(fov_margin_px=0.0, fov_radius_frac=1.0)  # the view: radius 256 about 255.5 at 512 px
    c = 255.5
    assert approach_room((c, c), (c + 40.0, c), 512, cfg) == pytest.approx(40.0)  # the light tip comes first
    assert approach_room((c, c - 236.0), (c, c - 300.0), 512, cfg) == pytest.approx(20.0)  # the rim comes first
    assert approach_room((c, c), (c, c), 512, cfg) == 0.0


def test_reposition_leaves_room_towards_the_light():
    # benchmark target 370: retinal, 12 px inside the view's rim, the light tip's image just beyond it. Moved
    # for separability alone the light lands 11 px from the target, where the tip cannot acquire its ray
    scene = sample_scene(episode_rng(1926, 370), SceneConfig())
    tip = g.project(scene.camera, scene.tip)
    need = AUTO.approach_room_px * g.px_scale(scene.camera.size)

    def room(move):
        m = hand_marks(move.scene)
        return approach_room(m.target, m.light_tip, scene.camera.size, AUTO)

    assert room(reposition(scene, tip, LightControlConfig(mode="auto", approach_room_px=0.0))) < need
    assert room(reposition(scene, tip, AUTO)) >= need


def _benchmark_start(k: int):
    """Benchmark scene ``k`` at its start: (scene, cannula tip's image px, frame size, hand marks)."""
    scene = sample_scene(episode_rng(1926, k), SceneConfig())
    return scene, g.project(scene.camera, scene.tip), scene.camera.size, hand_marks(scene)


def test_make_room_walks_the_light_for_start_room_px():
    # benchmark target 95: retinal, the light tip's image on the view's top rim 45 px (at 1024) from it
    scene, tip, size, m = _benchmark_start(95)
    cfg = LightControlConfig(mode="auto", start_room_px=100.0)
    assert approach_room(m.target, m.light_tip, size, cfg) < 100.0 * g.px_scale(size)
    move = make_room(scene, tip, cfg)
    assert move is not None and move.steps >= 1
    m2 = hand_marks(move.scene)
    assert approach_room(m2.target, m2.light_tip, size, cfg) >= 100.0 * g.px_scale(size)
    assert separability(tip, m2.target, m2.light_tip, m2.trocar, cfg.separable_tip_sin, cfg.separable_sin) >= 1.0
    assert make_room(scene, tip, LightControlConfig(mode="auto")) is None  # start_room_px = 0: never
    assert make_room(scene, tip, LightControlConfig(mode="auto", start_room_px=100.0, max_steps=1)) is None
    with pytest.raises(LightControlConfigError, match="start_room_px"):
        light_control_config_from({"start_room_px": -1.0})


def test_make_room_walks_the_light_for_start_shadow_sep_px():
    # benchmark target 357: floating, its image 8 px (at 512) from its shadow's, within the cannula tip's radius
    scene, tip, size, m = _benchmark_start(357)
    want = 48.0 * g.px_scale(size)
    assert shadow_separation(m.target, m.target_shadow, size) < 10.0
    assert shadow_separation(m.target, m.target, size) is None  # a retinal target: its marks coincide
    cfg = LightControlConfig(mode="auto", start_shadow_sep_px=48.0)
    move = make_room(scene, tip, cfg)
    assert move is not None and move.steps >= 1
    m2 = hand_marks(move.scene)
    assert shadow_separation(m2.target, m2.target_shadow, size) >= want
    assert separability(tip, m2.target, m2.light_tip, m2.trocar, cfg.separable_tip_sin, cfg.separable_sin) >= 1.0
    # the approach room alone (start_room_px) does not ask for this light: it stays
    room = make_room(scene, tip, LightControlConfig(mode="auto", start_room_px=100.0))
    assert room is not None and room.steps == 0 and room.scene.light == scene.light
    with pytest.raises(LightControlConfigError, match="start_shadow_sep_px"):
        light_control_config_from({"start_shadow_sep_px": -1.0})


def test_make_room_walks_the_light_for_start_rim_px():
    # benchmark target 176: floating, its shadow 27.5 px (at 1024) inside the view's rim, where the net misses the
    # cannula shadow's cap (the episode was stuck)
    scene, tip, size, m = _benchmark_start(176)
    cfg = LightControlConfig(mode="auto", start_rim_px=50.0)
    assert shadow_rim_room(m.target, m.target_shadow, size, cfg) < 15.0  # px at 512
    assert shadow_rim_room(m.target, m.target, size, cfg) is None  # a retinal target: the light cannot move it
    c = (size - 1) / 2.0
    assert shadow_rim_room(m.target, (c + 10.0, c), size, cfg) == pytest.approx(0.95 * size / 2.0 - 10.0)
    assert make_room(scene, tip, cfg) is None  # its first four steps' placements are forbidden: no walk gets there
    move = make_room(scene, tip, replace(cfg, walk_through_steps=5))  # ... unless it walks through them
    assert move is not None and move.steps >= 5
    m2 = hand_marks(move.scene)
    assert shadow_rim_room(m2.target, m2.target_shadow, size, cfg) >= 50.0 * g.px_scale(size)
    assert separability(tip, m2.target, m2.light_tip, m2.trocar, cfg.separable_tip_sin, cfg.separable_sin) >= 1.0
    assert make_room(scene, tip, LightControlConfig(mode="auto")) is None  # no start option: no walk
    with pytest.raises(LightControlConfigError, match="start_rim_px"):
        light_control_config_from({"start_rim_px": -1.0})


def test_the_first_frame_asks_for_a_light_move_for_a_target_on_its_shadow():
    # benchmark 357 (above) with start_shadow_sep_px: a light move before the first move, and the episode goes on;
    # a retinal target (benchmark 95) is never asked for one by this option
    from eyels.control.robust import CRAMPED

    def first(k, overrides):
        scene = sample_scene(episode_rng(1926, k), SceneConfig())
        res = _run(["controller=servo", "light_control=auto", *overrides], scene, k, 3, record=True)
        return scene, res, res.trajectory[0].command

    scene, res, cmd = first(357, ["controller.robust.light_control.start_shadow_sep_px=48"])
    assert cmd.abort.startswith(CRAMPED) and "target's shadow" in cmd.abort and cmd.phase == "light_move"
    assert res.extra["light_moves"] == 1 and res.scene.light != scene.light
    scene, res, cmd = first(357, [])
    assert not cmd.abort and res.scene.light == scene.light
    scene, res, cmd = first(95, ["controller.robust.light_control.start_shadow_sep_px=48"])
    assert not cmd.abort and res.scene.light == scene.light
    # start_rim_px: benchmark 176's shadow by the rim asks for one; retinal 441 by the rim (its target there) does not
    scene, res, cmd = first(176, ["controller.robust.light_control.start_rim_px=50",
                                  "controller.robust.light_control.walk_through_steps=5"])
    assert cmd.abort.startswith(CRAMPED) and "rim" in cmd.abort and res.extra["light_moves"] == 1
    scene, res, cmd = first(441, ["controller.robust.light_control.start_rim_px=50"])
    assert not cmd.abort and res.scene.light == scene.light


def _episode(overrides, scene, k):
    return _run(["controller=servo"] + overrides, scene, k, 600)


def test_light_control_recovers_degenerate_episodes():
    ahead = [(k, s) for k, kind, s in degenerate_set(6) if kind == "ahead"][:3]
    ok = 0
    for k, scene in ahead:
        stopped = _episode(["robust=on"], scene, k)
        assert stopped.outcome == "lost" and stopped.reason.startswith("degenerate light") and stopped.steps == 0
        res = _episode(["light_control=auto"], scene, k)
        assert res.outcome != "contact"
        assert res.extra["light_moves"] >= 1
        assert res.scene.light.position != scene.light.position
        ok += res.outcome == "success"
    assert ok >= 2


def test_light_control_makes_room_before_the_first_move():
    # benchmark target 95 (above): with start_room_px the first frame asks for a light move and the episode goes on
    from eyels.control.robust import CRAMPED

    scene = sample_scene(episode_rng(1926, 95), SceneConfig())

    def first(overrides):
        res = _run(["controller=servo", "light_control=auto", *overrides], scene, 95, 3, record=True)
        return res, res.trajectory[0].command

    res, cmd = first(["controller.robust.light_control.start_room_px=100"])
    assert cmd.abort.startswith(CRAMPED) and cmd.phase == "light_move"
    assert res.extra["light_moves"] == 1 and res.scene.light != scene.light and CRAMPED not in res.reason
    assert res.trajectory[1].command.phase == "probe"  # the restarted controller's first move
    res, cmd = first([])  # off by default: the light stays
    assert not cmd.abort and res.extra["light_moves"] == 0 and res.scene.light == scene.light
    # no walk gets there (one light frame): the light stays, and the episode goes on where it was
    res, cmd = first(["controller.robust.light_control.start_room_px=100", "controller.robust.light_control.max_steps=1"])
    assert cmd.abort.startswith(CRAMPED) and res.scene.light == scene.light and res.extra["light_moves"] == 0
    assert res.trajectory[1].command.phase == "probe" and CRAMPED not in res.reason


def test_degenerate_scene_and_config_validation():
    base = sample_scene(episode_rng(1926, 3), SceneConfig())
    with pytest.raises(ValueError, match="kind"):
        degenerate_scene(base, "sideways")
    with pytest.raises(LightControlConfigError, match="step_deg"):
        light_control_config_from({"step_deg": 0.0})
    with pytest.raises(LightControlConfigError, match="unknown light_control"):
        light_control_config_from({"stepdeg": 1.0})
    assert light_control_config_from({"mode": False}).mode == "off"  # YAML's bare off


def test_light_control_never_moves_a_calibrated_light():
    k, kind, scene = degenerate_set(1)[0]
    res = _run(["controller=metric", "light_control=auto"], scene, k, 300)
    assert res.extra["light_moves"] == 0 and res.scene.light == scene.light


def test_probe_image_distance():
    assert probe_image_distance((5.0, 3.0), (10.0, 0.0), (0.0, 0.0)) == pytest.approx(3.0)  # beside the shaft
    assert probe_image_distance((13.0, 4.0), (10.0, 0.0), (0.0, 0.0)) == pytest.approx(5.0)  # past the tip
    assert probe_image_distance((-3.0, 4.0), (10.0, 0.0), (0.0, 0.0)) == pytest.approx(5.0)  # behind the trocar
    assert probe_image_distance((1.0, 1.0), (0.0, 0.0), (0.0, 0.0)) == pytest.approx(2 ** 0.5)  # a point probe


def test_the_light_walks_keep_the_probe_off_the_target_with_probe_clear_px():
    # benchmark target 393 (retinal, by the view's top rim): the walk for approach room puts the light probe's image
    # 25 px (at 512) from the target, where it later cuts the cannula and its shadow in two
    scene, tip, size, _ = _benchmark_start(393)

    def probe_px(move):
        m = hand_marks(move.scene)
        return probe_image_distance(m.target, m.light_tip, g.project(scene.camera, np.asarray(scene.light.trocar)))

    base = LightControlConfig(mode="auto", start_room_px=100.0, walk_through_steps=5)
    need = 60.0 * g.px_scale(size)
    loose, clear = make_room(scene, tip, base), make_room(scene, tip, replace(base, probe_clear_px=60.0))
    assert loose is not None and probe_px(loose) < need
    assert clear is not None and probe_px(clear) >= need
    m2 = hand_marks(clear.scene)
    assert approach_room(m2.target, m2.light_tip, size, base) >= 100.0 * g.px_scale(size)
    with pytest.raises(LightControlConfigError, match="probe_clear_px"):
        light_control_config_from({"probe_clear_px": -1.0})
