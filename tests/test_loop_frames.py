"""Segmenter training scenes recorded from closed-loop approaches (eyels.perception.loop_frames)."""

import numpy as np
import pytest

from eyels import geometry as g
from eyels.perception.loop_frames import loop_scenes, pick_steps


def test_pick_steps_takes_half_from_the_tail_and_never_repeats():
    rng = np.random.default_rng(0)
    for n in (1, 3, 7, 40, 600):
        s = pick_steps(n, 6, 10, rng)
        assert len(s) == min(6, n) and len(set(s)) == len(s) and all(0 <= i < n for i in s)
        if n >= 20:
            assert sum(i >= n - 10 for i in s) >= 3
    assert pick_steps(0, 6, 10, rng) == [] and pick_steps(5, 0, 10, rng) == []


def test_loop_scenes_are_seeded_and_follow_the_approach():
    a = loop_scenes(3, 24, {"image_size": 256}, progress=False)
    b = loop_scenes(3, 24, {"image_size": 256}, progress=False)
    c = loop_scenes(4, 24, {"image_size": 256}, progress=False)
    tips = lambda ss: np.array([s.tip for s in ss])  # noqa: E731
    assert len(a) == 24 and np.array_equal(tips(a), tips(b)) and not np.array_equal(tips(a), tips(c))
    assert all(s.camera.size == 256 for s in a)
    # frames of one episode share its target; the approach moves the tip towards it
    targets = [tuple(s.target.xyz) for s in a]
    assert len(set(targets)) == 4  # 6 frames per episode
    for t in set(targets):
        ep = [s for s in a if tuple(s.target.xyz) == t]
        d = [np.linalg.norm(np.asarray(s.tip) - t) for s in ep]
        assert min(d) < max(d)
    assert all(s.tip[2] - g.retina_z(s.tip[0], s.tip[1]) > 0 for s in a)


def test_frame_set_loop_fraction(tmp_path):
    from eyels.perception.seg_data import frame_set

    with pytest.raises(ValueError, match="loop_fraction"):
        frame_set("render", 1, 4, {"image_size": 128}, {}, loop_fraction=1.5)
    plain = frame_set("render", 5, 4, {"image_size": 128}, {}, progress=False)
    mixed = frame_set("render", 5, 4, {"image_size": 128}, {}, progress=False, loop_fraction=0.5)
    # the first half are the same random-pose frames; the last half are loop scenes
    assert np.array_equal(plain.images[:2], mixed.images[:2])
    assert not np.array_equal(plain.images[2:], mixed.images[2:])
    assert mixed.masks.shape == plain.masks.shape and (mixed.masks[2:] == 1).any()
