"""Servo under perturbed perception: dropped frames hold (no blind motion), noisy keypoints never touch."""

from __future__ import annotations

import numpy as np
import pytest

from eyels.closed_loop import EpisodeConfig, run_episode
from eyels.control import make_controller
from eyels.control.noise_eval import NoisyPerception
from eyels.robot import RobotConfig
from eyels.scene import BENCHMARK_SEED, SceneConfig, episode_rng, sample_scene


def _scene(k):
    return sample_scene(episode_rng(BENCHMARK_SEED, k), SceneConfig())


def test_noisy_perception_validates_and_drops_frames():
    with pytest.raises(ValueError, match="noise_px"):
        NoisyPerception(noise_px=-1.0)
    p = NoisyPerception(noise_px=0.0, drop=0.999)
    rng = np.random.default_rng(0)
    s = _scene(0)
    p.reset(s, rng)
    obs = p.observe(s, rng)
    assert obs.tip is None and obs.shadow_tip is None and obs.target is not None


def test_dropped_frames_cost_holds_not_contact():
    ctrl = make_controller({"name": "servo"})
    for k in (0, 1, 2, 3):
        res = run_episode(_scene(k), ctrl, NoisyPerception(0.0, 0.1), EpisodeConfig(400, RobotConfig()),
                          np.random.default_rng(k))
        assert res.outcome == "success", res.reason
        assert res.metrics["min_clearance"] > 0.0
        assert res.extra["hold_steps"] > 0  # the dropped frames were waited out


def test_noisy_keypoints_keep_clear_of_the_retina():
    ctrl = make_controller({"name": "servo", "noise_px": 2.0, "filter_gain": 0.4})
    outcomes = []
    for k in range(6):
        res = run_episode(_scene(k), ctrl, NoisyPerception(1.0, 0.0), EpisodeConfig(400, RobotConfig()),
                          np.random.default_rng(k))
        assert res.outcome != "contact" and res.metrics["min_clearance"] > 0.0
        outcomes.append(res.outcome)
    assert outcomes.count("success") >= 5
