"""Segmenter checkpoints: a self-describing file (weights, model config, classes, input size, versions), read
with clear errors."""

from __future__ import annotations

import platform
from collections.abc import Mapping
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.torch_version import TorchVersion

from eyels.io import write_with
from eyels.perception.model import CLASS_NAMES, build_model

CHECKPOINT_FORMAT = "eyels-segmenter/1"
class SegmenterError(RuntimeError):
    """A missing, corrupt or incompatible segmenter checkpoint (or a bad inference setting)."""


def library_versions() -> dict:
    """Versions of the libraries a checkpoint was made with (strings)."""
    import albumentations  # (heavy and only for the record: imported when a checkpoint is saved)
    import onnxruntime
    import torchmetrics

    v = {"python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__,
         "opencv": cv2.__version__, "onnxruntime": onnxruntime.__version__,
         "albumentations": albumentations.__version__, "torchmetrics": torchmetrics.__version__}
    return {k: str(x) for k, x in v.items()}  # plain str: torch's TorchVersion is not weights_only-safe


def save_checkpoint(path: str | Path, model: torch.nn.Module, model_cfg: Mapping, input_size: int,
                    **extra) -> None:
    """Write a self-describing checkpoint atomically: weights + model config + classes + input size + versions."""
    blob = {"format": CHECKPOINT_FORMAT, "model_cfg": dict(model_cfg), "input_size": int(input_size),
            "class_names": list(CLASS_NAMES), "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
            "versions": library_versions(), **extra}
    write_with(path, lambda tmp: torch.save(blob, tmp))


def load_checkpoint(path: str | Path) -> dict:
    """Read and check a checkpoint; :class:`SegmenterError` names the file and what is wrong."""
    p = Path(path)
    if not p.is_file():
        raise SegmenterError(f"segmenter checkpoint {str(p)!r} not found: train one with `python train/seg.py` "
                             "or point perception.checkpoint at an existing file")
    try:
        with torch.serialization.safe_globals([TorchVersion]):
            blob = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated zip, not a torch file, ...
        raise SegmenterError(f"segmenter checkpoint {str(p)!r} is corrupt or not a torch file: "
                             f"{type(e).__name__}: {e}") from e
    if not isinstance(blob, dict) or blob.get("format") != CHECKPOINT_FORMAT:
        got = blob.get("format") if isinstance(blob, dict) else type(blob).__name__
        raise SegmenterError(f"segmenter checkpoint {str(p)!r} has format {got!r}; expected {CHECKPOINT_FORMAT!r}")
    for key in ("model_cfg", "input_size", "class_names", "state_dict"):
        if key not in blob:
            raise SegmenterError(f"segmenter checkpoint {str(p)!r} lacks the field {key!r}")
    size = blob["input_size"]
    if not isinstance(size, int) or isinstance(size, bool) or not 32 <= size <= 4096:
        raise SegmenterError(f"segmenter checkpoint {str(p)!r} has input_size {size!r}; expected an integer in "
                             "[32, 4096] px")
    bad = [k for k, v in blob["state_dict"].items() if torch.is_tensor(v) and v.is_floating_point()
           and not bool(torch.isfinite(v).all())]
    if bad:
        raise SegmenterError(f"segmenter checkpoint {str(p)!r} has non-finite weights in {bad[:3]}"
                             f"{' …' if len(bad) > 3 else ''}: retrain it (`python train/seg.py`)")
    if tuple(blob["class_names"]) != CLASS_NAMES:
        raise SegmenterError(f"segmenter checkpoint {str(p)!r} has classes {blob['class_names']}; "
                             f"this code expects {list(CLASS_NAMES)}")
    return blob


def model_from_checkpoint(blob: dict, path: str | Path = "<checkpoint>") -> torch.nn.Module:
    cfg = dict(blob["model_cfg"])
    try:
        model = build_model(cfg.pop("name", "unet"), **cfg)
        model.load_state_dict(blob["state_dict"])
    except (RuntimeError, TypeError, ValueError) as e:
        raise SegmenterError(f"segmenter checkpoint {str(path)!r} does not fit its model config "
                             f"{blob['model_cfg']}: {e}") from e
    return model.eval()
