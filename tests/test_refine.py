"""The guided-filter refinement of the segmenter's probabilities (eyels.perception.refine)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from eyels.perception.refine import (RefineConfig, guided_filter, labels_from_foreground, probs_from_foreground,
                                     refined_foreground, refined_labels, refined_logits, softmax_foreground)
from eyels.perception.segmenter import Segmenter, SegmenterError, refine_config

SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints" / "segmenter.pt"


def _naive_guided_filter(g: np.ndarray, p: np.ndarray, r: int, eps: float) -> np.ndarray:
    """He et al.'s definition written out window by window (reflected border as cv2.BORDER_REFLECT)."""
    gp = np.pad(g, r, mode="symmetric")
    pp = np.pad(p, r, mode="symmetric")
    h, w = g.shape
    a = np.zeros((h, w))
    b = np.zeros((h, w))
    for i in range(h):
        for j in range(w):
            gw = gp[i:i + 2 * r + 1, j:j + 2 * r + 1]
            pw = pp[i:i + 2 * r + 1, j:j + 2 * r + 1]
            a[i, j] = ((gw * pw).mean() - gw.mean() * pw.mean()) / (gw.var() + eps)
            b[i, j] = pw.mean() - a[i, j] * gw.mean()
    ap, bp = np.pad(a, r, mode="symmetric"), np.pad(b, r, mode="symmetric")
    q = np.zeros((h, w))
    for i in range(h):
        for j in range(w):
            win = (slice(i, i + 2 * r + 1), slice(j, j + 2 * r + 1))
            q[i, j] = ap[win].mean() * g[i, j] + bp[win].mean()
    return q


@pytest.mark.parametrize("channels", [1, 3, 4])
def test_guided_filter_matches_its_definition(channels):
    rng = np.random.default_rng(channels)
    g = rng.random((19, 23)).astype(np.float32)
    p = rng.random((19, 23, channels)).astype(np.float32)
    q = guided_filter(g, p, 2, 1e-2)
    assert q.shape == p.shape and q.dtype == np.float32
    for c in range(channels):
        np.testing.assert_allclose(q[..., c], _naive_guided_filter(g.astype(float), p[..., c].astype(float), 2, 1e-2),
                                   atol=2e-5)


def test_a_blurred_edge_snaps_to_the_guides_edge():
    """A probability step blurred and 2 px off the image's edge ends on the edge after refinement."""
    g = np.full((40, 40), 0.8, np.float32)
    g[:, 20:] = 0.2  # a dark object from column 20 on
    p = np.zeros((40, 40), np.float32)
    p[:, 18:] = 1.0  # the net's object starts 2 px early
    p = cv2.GaussianBlur(p, (0, 0), 1.5)
    q = guided_filter(g, p[..., None], 4, 1e-4)[..., 0]
    row = q[20]
    assert np.all(row[:20] < 0.5) and np.all(row[20:] > 0.5), np.round(row, 2)
    assert p[20, 18] > 0.5 and p[20, 19] > 0.5  # the unrefined one was wrong there


def test_softmax_and_labels_agree_with_numpy():
    rng = np.random.default_rng(0)
    logits = (rng.standard_normal((16, 16, 5)) * 4).astype(np.float32)
    e = np.exp(logits - logits.max(2, keepdims=True))
    np.testing.assert_allclose(softmax_foreground(logits), (e / e.sum(2, keepdims=True))[..., 1:], rtol=1e-5, atol=1e-7)
    fg = rng.random((16, 16, 4)).astype(np.float32) * 0.5
    fg[0, 0] = [1.2, -0.1, 0.0, 0.0]  # out of range: clipped before the argmax
    q = probs_from_foreground(fg)
    np.testing.assert_allclose(q.sum(2), 1.0, rtol=1e-5)
    assert np.all(q >= 0)
    assert np.array_equal(labels_from_foreground(fg), np.argmax(q, axis=2))


