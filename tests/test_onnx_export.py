"""ONNX export + ONNX Runtime inference: logit parity with torch (≤ 1e-4), the backend switch."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
import torch

from eyels.perception.onnx_export import export_onnx, main, max_logit_diff
from eyels.perception.segmenter import Segmenter, preprocess
from eyels.perception.checkpoint import load_checkpoint, model_from_checkpoint, save_checkpoint
from eyels.perception.model import build_model

SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints" / "segmenter.pt"


def _ckpt(path):
    torch.manual_seed(1)
    cfg = {"name": "unet", "channels": [8, 16, 24], "unshuffle": 4, "enc_convs": 1, "dec_convs": 1, "head": "shuffle"}
    save_checkpoint(path, build_model(**cfg), cfg, 64)


def test_parity_small_model(tmp_path):
    _ckpt(tmp_path / "s.pt")
    blob = load_checkpoint(tmp_path / "s.pt")
    m = model_from_checkpoint(blob)
    buf = io.BytesIO()
    export_onnx(m, 64, buf)
    assert max_logit_diff(m, buf.getvalue(), 64, n=3) <= 1e-4


def test_backend_switch_gives_the_same_masks(tmp_path):
    _ckpt(tmp_path / "s.pt")
    img = (np.random.default_rng(3).random((128, 128, 3)) * 255).astype(np.uint8)
    st = Segmenter(tmp_path / "s.pt", backend="torch", threads=1)
    so = Segmenter(tmp_path / "s.pt", backend="onnx", threads=1, onnx_path=tmp_path / "s.onnx", frame_size=128)
    assert (tmp_path / "s.onnx").is_file()
    assert np.max(np.abs(st.logits(img) - so.logits(img))) <= 1e-4
    # logits come from a logits-only session (ONNX Runtime runs the whole graph); it matches the labels graph's
    x = preprocess(img, so.input_size)
    assert so._net_session is not so._session
    assert np.max(np.abs(so._session.run(["logits"], {"image": x})[0] - so.run(x))) <= 1e-5
    a, b = st.predict(img), so.predict(img)  # onnx: upsample + argmax inside the graph
    assert a.shape == b.shape == (128, 128)
    assert np.mean(a == b) > 0.999
    # a cached ONNX file newer than the checkpoint is reused
    so2 = Segmenter(tmp_path / "s.pt", backend="onnx", threads=1, onnx_path=tmp_path / "s.onnx", frame_size=128)
    assert np.max(np.abs(so2.logits(img) - so.logits(img))) == 0


def test_cli_export(tmp_path, capsys):
    _ckpt(tmp_path / "s.pt")
    main([str(tmp_path / "s.pt"), str(tmp_path / "out.onnx")])
    assert (tmp_path / "out.onnx").stat().st_size > 1000
    assert "max |logit diff|" in capsys.readouterr().out


@pytest.mark.skipif(not SHIPPED.is_file(), reason="no shipped checkpoint")
def test_parity_shipped_checkpoint():
    blob = load_checkpoint(SHIPPED)
    m = model_from_checkpoint(blob, SHIPPED)
    buf = io.BytesIO()
    export_onnx(m, int(blob["input_size"]), buf)
    assert max_logit_diff(m, buf.getvalue(), int(blob["input_size"]), n=1) <= 1e-4


def test_a_cached_onnx_file_is_reused_only_for_the_same_checkpoint_content(tmp_path):
    """Another checkpoint saved to the same path (an mtime older than the cache's, as after a copy that keeps times)
    is another net: its ONNX is exported again, never the old one run under the new name."""
    import os

    _ckpt(tmp_path / "s.pt")
    img = (np.random.default_rng(3).random((64, 64, 3)) * 255).astype(np.uint8)
    a = Segmenter(tmp_path / "s.pt", backend="onnx", threads=1, onnx_path=tmp_path / "s.onnx", frame_size=64)
    first = (tmp_path / "s.onnx").read_bytes()
    torch.manual_seed(7)
    cfg = {"name": "unet", "channels": [8, 16, 24], "unshuffle": 4, "enc_convs": 1, "dec_convs": 1, "head": "shuffle"}
    save_checkpoint(tmp_path / "s.pt", build_model(**cfg), cfg, 64)
    t = (tmp_path / "s.onnx").stat().st_mtime
    os.utime(tmp_path / "s.pt", (t - 100, t - 100))  # the old rule (cache newer than the checkpoint) reused it
    b = Segmenter(tmp_path / "s.pt", backend="onnx", threads=1, onnx_path=tmp_path / "s.onnx", frame_size=64)
    assert (tmp_path / "s.onnx").read_bytes() != first
    bt = Segmenter(tmp_path / "s.pt", backend="torch", threads=1)
    assert np.max(np.abs(b.logits(img) - bt.logits(img))) <= 1e-4
    assert np.max(np.abs(b.logits(img) - a.logits(img))) > 1e-3
