"""ONNX export of the segmenter (fixed spatial size, dynamic batch) and a parity check against torch.

``python -m eyels.perception.onnx_export CHECKPOINT OUT.onnx`` writes the file and prints the
max |logit difference| on random frames.
"""

from __future__ import annotations

import argparse
import io
import warnings
from pathlib import Path
from typing import BinaryIO

import numpy as np
import torch
from eyels.io import write_bytes
from eyels.perception.checkpoint import load_checkpoint, model_from_checkpoint

OPSET = 17


class WithLabels(torch.nn.Module):
    """The net plus its post-processing: logits at input size and the (N, H, W) uint8 label map of the
    logits upsampled bilinearly to the ``frame_size`` frame (ONNX Runtime does this far faster than numpy)."""

    def __init__(self, model: torch.nn.Module, frame_size: int):
        super().__init__()
        self.model = model
        self.frame_size = int(frame_size)

    def forward(self, x: torch.Tensor):
        logits = self.model(x)
        up = torch.nn.functional.interpolate(logits, size=(self.frame_size, self.frame_size), mode="bilinear",
                                             align_corners=False)
        return logits, up.argmax(1).to(torch.uint8)


def export_onnx(model: torch.nn.Module, input_size: int, out: str | Path | BinaryIO,
                frame_size: int | None = None) -> None:
    """Export ``model`` (eval mode) for (N, 3, S, S) float32 input ``image``, output ``logits``
    (and ``labels`` at ``frame_size`` px when given, see :class:`WithLabels`)."""
    model = model.eval()
    x = torch.zeros(1, 3, input_size, input_size)
    names = ["logits"]
    if frame_size is not None:
        model = WithLabels(model, frame_size).eval()
        names.append("labels")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        # the TorchScript exporter: no onnxscript/dynamo graph capture needed for this plain conv net
        torch.onnx.export(model, (x,), out, dynamo=False, input_names=["image"], output_names=names,
                          opset_version=OPSET, dynamic_axes={"image": {0: "batch"}, **{n: {0: "batch"} for n in names}},
                          do_constant_folding=True)


def max_logit_diff(model: torch.nn.Module, onnx_bytes: bytes, input_size: int, n: int = 2, seed: int = 0) -> float:
    """Max |torch − ONNX Runtime| logit difference on ``n`` random inputs."""
    import onnxruntime as ort

    sess = ort.InferenceSession(onnx_bytes, providers=["CPUExecutionProvider"])
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 3, input_size, input_size, generator=g)
    with torch.inference_mode():
        ref = model.eval()(x).numpy()
    got = sess.run(["logits"], {"image": x.numpy()})[0]
    return float(np.max(np.abs(ref - got)))


def main(argv: list[str] | None = None) -> None:

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("checkpoint")
    ap.add_argument("out")
    a = ap.parse_args(argv)
    blob = load_checkpoint(a.checkpoint)
    model = model_from_checkpoint(blob, a.checkpoint)
    buf = io.BytesIO()
    export_onnx(model, int(blob["input_size"]), buf)
    write_bytes(a.out, buf.getvalue())
    print(f"wrote {a.out}; max |logit diff| vs torch = {max_logit_diff(model, buf.getvalue(), int(blob['input_size'])):.2e}")


if __name__ == "__main__":
    main()
