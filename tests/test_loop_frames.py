"""Segmenter training scenes recorded from closed-loop approaches (eyels.train.loop_frames)."""

import numpy as np
import pytest

from eyels import geometry as g
from eyels.train.loop_frames import loop_scenes, pick_steps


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
    from eyels.train.seg_data import frame_set

    with pytest.raises(ValueError, match="loop_fraction"):
        frame_set("render", 1, 4, {"image_size": 128}, {}, loop_fraction=1.5)
    plain = frame_set("render", 5, 4, {"image_size": 128}, {}, progress=False)
    mixed = frame_set("render", 5, 4, {"image_size": 128}, {}, progress=False, loop_fraction=0.5)
    # the first half are the same random-pose frames; the last half are loop scenes
    assert np.array_equal(plain.images[:2], mixed.images[:2])
    assert not np.array_equal(plain.images[2:], mixed.images[2:])
    assert mixed.masks.shape == plain.masks.shape and (mixed.masks[2:] == 1).any()


def _tiny_ckpt(path, seed: int):
    import torch

    from eyels.perception.model import build_model
    from eyels.perception.checkpoint import save_checkpoint

    torch.manual_seed(seed)
    cfg = {"name": "unet", "channels": [8, 16], "unshuffle": 4, "enc_convs": 1, "dec_convs": 1}
    save_checkpoint(path, build_model(**cfg), cfg, 128)
    return path


def test_loop_runs_replace_the_recorded_runs_and_learned_runs_key_on_their_checkpoint(tmp_path):
    from eyels.train.loop_frames import runs_key

    paper = [["perception=oracle", "controller=paper"]]
    a = loop_scenes(3, 12, {"image_size": 256}, progress=False, runs=paper)
    default = loop_scenes(3, 12, {"image_size": 256}, progress=False)
    tips = lambda ss: np.array([s.tip for s in ss])  # noqa: E731
    # episode 0 is the paper's in both; episode 1 is the servo's only in the default runs
    assert np.array_equal(tips(a[:6]), tips(default[:6])) and not np.array_equal(tips(a[6:]), tips(default[6:]))
    with pytest.raises(ValueError, match="loop_runs"):
        loop_scenes(3, 6, {"image_size": 256}, progress=False, runs=["perception=oracle"])
    with pytest.raises(ValueError, match="empty"):
        runs_key([])
    k1, k2 = _tiny_ckpt(tmp_path / "a.pt", 0), _tiny_ckpt(tmp_path / "b.pt", 1)
    # (the tiny nets run at 128 px: the zoom pass with their own weights, not the shipped 256 px zoom net)
    learned = lambda p: [["perception=learned", "controller=servo", f"perception.checkpoint={p}",  # noqa: E731
                          "perception.zoom_checkpoint=null"]]
    assert runs_key(paper) == [[paper[0], None]]
    assert runs_key(learned(k1))[0][1] != runs_key(learned(k2))[0][1]
    assert runs_key(learned(k1)) == runs_key(learned(k1))
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        runs_key(learned(tmp_path / "missing.pt"))
    # recorded with the learned loop: the net's own (here untrained) errors steer the approach
    servo = [["perception=oracle", "controller=servo"]]
    ls = loop_scenes(3, 6, {"image_size": 256}, progress=False, runs=learned(k1), max_steps=60)
    os_ = loop_scenes(3, 6, {"image_size": 256}, progress=False, runs=servo, max_steps=60)
    assert len(ls) == 6 and not np.array_equal(tips(ls), tips(os_))


def test_rim_poses_put_the_shadow_tip_on_the_field_of_view_rim():
    from eyels import geometry as g
    from eyels.train.seg_data import sample_rim_pose, sample_pose_variety
    from eyels.scene import episode_rng, sample_scene, scene_config_from

    cfg = scene_config_from({"image_size": 512})

    def rho(scene):
        c = np.array([scene.camera.center] * 2)
        S = g.shadow_point(np.asarray(scene.light.position, float), scene.tip, scene.eye_radius)
        return (float(np.linalg.norm(g.project(scene.camera, S) - c)),
                float(np.linalg.norm(g.project(scene.camera, scene.tip) - c)),
                g.fov_radius_px(scene.camera, scene.visible_radius, scene.eye_radius))

    on_rim = at_random = 0
    for k in range(12):
        rng = episode_rng(3, k)
        scene = sample_scene(rng, cfg)
        s_rho, t_rho, R = rho(sample_rim_pose(np.random.default_rng(k), scene))
        on_rim += int(R - 24.0 <= s_rho <= R + 12.0 and t_rho <= R - 16.0)
        s_rho, _, R = rho(sample_pose_variety(np.random.default_rng(k), scene))
        at_random += int(R - 24.0 <= s_rho <= R + 12.0)
    assert on_rim == 12 and at_random <= 4
