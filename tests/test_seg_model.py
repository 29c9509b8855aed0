"""The segmentation net and its checkpoints: factory, shapes, training step, save/load, clear errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from eyels.perception.model import CLASS_NAMES, MODELS, build_model
from eyels.perception.segmenter import (Segmenter, SegmenterError, load_checkpoint, preprocess, save_checkpoint,
                                        upsample_logits)

TINY = {"name": "unet", "channels": [8, 16], "unshuffle": 2, "enc_convs": 1, "dec_convs": 1}


def tiny_checkpoint(path, size=64, seed=0):
    torch.manual_seed(seed)
    cfg = dict(TINY)
    m = build_model(**cfg)
    save_checkpoint(path, m, cfg, size)
    return m


def test_factory_and_errors():
    assert "unet" in MODELS
    with pytest.raises(ValueError, match="allowed"):
        build_model("resnet")
    with pytest.raises(ValueError, match="unshuffle"):
        build_model("unet", unshuffle=3)
    with pytest.raises(ValueError, match="head"):
        build_model("unet", head="deconv")


@pytest.mark.parametrize("kw", [dict(channels=(8, 16, 24), unshuffle=4, head="shuffle"),
                                dict(channels=(8, 16), unshuffle=1, block="dsconv"),
                                dict(channels=(8, 16), unshuffle=2)])
def test_forward_backward_shapes(kw):
    torch.manual_seed(0)
    m = build_model("unet", **kw)
    x = torch.rand(2, 3, 64, 64)
    y = m(x)
    assert y.shape == (2, len(CLASS_NAMES), 64, 64)
    y.square().mean().backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in m.parameters() if p.requires_grad)


def test_checkpoint_round_trip(tmp_path):
    m = tiny_checkpoint(tmp_path / "s.pt").eval()
    blob = load_checkpoint(tmp_path / "s.pt")
    assert blob["input_size"] == 64 and tuple(blob["class_names"]) == CLASS_NAMES and "torch" in blob["versions"]
    seg = Segmenter(tmp_path / "s.pt", threads=1)
    img = (np.random.default_rng(0).random((128, 128, 3)) * 255).astype(np.uint8)
    with torch.inference_mode():
        ref = m(torch.from_numpy(preprocess(img, 64)))[0].numpy()
    np.testing.assert_allclose(seg.logits(img), ref, atol=1e-5)
    lab = seg.predict(img)
    assert lab.shape == (128, 128) and lab.dtype == np.uint8 and lab.max() < len(CLASS_NAMES)
    np.testing.assert_array_equal(lab, np.argmax(upsample_logits(ref, (128, 128)), 2))


def test_missing_and_corrupt_checkpoints_fail_clearly(tmp_path):
    with pytest.raises(SegmenterError, match="not found"):
        Segmenter(tmp_path / "nope.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint at all")
    with pytest.raises(SegmenterError, match="corrupt"):
        load_checkpoint(bad)
    tiny_checkpoint(tmp_path / "t.pt")
    data = (tmp_path / "t.pt").read_bytes()
    (tmp_path / "trunc.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(SegmenterError, match="corrupt"):
        load_checkpoint(tmp_path / "trunc.pt")
    torch.save({"weights": 1}, tmp_path / "other.pt")
    with pytest.raises(SegmenterError, match="format"):
        load_checkpoint(tmp_path / "other.pt")
    blob = torch.load(tmp_path / "t.pt", weights_only=True)
    blob["model_cfg"] = {**blob["model_cfg"], "channels": [4, 8]}
    torch.save(blob, tmp_path / "mismatch.pt")
    with pytest.raises(SegmenterError, match="does not fit"):
        Segmenter(tmp_path / "mismatch.pt")
    with pytest.raises(SegmenterError, match="backend"):
        Segmenter(tmp_path / "t.pt", backend="tensorrt")


def test_preprocess_checks_input():
    with pytest.raises(ValueError, match="uint8"):
        preprocess(np.zeros((10, 10, 3), np.float32), 8)
    with pytest.raises(ValueError, match="RGB"):
        preprocess(np.zeros((10, 10), np.uint8), 8)
