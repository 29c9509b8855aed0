"""Servo under perturbed perception: dropped frames hold (no blind motion), noisy keypoints never touch."""

from __future__ import annotations

import pytest

from eyels.control.registry import make_controller
from eyels.perception.noisy import NoisyPerception, NoisyPerceptionError
from eyels.runner import run_scene
from eyels.scene import BENCHMARK_SEED, SceneConfig, episode_rng, sample_scene
from eyels.sim.oracle import OraclePerception


def _scene(k):
    return sample_scene(episode_rng(BENCHMARK_SEED, k), SceneConfig())


def _noisy(noise_px: float = 0.0, drop: float = 0.0) -> NoisyPerception:
    return NoisyPerception(OraclePerception(), noise_px=noise_px, drop_prob=drop)


def test_noisy_perception_validates():
    with pytest.raises(NoisyPerceptionError, match="noise_px"):
        _noisy(noise_px=-1.0)


def test_dropped_frames_cost_holds_not_contact():
    ctrl = make_controller({"name": "servo"})
    for k in (0, 1, 2, 3):
        res = run_scene(_scene(k), ctrl, _noisy(0.0, 0.1), max_steps=400, seed=k)
        assert res.outcome == "success", res.reason
        assert res.metrics["min_clearance"] > 0.0
        assert res.extra["hold_steps"] > 0  # the dropped frames were waited out


def test_noisy_keypoints_keep_clear_of_the_retina():
    """1 px keypoint noise: the servo measures it (no option says so) and lands every target clear of the retina."""
    ctrl = make_controller({"name": "servo"})
    for k in range(6):
        res = run_scene(_scene(k), ctrl, _noisy(1.0, 0.0), max_steps=400, seed=k)
        assert res.outcome == "success", (k, res.reason)
        assert res.metrics["min_clearance"] > 0.05
        assert 0.6 < res.memory.sigma < 1.5  # the measured keypoint σ (px)
        if res.kind == "floating":
            assert abs(res.metrics["dz"]) < 0.2
        else:
            assert 0.05 < res.metrics["clearance"] < 0.6
