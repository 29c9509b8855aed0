"""The environment boundary EyeLS/Landing-v0: the Gymnasium contract, determinism, vectorisation, outcomes."""

from __future__ import annotations

from dataclasses import fields

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import eyels  # noqa: F401  (registers EyeLS/Landing-v0)
from eyels.contracts import HandMarks, TargetKind, TaskSpec
from eyels.sim.env import EnvConfig, EnvConfigError, EyeEnv
from eyels.sim.marks import hand_marks

SMALL = {"scene": {"image_size": 128}}


def test_check_env_passes():
    env = gym.make("EyeLS/Landing-v0", render_mode="rgb_array", **SMALL)
    check_env(env.unwrapped)
    env.close()


def test_make_vec_steps_four_envs():
    envs = gym.make_vec("EyeLS/Landing-v0", num_envs=4, vectorization_mode="sync", **SMALL)
    obs, info = envs.reset(seed=3)
    assert obs["frame"].shape == (4, 128, 128, 3) and obs["joints"].shape == (4, 3)
    assert len({tuple(j) for j in obs["joints"].round(6)}) == 4  # four different episodes
    for _ in range(3):
        obs, reward, terminated, truncated, info = envs.step(envs.action_space.sample())
    assert reward.shape == (4,) and obs["marks"]["target"].shape == (4, 2)
    envs.close()


def test_reset_is_deterministic_per_seed_and_episode():
    env = EyeEnv(EnvConfig(frames=False))
    a, ia = env.reset(seed=5, options={"episode": 2})
    b, ib = env.reset(seed=5, options={"episode": 2})
    c, _ = env.reset(seed=5, options={"episode": 3})
    np.testing.assert_array_equal(a["joints"], b["joints"])
    assert not np.array_equal(a["marks"]["target"], c["marks"]["target"])
    assert isinstance(ia["task"], TaskSpec) and ia["task"].kind in (TargetKind.FLOATING, TargetKind.RETINAL)
    d, _ = env.reset(options={"benchmark": True, "episode": 0})  # the benchmark's scene 0, whatever the seed
    e, _ = EyeEnv(EnvConfig(frames=False)).reset(seed=99, options={"benchmark": True, "episode": 0})
    np.testing.assert_array_equal(d["marks"]["target"], e["marks"]["target"])


def test_the_observation_carries_no_3d_truth():
    """Joint readings and hand marks (image points, px) only: no 3-D position of the scene crosses the boundary."""
    env = EyeEnv(EnvConfig(frames=False))
    obs, info = env.reset(seed=0)
    assert set(obs) == {"joints", "light_joints", "marks"}
    # the marks are the surgeon's: every HandMarks field (the light probe's trocar too), each one image point
    assert set(obs["marks"]) == {f.name for f in fields(HandMarks)}
    assert all(v.shape == (2,) for v in obs["marks"].values())
    m = hand_marks(env.truth())
    for k, v in obs["marks"].items():
        np.testing.assert_allclose(v, getattr(m, k))  # the projections, px of the frame
    # the joint readings are the two robots' own (r mm, azimuth deg, polar deg), not positions
    np.testing.assert_allclose(obs["joints"], env._robot.joints())
    assert obs["joints"].shape == obs["light_joints"].shape == (3,)
    # no value of the observation is (or contains) a 3-D point of the scene
    sc = env.truth()
    points = [np.asarray(p, float) for p in (sc.tip, sc.target.xyz, sc.L, sc.rcm, sc.light.trocar)]
    values = [obs["joints"], obs["light_joints"], *obs["marks"].values()]
    for v in values:
        for p in points:
            assert not np.isin(np.round(p, 6), np.round(v, 6)).any(), (v, p)
    assert set(info) == {"task", "episode_index", "seed"}
    assert isinstance(info["task"], TaskSpec)
    # the task states the kind, the view and the robots' registration (a relative offset, not a scene point)
    assert not any(np.allclose(info["task"].light_trocar_mm, p) for p in points)


