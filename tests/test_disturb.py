"""World disturbances (``disturb=``): eye motion, the light probe drifting or moved, corrupted frames — what each does
to the observation, and that the closed loop stays off the retina under them."""

from __future__ import annotations

import numpy as np
import pytest

from eyels.sim.disturb import DisturbConfig, DisturbConfigError, corrupt, disturb_config_from, shift_image
from eyels.sim.env import EnvConfig, EyeEnv
from eyels.sim.oracle import OraclePerception
from eyels.scene import SceneConfig

ZERO = np.zeros(3)


def _env(frames=False, **d) -> EyeEnv:
    return EyeEnv(EnvConfig(scene=SceneConfig(image_size=128), frames=frames, disturb=DisturbConfig(**d)))


def _oracle(env):
    op = OraclePerception()
    op.bind(env)
    op.reset()
    return op


def test_bad_settings_fail_by_name():
    with pytest.raises(DisturbConfigError, match="disturb.eye_amp_mm"):
        disturb_config_from({"eye_amp_mm": -1})
    with pytest.raises(DisturbConfigError, match="disturb.jump_min_step"):
        disturb_config_from({"jump_min_step": 50, "jump_max_step": 10})
    with pytest.raises(DisturbConfigError, match="no_such"):
        disturb_config_from({"no_such": 1})


def test_an_eye_jump_shifts_every_keypoint_and_leaves_the_marks():
    env = _env(eye_jump_mm=0.3, jump_min_step=3, jump_max_step=3)
    calm = _env()
    obs, _ = env.reset(seed=1, options={"episode": 0})
    calm.reset(seed=1, options={"episode": 0})
    op, op0 = _oracle(env), _oracle(calm)
    for step in range(1, 5):
        obs, *_ = env.step(ZERO)
        calm.step(ZERO)
        a = op.observe(None, None, env.marks)
        b = op0.observe(None, None, calm.marks)
        shift = np.asarray(env.eye_shift_px)
        assert (np.linalg.norm(shift) > 0) == (step >= 3)
        np.testing.assert_allclose(a.tip - b.tip, shift, atol=1e-9)
        np.testing.assert_array_equal(a.target, b.target)  # the marks do not move with the eye
    k = env._scene.camera.focal_px / env._scene.camera.z_mm
    assert np.linalg.norm(env.eye_shift_px) == pytest.approx(0.3 * k)


def test_the_eyes_sway_and_frames_shift_with_it():
    env, calm = _env(True, eye_amp_mm=0.2), _env(True)
    env.reset(seed=2, options={"episode": 1})
    calm.reset(seed=2, options={"episode": 1})
    for _ in range(3):
        o, *_ = env.step(ZERO)
        c, *_ = calm.step(ZERO)
    dx, dy = env.eye_shift_px
    assert abs(dx) + abs(dy) > 0.5
    np.testing.assert_array_equal(o["frame"], shift_image(c["frame"], dx, dy))


def test_light_drift_moves_the_light_unseen_and_a_light_jump_is_marked_again():
    env = _env(light_drift_deg=0.1)
    obs0, _ = env.reset(seed=3, options={"episode": 0})
    L0 = env.truth().light.position
    for _ in range(5):
        obs, *_ = env.step(ZERO)
    assert np.linalg.norm(np.subtract(env.truth().light.position, L0)) > 0.01
    np.testing.assert_array_equal(obs["light_joints"], obs0["light_joints"])
    np.testing.assert_array_equal(obs["marks"]["target_shadow"], obs0["marks"]["target_shadow"])
    env = _env(light_jump_deg=5.0, jump_min_step=2, jump_max_step=2)
    obs0, _ = env.reset(seed=3, options={"episode": 0})
    obs1, *_ = env.step(ZERO)
    obs2, *_ = env.step(ZERO)
    np.testing.assert_array_equal(obs1["light_joints"], obs0["light_joints"])
    assert np.abs(obs2["light_joints"] - obs0["light_joints"]).max() > 1.0
    assert not np.array_equal(obs2["marks"]["light_tip"], obs0["marks"]["light_tip"])


@pytest.mark.parametrize("kind", ["black", "saturated", "blur", "torn"])
def test_corrupted_frames(kind):
    rng = np.random.default_rng(0)
    img = rng.integers(0, 200, (64, 64, 3), dtype=np.uint8)
    prev = rng.integers(0, 200, (64, 64, 3), dtype=np.uint8)
    out = corrupt(img, kind, prev)
    assert out.shape == img.shape and out.dtype == np.uint8 and not np.array_equal(out, img)
    if kind == "black":
        assert out.max() == 0
    if kind == "torn":
        np.testing.assert_array_equal(out[32:], prev[32:])
        np.testing.assert_array_equal(out[:32], img[:32])


def test_every_frame_corrupted_at_probability_one_and_none_at_zero():
    env = _env(True, frame_fault_prob=1.0)
    calm = _env(True)
    env.reset(seed=4, options={"episode": 0})
    calm.reset(seed=4, options={"episode": 0})
    for _ in range(4):
        o, *_ = env.step(ZERO)
        c, *_ = calm.step(ZERO)
        assert not np.array_equal(o["frame"], c["frame"])
    np.testing.assert_array_equal(env.render() if env.render_mode else env._frame.image, c["frame"])


def _run(k: int, *overrides):
    from eyels.closed_loop import compose_config
    from eyels.runner import make_payload, rerun_episode

    payload, _ = make_payload(compose_config(["perception=oracle", "controller=servo", "eval.num_targets=100",
                                              "eval.seed=5", "eval.benchmark=false", *overrides]))
    return rerun_episode(payload, k, record=False)


def test_the_light_moved_late_in_an_approach_restarts_the_core_without_touching():
    """The light probe moved by 5° at step 33 of 35, the tip 0.13 mm above the retina: the marks taken again, the
    core starts afresh (what it learned of the old light is void) but the shield keeps its certified height, so the
    restarted probes do not descend blind; it lands."""
    r = _run(8, "disturb.light_jump_deg=5")
    assert r.outcome == "success", r.reason
    assert r.metrics["min_clearance"] > 0.03


@pytest.mark.parametrize("k", [3, 11])
def test_an_eye_jump_mid_approach_ends_without_contact(k):
    r = _run(k, "disturb.eye_jump_mm=0.3")
    assert r.outcome in ("success", "lost"), r.reason
    assert r.metrics["min_clearance"] > 0.03
