"""The zoom pass: native-resolution crops around the tips, in training (``train.zoom_fraction``) and in use
(``Segmenter.zoom_labels``, ``perception.zoom``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from eyels.train.seg_data import synthetic_frames
from eyels.train.seg_train import SHADOW_TIP, TIP, make_batch, soft_target, zoom_crop
from eyels.perception.segmenter import Segmenter, preprocess, zoom_windows
from tests.test_seg_model import tiny_checkpoint


def test_zoom_windows_hold_every_point_inside_their_margin_and_stay_in_the_frame():
    near = zoom_windows([(100.0, 120.0), (180.0, 60.0)], 512, 256, 16)
    assert len(near) == 1  # both fit in one window: one net pass
    far = zoom_windows([(20.0, 30.0), (500.0, 490.0)], 512, 256, 16)
    assert len(far) == 2
    for wins, pts in ((near, [(100, 120), (180, 60)]), (far, [(20, 30), (500, 490)])):
        for c0, r0 in wins:
            assert 0 <= c0 <= 256 and 0 <= r0 <= 256
        for p in pts:  # each point inside some window, 16 px from its edges unless that edge is the frame's
            assert any(c0 + (16 if c0 else 0) <= p[0] <= c0 + 256 - (16 if c0 < 256 else 0) and
                       r0 + (16 if r0 else 0) <= p[1] <= r0 + 256 - (16 if r0 < 256 else 0) for c0, r0 in wins)
    assert zoom_windows([None], 512, 256, 16) == []


def test_a_zoom_sample_is_the_frame_itself_around_a_tip():
    fs = synthetic_frames(0, 2, 128)
    rng = np.random.default_rng(0)
    img, msk = zoom_crop(fs, 0, 64, rng, jitter_px=0.0)
    wins = [tuple(int(v) for v in np.clip(np.round(fs.keypoints[0, k, :2] - 32), 0, 64)) for k in (TIP, SHADOW_TIP)
            if fs.keypoints[0, k, 2] > 0]
    # the frame's own pixels (not resized) around its tip or its shadow tip
    assert any(np.array_equal(img, fs.images[0][r0:r0 + 64, c0:c0 + 64]) and
               np.array_equal(msk, fs.masks[0][r0:r0 + 64, c0:c0 + 64]) for c0, r0 in wins)
    x, y = make_batch(fs, np.array([0, 1]), 64, None, np.random.default_rng(3), zoom_fraction=1.0, zoom_jitter_px=0.0)
    assert x.shape == (2, 3, 64, 64)
    # its labels one-hot at full resolution
    assert any(np.allclose(y[0].numpy(), soft_target(fs.masks[0][r0:r0 + 64, c0:c0 + 64], 64)) for c0, r0 in wins)
    x0, y0 = make_batch(fs, np.array([0, 1]), 64, None, np.random.default_rng(3))  # zoom off: the whole frame
    np.testing.assert_allclose(y0[0].numpy(), soft_target(fs.masks[0], 64), atol=1e-6)
    assert not np.allclose(y0[0].numpy(), y[0].numpy())


def test_zoom_labels_replace_the_windows_by_the_nets_labels_of_the_native_crop(tmp_path):
    tiny_checkpoint(tmp_path / "s.pt", size=64, seed=1)
    seg = Segmenter(tmp_path / "s.pt", threads=1)
    img = (np.random.default_rng(1).random((128, 128, 3)) * 255).astype(np.uint8)
    base = np.full((128, 128), 7, np.uint8)  # no class: every relabelled pixel shows
    out = seg.zoom_labels(img, base, [(40.0, 90.0)], margin_px=8)
    (c0, r0), = zoom_windows([(40.0, 90.0)], 128, 64, 8)
    crop = np.argmax(seg.run(preprocess(img[r0:r0 + 64, c0:c0 + 64], 64))[0], axis=0)
    a0, b0 = (0 if r0 == 0 else 8), (64 if r0 == 64 else 56)
    a1, b1 = (0 if c0 == 0 else 8), (64 if c0 == 64 else 56)
    np.testing.assert_array_equal(out[r0 + a0:r0 + b0, c0 + a1:c0 + b1], crop[a0:b0, a1:b1])
    inside = np.zeros((128, 128), bool)
    inside[r0 + a0:r0 + b0, c0 + a1:c0 + b1] = True
    assert np.all(out[~inside] == 7) and np.all(out[inside] < 5)
    np.testing.assert_array_equal(seg.zoom_labels(img, base, []), base)  # nothing to zoom on
    small = img[:64, :64]
    np.testing.assert_array_equal(seg.zoom_labels(small, base[:64, :64], [(5.0, 5.0)]), base[:64, :64])


def test_bad_zoom_settings_fail_before_training(tmp_path):
    from tests.test_seg_train import _cfg
    from eyels.train.seg_train import train_segmenter

    with pytest.raises(ValueError, match="train.zoom_fraction = 1.5"):
        train_segmenter(_cfg(tmp_path, "train.zoom_fraction=1.5"), tmp_path / "r")
    with pytest.raises(ValueError, match="needs train.loss_size = net"):
        train_segmenter(_cfg(tmp_path, "train.zoom_fraction=0.5", "train.loss_size=frame"), tmp_path / "r")


def test_the_evaluation_reads_every_figure_off_the_zoomed_labels():
    from eyels.train.seg_train import evaluate_frames

    fs = synthetic_frames(1, 3, 64)
    calls = []

    def seg_fn(image):  # a net that sees nothing
        out = np.zeros(image.shape[:2] + (5,), np.float32)
        out[..., 0] = 1.0
        return out

    def zoom_fn(image, labels, centres):
        k = next(i for i in range(len(fs)) if np.array_equal(fs.images[i], image))
        calls.append((k, centres))
        return fs.masks[k]  # a perfect zoom pass

    plain = evaluate_frames(seg_fn, fs, full=False)
    zoomed = evaluate_frames(seg_fn, fs, full=False, zoom_fn=zoom_fn)
    assert [k for k, _ in calls] == [0, 1, 2] and all(c == [] for _, c in calls)  # no tip found on empty labels
    assert plain["iou"]["cannula"] == 0.0 and zoomed["iou"]["cannula"] == 1.0
    seen = iter(range(len(fs)))
    truth = evaluate_frames(lambda image: np.eye(5, dtype=np.float32)[fs.masks[next(seen)]], fs, full=False)
    assert zoomed["tip_px"]["n"] > 0 and zoomed["tip_px"] == truth["tip_px"]  # the tips of the zoomed labels


def test_the_resume_key_covers_the_zoom_nets_bytes_when_the_zoom_is_on(tmp_path):
    from eyels.resume import run_key

    tiny_checkpoint(tmp_path / "a.pt", size=64, seed=1)
    tiny_checkpoint(tmp_path / "z.pt", size=64, seed=2)
    payload = {"perception": {"checkpoint": str(tmp_path / "a.pt"), "zoom": True,
                              "zoom_checkpoint": str(tmp_path / "z.pt")}}
    key = run_key(payload)
    tiny_checkpoint(tmp_path / "z.pt", size=64, seed=3)  # other weights, same path
    assert run_key(payload) != key
    off = {"perception": {**payload["perception"], "zoom": False}}
    k_off = run_key(off)
    tiny_checkpoint(tmp_path / "z.pt", size=64, seed=4)
    assert run_key(off) == k_off  # an unused zoom net does not matter