def test_edge_tiles_give_the_whole_frame_filters_labels():
    """Random blobs on a textured frame: the tiled refinement equals the whole-frame one away from the border."""
    rng = np.random.default_rng(3)
    image = cv2.GaussianBlur(rng.integers(0, 255, (96, 80, 3), np.uint8), (0, 0), 2)
    lab = np.zeros((96, 80), np.uint8)
    for c, (y, x) in enumerate([(30, 20), (60, 55), (20, 60), (75, 15)], start=1):
        cv2.circle(lab, (x, y), 9, c, -1)
        image[lab == c] = (40 * c, 200 - 30 * c, 90)
    logits = cv2.GaussianBlur(np.eye(5, dtype=np.float32)[lab] * 6, (0, 0), 2)
    cfg = RefineConfig("guided", radius_px=32)  # 3 px at 96
    whole = labels_from_foreground(refined_foreground(image, logits, cfg))
    for tile in (8, 16, 32):
        tiled = refined_labels(image, logits, cfg, tile=tile)
        assert np.array_equal(tiled[8:-8, 8:-8], whole[8:-8, 8:-8])
        assert (tiled != whole).mean() < 0.01
    assert (whole != np.argmax(logits, axis=2)).sum() > 10  # the refinement did change labels


def test_target_plane_follows_its_own_guide():
    """A target that differs from the red fundus in its green, not in max(R, G, B): only the grey guide finds its
    edge, and the target's guide changes no other plane."""
    image = np.zeros((40, 40, 3), np.uint8)
    image[:] = (200, 60, 40)  # fundus
    image[:, 20:] = (200, 170, 40)  # target: the same value channel, a brighter grey level
    truth = np.zeros((40, 40), np.float32)
    truth[:, 20:] = 1
    blurred = cv2.GaussianBlur(truth, (0, 0), 3)
    logits = np.zeros((40, 40, 5), np.float32)
    logits[..., 0] = 6 * (1 - blurred)
    logits[..., 3] = 6 * blurred
    logits[:8, :8, 1] = 8  # a cannula corner, away from the target
    fg = {g: refined_foreground(image, logits, RefineConfig("guided", radius_px=80, target_guide=g))
          for g in ("value", "grey")}
    np.testing.assert_array_equal(np.delete(fg["value"], 2, axis=2), np.delete(fg["grey"], 2, axis=2))
    err = {g: np.abs(fg[g][20, 10:30, 2] - truth[20, 10:30]).mean() for g in fg}
    assert err["grey"] < 0.1 < err["value"], err


def test_refine_none_changes_nothing_and_bad_settings_fail():
    rng = np.random.default_rng(1)
    logits = rng.standard_normal((8, 8, 5)).astype(np.float32)
    image = rng.integers(0, 255, (8, 8, 3), np.uint8)
    assert refined_logits(image, logits, RefineConfig()) is logits
    with pytest.raises(ValueError, match="must share"):
        refined_foreground(image[:4], logits, RefineConfig("guided"))
    assert RefineConfig(radius_px=8).radius_at(512) == 4 and RefineConfig(radius_px=1).radius_at(256) == 1
    for bad, name in (({"mode": "bilateral"}, "refine.mode"), ({"mode": "guided", "radius_px": 0}, "refine.radius_px"),
                      ({"mode": "guided", "eps": -1}, "refine.eps"), ({"mode": "guided", "radius": 3}, "radius"),
                      ({"mode": "guided", "target_guide": "rgb"}, "refine.target_guide")):
        with pytest.raises(SegmenterError, match=name):
            refine_config(bad)


@pytest.mark.skipif(not SHIPPED.is_file(), reason="no shipped checkpoint")
def test_refined_masks_of_the_shipped_net_fit_the_truth_better():
    """On rendered frames the refined masks overlap the renderer's exact ones more than the raw argmax does;
    ``predict`` (refined near the edges only) gives the labels of the whole-frame filter, and the argmax of
    ``frame_logits``."""
    from eyels.perception.segmenter import upsample_logits
    from eyels.train.seg_data import frame_set

    fs = frame_set("render", 4242, 3, progress=False)
    raw = Segmenter(SHIPPED, threads=1)
    ref = Segmenter(SHIPPED, threads=1, refine={"mode": "guided"})
    inter = {"raw": 0, "ref": 0}
    union = {"raw": 0, "ref": 0}
    for image, truth in zip(fs.images, fs.masks):
        lab_ref = ref.predict(image)
        up = upsample_logits(ref.logits(image), image.shape[:2])
        assert np.array_equal(lab_ref, labels_from_foreground(refined_foreground(image, up, ref.refine)))
        assert (lab_ref != np.argmax(ref.frame_logits(image), axis=2)).sum() <= 2  # float near-ties only
        for name, lab in (("raw", raw.predict(image)), ("ref", lab_ref)):
            fg_p, fg_t = lab > 0, truth > 0
            same = (lab == truth) & fg_t
            inter[name] += int(same.sum())
            union[name] += int((fg_p | fg_t).sum())
    iou = {k: inter[k] / union[k] for k in inter}
    assert iou["ref"] > iou["raw"] + 0.003, iou
