"""The segmentation net and its checkpoints: factory, shapes, training step, save/load, clear errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from eyels.perception.model import CLASS_NAMES, MODELS, build_model
from eyels.perception.segmenter import Segmenter, SegmenterError, preprocess, upsample_logits
from eyels.perception.checkpoint import load_checkpoint, save_checkpoint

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


@pytest.mark.parametrize("kw", [dict(channels=(8, 16, 24), unshuffle=4, head="shuffle", enc_convs=2),
                                dict(channels=(8, 16), unshuffle=1, block="dsconv")])
def test_folding_batchnorm_into_the_convs_keeps_the_logits(kw):
    from eyels.perception.model import fuse_conv_bn

    torch.manual_seed(1)
    m = build_model("unet", **kw)
    for mod in m.modules():  # BatchNorm statistics far from the identity, as after training
        if isinstance(mod, torch.nn.BatchNorm2d):
            mod.running_mean.uniform_(-0.5, 0.5)
            mod.running_var.uniform_(0.2, 3.0)
            mod.weight.data.uniform_(0.5, 2.0)
            mod.bias.data.uniform_(-0.3, 0.3)
    m.train()
    f = fuse_conv_bn(m)
    assert not any(isinstance(mod, torch.nn.BatchNorm2d) for mod in f.modules())
    assert m.training and any(isinstance(mod, torch.nn.BatchNorm2d) for mod in m.modules())  # the original untouched
    x = torch.rand(2, 3, 64, 64)
    with torch.inference_mode():
        ref, got = m.eval()(x), f(x)
    assert float((ref - got).abs().max()) <= 1e-4 and float((ref - got).abs().max()) < float(ref.abs().max()) * 1e-3
    assert float(ref.std()) > 0.01  # a non-trivial function, so the comparison can fail


@pytest.mark.parametrize("size", [(128, 128), (96, 160), (64, 64)])
def test_labels_from_logits_is_the_argmax_of_the_upsampled_logits(size):
    from eyels.perception.segmenter import labels_from_logits

    rng = np.random.default_rng(3)
    lg = rng.normal(0.0, 2.0, (5, 64, 64)).astype(np.float32)
    lg[:, :16] = np.round(lg[:, :16])  # integer logits: ties, which the first class wins as in np.argmax
    lg[3, 40:, 40:] = lg[1, 40:, 40:]  # exact ties between two planes
    up = upsample_logits(lg, size)
    ref = np.argmax(up, axis=2).astype(np.uint8)
    got = labels_from_logits(lg, size)
    assert got.shape == size and got.dtype == np.uint8 and len(np.unique(got)) == 5
    top2 = np.sort(up, axis=2)[..., -2:]
    clear = top2[..., 1] - top2[..., 0] > 1e-5  # no tie within float rounding: the same label
    assert clear.mean() > 0.7 and (~clear).sum() > 50  # both kinds of pixel are there
    np.testing.assert_array_equal(got[clear], ref[clear])
    picked = np.take_along_axis(up, got[..., None].astype(np.int64), axis=2)[..., 0]
    np.testing.assert_allclose(picked, up.max(axis=2), atol=1e-5)  # a tie: one of the tied classes


def test_fast_and_exact_segmenter_paths(tmp_path):
    torch.manual_seed(2)
    m = build_model(**TINY)
    for mod in m.modules():
        if isinstance(mod, torch.nn.BatchNorm2d):
            mod.running_var.uniform_(0.3, 2.0)
            mod.running_mean.uniform_(-0.3, 0.3)
    save_checkpoint(tmp_path / "s.pt", m, dict(TINY), 64)
    fast, exact = Segmenter(tmp_path / "s.pt", threads=1), Segmenter(tmp_path / "s.pt", threads=1, fast=False)
    has_bn = lambda s: any(isinstance(mod, torch.nn.BatchNorm2d) for mod in s.model.modules())  # noqa: E731
    assert not has_bn(fast) and has_bn(exact)
    img = (np.random.default_rng(1).random((128, 128, 3)) * 255).astype(np.uint8)
    with torch.inference_mode():  # as the segmenter runs it: channels-last
        x = torch.from_numpy(preprocess(img, 64)).contiguous(memory_format=torch.channels_last)
        ref = m.eval().to(memory_format=torch.channels_last)(x)[0].contiguous().numpy()
    np.testing.assert_array_equal(exact.logits(img), ref)  # the exact path: bit for bit
    np.testing.assert_allclose(fast.logits(img), ref, atol=1e-4)
    up = upsample_logits(ref, (128, 128))
    np.testing.assert_array_equal(exact.predict(img), np.argmax(up, 2))
    top2 = np.sort(up, axis=2)[..., -2:]
    clear = top2[..., 1] - top2[..., 0] > 1e-3
    assert clear.mean() > 0.9
    np.testing.assert_array_equal(fast.predict(img)[clear], np.argmax(up, 2)[clear])