def test_contact_terminates_with_a_penalty_and_the_metrics():
    env = EyeEnv(EnvConfig(frames=False, max_steps=None))
    env.reset(seed=1)
    for _ in range(400):  # straight down and in: the tip reaches the retina
        obs, reward, terminated, truncated, info = env.step(np.array([0.2, 0.0, 1.0]))
        if terminated:
            break
    assert terminated and not truncated and info["outcome"] == "contact"
    assert reward < -5.0 and info["episode"]["metrics"]["min_clearance"] <= 0.0
    with pytest.raises(gym.error.ResetNeeded):
        env.step(np.zeros(3))


def test_truncation_success_and_declare():
    env = EyeEnv(EnvConfig(frames=False, max_steps=3))
    env.reset(seed=0)
    for _ in range(3):
        obs, reward, terminated, truncated, info = env.step(np.zeros(3))
    assert truncated and info["outcome"] == "stuck" and info["episode"]["steps"] == 3
    env = EyeEnv(EnvConfig(frames=False, success_radius_mm=24.0))  # any tip in the eye is "at the goal"
    env.reset(seed=0)
    _, reward, terminated, _, info = env.step(np.zeros(3))
    assert terminated and info["outcome"] == "success" and reward >= 1.0
    env = EyeEnv(EnvConfig(frames=False, success_radius_mm=0.0))
    env.reset(seed=0)
    end = env.declare("lost", "gave up")
    assert end["outcome"] == "lost" and end["reason"] == "gave up" and env.done
    with pytest.raises(ValueError, match="outcome"):
        EyeEnv(EnvConfig(frames=False)).declare("won")


def test_the_light_probe_has_its_own_joints_and_moving_it_retakes_the_marks():
    env = EyeEnv(EnvConfig(frames=False, light_probe=True))
    assert env.action_space.shape == (6,)
    obs0, _ = env.reset(seed=2)
    obs1, *_ = env.step(np.array([0.0, 0.0, 0.0, 0.0, 2.0, 0.0]))  # the light probe: +2° azimuth about its trocar
    assert obs1["light_joints"][1] == pytest.approx(obs0["light_joints"][1] + 2.0)
    np.testing.assert_array_equal(obs1["joints"], obs0["joints"])  # the cannula did not move
    assert not np.allclose(obs1["marks"]["light_tip"], obs0["marks"]["light_tip"])
    np.testing.assert_array_equal(obs1["marks"]["target"], obs0["marks"]["target"])


def test_bad_settings_and_actions_fail_by_name():
    with pytest.raises(EnvConfigError, match="env.mark_error_px"):
        EyeEnv(EnvConfig(mark_error_px=-1.0))
    with pytest.raises(EnvConfigError, match="render_mode"):
        EyeEnv(render_mode="human")
    env = EyeEnv(EnvConfig(frames=False))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="non-finite"):
        env.step(np.array([np.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="entries"):
        env.step(np.zeros(4))
    _, _, _, _, info = env.step(np.array([100.0, 0.0, 0.0]))
    assert info["clipped"]


def test_a_scripted_policy_lands_on_the_goal_with_the_truth():
    """The README's scripted policy: steer the tip straight at the goal with the privileged truth (an oracle
    policy): it lands, so the reward and success test are wired to the goal."""
    from eyels.control.rcm import joint_step, tip_offset

    env = EyeEnv(EnvConfig(frames=False, success_radius_mm=0.02))
    obs, info = env.reset(seed=4)
    for _ in range(200):
        sc = env.unwrapped.truth()
        goal = np.asarray(sc.target.xyz) + ([0, 0, 0.1] if sc.target.kind == "retinal" else 0.0)
        dv = goal - sc.tip
        dv *= min(1.0, 0.3 / np.linalg.norm(dv))
        dr, dp, dh = joint_step(tuple(obs["joints"]), dv)
        obs, reward, terminated, truncated, info = env.step(np.array([dr, dh, dp]))
        if terminated or truncated:
            break
    assert info["outcome"] == "success"
    assert np.allclose(tip_offset(tuple(obs["joints"])) + np.asarray(env.truth().rcm), env.truth().tip)
