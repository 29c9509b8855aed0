"""NoisyPerception: seeded keypoint noise, dropped frames, config plumbing."""

import numpy as np
import pytest

from eyels.closed_loop import compose_config
from eyels.perception.noisy import NoisyPerception, NoisyPerceptionError, split_noise, wrap_from_config
from eyels.runner import build_perception, make_payload
from eyels.scene import SceneConfig, episode_rng, sample_scene
from eyels.sim.oracle import OraclePerception, observe_scene
from helpers import task_of


class _Fixed:
    """A perception that reports the oracle's view of one scene."""

    def __init__(self, scene):
        self.obs = observe_scene(scene)

    def reset(self, task, marks=None, rng=None):
        pass

    def observe(self, frame, joints, marks):
        return self.obs


def _scene(k=0):
    return sample_scene(episode_rng(5, k), SceneConfig())


def _run(perc, seed, n=20):
    scene = _scene()
    rng = np.random.default_rng(seed)
    perc.reset(task_of(scene), None, rng)
    return [perc.observe(None, None, None) for _ in range(n)]


def _tips(obs_list):
    return [None if o.tip is None else tuple(o.tip) for o in obs_list]


def test_same_seed_same_noisy_observations():
    a = _run(NoisyPerception(_Fixed(_scene()), noise_px=2.0, drop_prob=0.2), 11)
    b = _run(NoisyPerception(_Fixed(_scene()), noise_px=2.0, drop_prob=0.2), 11)
    c = _run(NoisyPerception(_Fixed(_scene()), noise_px=2.0, drop_prob=0.2), 12)
    assert _tips(a) == _tips(b)
    assert _tips(a) != _tips(c)


def test_noise_has_the_requested_std_and_leaves_hand_marks_alone():
    scene = _scene()
    o0 = observe_scene(scene)
    noisy = _run(NoisyPerception(_Fixed(_scene()), noise_px=2.0), 3, n=400)
    err = np.array([o.tip - o0.tip for o in noisy])
    assert err.std(axis=0) == pytest.approx([2.0, 2.0], rel=0.15)
    assert all(np.array_equal(o.target, o0.target) and np.array_equal(o.light_tip, o0.light_tip) for o in noisy)


def test_dropped_frames_and_the_episode_stream():
    obs = _run(NoisyPerception(_Fixed(_scene()), drop_prob=1.0), 1, n=5)
    assert all(o.tip is None and o.shadow_tip is None and o.info.get("dropped") for o in obs)
    rng = np.random.default_rng(7)
    before = rng.bit_generator.state
    NoisyPerception(_Fixed(_scene()), noise_px=1.0).reset(task_of(_scene()), None, rng)
    assert rng.bit_generator.state == before  # the robot's noise stream is not consumed


def test_zero_noise_is_the_unwrapped_perception_and_bad_values_fail():
    inner = OraclePerception()
    assert wrap_from_config(inner, {"noise_px": 0.0, "drop_prob": 0.0}) is inner
    assert isinstance(wrap_from_config(inner, {"noise_px": 1.0}), NoisyPerception)
    with pytest.raises(NoisyPerceptionError, match="drop_prob"):
        wrap_from_config(inner, {"drop_prob": 1.5})
    with pytest.raises(NoisyPerceptionError, match="noise_px"):
        NoisyPerception(inner, noise_px=-1.0)
    d, noise = split_noise({"_target_": "x", "noise_px": 2, "trocar": "given"})
    assert d == {"_target_": "x", "trocar": "given"} and noise == {"noise_px": 2}


def test_closed_loop_config_builds_the_wrapper():
    payload, _ = make_payload(compose_config(["perception.noise_px=2", "perception.drop_prob=0.1"]))
    p = build_perception(payload["perception"])
    assert isinstance(p, NoisyPerception) and p.noise_px == 2.0 and p.drop_prob == 0.1
    assert p.privileged  # attributes of the inner perception pass through
    payload, _ = make_payload(compose_config([]))
    assert isinstance(build_perception(payload["perception"]), OraclePerception)
