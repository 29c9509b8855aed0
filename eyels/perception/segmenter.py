"""Segmenter inference: checkpoint load (with clear errors), torch and ONNX Runtime backends.

A frame (H, W, 3) uint8 RGB is resized (area) to the net's ``input_size``, segmented, and the logits
are upsampled bilinearly (half-pixel centres, as ``F.interpolate(..., align_corners=False)``) to the
frame, so masks and features live in full-frame pixel coordinates (col, row).
"""

from __future__ import annotations

import hashlib
import io
import json
import time
from collections.abc import Mapping
from pathlib import Path

import cv2
import numpy as np
import torch

from eyels.config_keys import known_fields
from eyels.io import write_bytes, write_with
from eyels.perception.checkpoint import SegmenterError, load_checkpoint, model_from_checkpoint
from eyels.perception.model import fuse_conv_bn
from eyels.perception.refine import RefineConfig, refined_labels, refined_logits
from eyels.perception.onnx_export import export_onnx

BACKENDS = ("torch", "onnx")


def preprocess(image: np.ndarray, input_size: int) -> np.ndarray:
    """(H, W, 3) uint8 RGB → (1, 3, S, S) float32 in [0, 1] (area resize)."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8 RGB; got shape {image.shape} dtype {image.dtype}")
    if image.shape[:2] != (input_size, input_size):
        image = cv2.resize(image, (input_size, input_size), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(image.transpose(2, 0, 1)[None], dtype=np.float32) * np.float32(1.0 / 255.0)


def upsample_logits(logits: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(C, S, S) logits → (H, W, C) bilinear with half-pixel centres (matches align_corners=False)."""
    hwc = np.ascontiguousarray(logits.transpose(1, 2, 0))
    if hwc.shape[:2] == tuple(size):
        return hwc
    return cv2.resize(hwc, (size[1], size[0]), interpolation=cv2.INTER_LINEAR)


def labels_from_logits(logits: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(C, S, S) logits → (H, W) uint8 argmax of their bilinear upsampling to ``size`` (H, W): the labels of
    ``np.argmax(upsample_logits(logits, size), axis=2)`` (the first class wins a tie), one plane at a time: a
    running maximum over contiguous planes, ~6× faster than the argmax over a 5-wide last axis. Only where two
    classes' upsampled logits tie to within float rounding can the other of the two win (the one-plane and the
    many-channel resize round differently); on the shipped net's frames the labels are identical."""
    lg = np.asarray(logits, dtype=np.float32)
    h, w = int(size[0]), int(size[1])

    def plane(c: int) -> np.ndarray:
        p = np.ascontiguousarray(lg[c])
        return p.copy() if p.shape == (h, w) else cv2.resize(p, (w, h), interpolation=cv2.INTER_LINEAR)

    best = plane(0)
    labels = np.zeros((h, w), np.uint8)
    for c in range(1, lg.shape[0]):
        p = plane(c)
        labels[p > best] = c
        np.maximum(best, p, out=best)
    return labels


def onnx_cache_key(checkpoint: Path, input_size: int, frame_size: int | None) -> str:
    """What a cached ONNX export must match to be reused (kept beside it as ``<onnx_path>.key``): the checkpoint's
    bytes (sha1), not its path or time — another checkpoint saved to the same path is another net."""
    sha = hashlib.sha1(Path(checkpoint).read_bytes()).hexdigest()
    return json.dumps({"checkpoint_sha1": sha, "input_size": int(input_size), "frame_size": frame_size},
                      sort_keys=True)


class Segmenter:
    """Runs a checkpoint with ``backend`` 'torch' or 'onnx' (ONNX Runtime) on ``threads`` CPU threads.

    The ONNX model is exported from the checkpoint on first use (or read from ``onnx_path`` if it
    exists and its ``.key`` names this checkpoint's content, :func:`onnx_cache_key`). ``refine`` (:class:`RefineConfig` or its fields as a dict)
    refines the upsampled class probabilities against the frame's edges (``eyels.perception.refine``);
    by default it is off. ``fast`` (default): torch runs the net with its BatchNorms folded into the convs
    (:func:`~eyels.perception.model.fuse_conv_bn`) and the labels come from :func:`labels_from_logits`; both
    change the logits or their upsampling in the last bits only (a label flips at a near-tie pixel: 1 pixel in
    400 frames of the shipped net), for 3–25 % of the net's time and ~4 ms per 512 px frame. ``fast=False`` is
    the bit-exact reference path.
    """

    def __init__(self, checkpoint: str | Path, backend: str = "torch", threads: int = 2,
                 onnx_path: str | Path | None = None, frame_size: int | None = 512,
                 refine: RefineConfig | Mapping | None = None, fast: bool = True):
        if backend not in BACKENDS:
            raise SegmenterError(f"perception.backend = {backend!r}; allowed: {list(BACKENDS)}")
        if not (isinstance(threads, int) and threads >= 1):
            raise SegmenterError(f"perception.threads = {threads!r}; allowed: an integer ≥ 1")
        self.refine = refine_config(refine)
        self.fast = bool(fast)
        self.checkpoint = Path(checkpoint)
        blob = load_checkpoint(self.checkpoint)
        self.input_size = int(blob["input_size"])
        self.model_cfg = dict(blob["model_cfg"])
        self.meta = {k: blob.get(k) for k in ("versions", "metrics", "train_cfg") if k in blob}
        self.backend = backend
        self.threads = threads
        self.model = model_from_checkpoint(blob, self.checkpoint)
        self._session = None
        if backend == "torch":
            torch.set_num_threads(threads)
            self.model = (fuse_conv_bn(self.model) if fast else self.model).to(memory_format=torch.channels_last)
        else:
            import onnxruntime as ort


            data = None
            key = onnx_cache_key(self.checkpoint, self.input_size, frame_size)
            side = Path(f"{onnx_path}.key") if onnx_path is not None else None
            if side is not None and Path(onnx_path).is_file() and side.is_file() and side.read_text() == key:
                data = Path(onnx_path).read_bytes()
            if data is None:
                buf = io.BytesIO()
                export_onnx(self.model, self.input_size, buf, frame_size=frame_size)
                data = buf.getvalue()
                if onnx_path is not None:
                    write_bytes(onnx_path, data)
                    write_bytes(side, key.encode())
            so = ort.SessionOptions()
            so.intra_op_num_threads = threads
            so.inter_op_num_threads = 1
            so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
            try:
                self._session = ort.InferenceSession(data, so, providers=["CPUExecutionProvider"])
            except Exception as e:
                raise SegmenterError(f"ONNX model for {str(self.checkpoint)!r} could not be loaded: {e}") from e
            self._input_name = self._session.get_inputs()[0].name
            outs = [o.name for o in self._session.get_outputs()]
            self._label_size = frame_size if "labels" in outs else None
            # ONNX Runtime runs every node of the graph whatever outputs are asked for, so logits alone
            # (run / logits / frame_logits) come from a second session on the graph pruned to its logits
            self._net_session = self._session
            if self._label_size is not None:
                import onnx
                from onnx.utils import Extractor

                net = Extractor(onnx.load_from_string(data)).extract_model([self._input_name], ["logits"])
                self._net_session = ort.InferenceSession(net.SerializeToString(), so,
                                                         providers=["CPUExecutionProvider"])

    def run(self, x: np.ndarray) -> np.ndarray:
        """(N, 3, S, S) float32 → (N, C, S, S) float32 logits at the net's input size."""
        if self._session is not None:
            return self._net_session.run(["logits"], {self._input_name: np.ascontiguousarray(x, np.float32)})[0]
        with torch.inference_mode():
            t = torch.from_numpy(np.ascontiguousarray(x, np.float32)).contiguous(memory_format=torch.channels_last)
            return self.model(t).float().contiguous().numpy()

    def logits(self, image: np.ndarray) -> np.ndarray:
        """(C, S, S) logits of one frame at the net's input size."""
        return self.run(preprocess(image, self.input_size))[0]

    def frame_logits(self, image: np.ndarray) -> np.ndarray:
        """(H, W, C) logits upsampled to the frame; with ``refine`` on, the log of the refined probabilities
        (the same argmax and softmax as those probabilities)."""
        return refined_logits(image, upsample_logits(self.logits(image), image.shape[:2]), self.refine)

    def zoom_labels(self, image: np.ndarray, labels: np.ndarray, centres, margin_px: int | None = None) -> np.ndarray:
        """``labels`` with the windows around ``centres`` (frame px (col, row), e.g. the tips found on them)
        relabelled by the net at the frame's own resolution: each window is a crop of the net's input size
        (:func:`zoom_windows`), segmented without resizing; its labels replace the frame's except within
        ``margin_px`` (None: :func:`zoom_margin_px` of the frame) of a window edge inside the frame (the crop's
        edge has no context there). Only for a net
        trained on such crops as well (``train.zoom_fraction``); a frame no larger than the net's input is
        returned as it is."""
        n, s = image.shape[0], self.input_size
        if image.shape[1] != n or n <= s:
            return labels
        margin_px = zoom_margin_px(n) if margin_px is None else margin_px
        wins = zoom_windows(centres, n, s, margin_px)
        if not wins:
            return labels
        x = np.concatenate([preprocess(image[r0:r0 + s, c0:c0 + s], s) for c0, r0 in wins])
        out = labels.copy()
        for (c0, r0), lg in zip(wins, self.run(x)):
            lab = np.argmax(lg, axis=0).astype(np.uint8)
            a0, b0 = (0 if r0 == 0 else margin_px), (s if r0 + s == n else s - margin_px)
            a1, b1 = (0 if c0 == 0 else margin_px), (s if c0 + s == n else s - margin_px)
            out[r0 + a0:r0 + b0, c0 + a1:c0 + b1] = lab[a0:b0, a1:b1]
        return out

    def predict(self, image: np.ndarray) -> np.ndarray:
        """(H, W) uint8 label mask (classes of docs/ARCHITECTURE.md, Frames) at the frame's size: argmax of the upsampled logits
        (of the refined probabilities with ``refine`` on)."""
        if self.refine.mode != "none":
            return refined_labels(image, upsample_logits(self.logits(image), image.shape[:2]), self.refine)
        if self._session is not None and self._label_size == image.shape[0] == image.shape[1]:
            x = preprocess(image, self.input_size)
            return self._session.run(["labels"], {self._input_name: x})[0][0]
        if self.fast:
            return labels_from_logits(self.logits(image), image.shape[:2])
        return np.argmax(self.frame_logits(image), axis=2).astype(np.uint8)


ZOOM_MARGIN_PX = 32.0  # px at 1024: a zoom window's labels are not used this near its edge inside the frame


def zoom_margin_px(frame_size: int) -> int:
    """:data:`ZOOM_MARGIN_PX` in px of a ``frame_size`` px frame."""
    return max(int(round(ZOOM_MARGIN_PX * frame_size / 1024.0)), 1)


def zoom_net(checkpoint: str | Path, coarse: Segmenter, what: str = "zoom_checkpoint", **kw) -> Segmenter:
    """The zoom pass's net (``kw``: :class:`Segmenter` options), checked to run at ``coarse``'s input size: the zoom
    window is the net's input, so both must share it."""
    z = Segmenter(checkpoint, **kw)
    if z.input_size != coarse.input_size:
        raise SegmenterError(f"{what} {str(checkpoint)!r} runs at {z.input_size} px, the segmenter at "
                             f"{coarse.input_size} px: the zoom window is the net's input, so both must share it")
    return z


def zoom_windows(centres, frame_size: int, size: int, margin_px: int) -> list[tuple[int, int]]:
    """(col0, row0) of the ``size`` px windows of a ``frame_size`` px frame that hold each of ``centres`` (col, row)
    at least ``margin_px`` inside: one window for points that fit in one together, one per point otherwise."""
    pts = [np.asarray(c, float) for c in centres if c is not None]
    if not pts:
        return []
    lo, hi = np.min(pts, axis=0), np.max(pts, axis=0)
    if np.all(hi - lo <= size - 2 * margin_px):
        pts = [(lo + hi) / 2.0]
    out = []
    for c in pts:
        w = tuple(int(v) for v in np.clip(np.round(c - size / 2.0), 0, frame_size - size))
        if w not in out:
            out.append(w)
    return out


def refine_config(refine: RefineConfig | Mapping | None) -> RefineConfig:
    """``refine`` as a checked :class:`RefineConfig` (None: off); an unknown or bad field fails as
    :class:`SegmenterError`."""
    if isinstance(refine, RefineConfig):
        cfg = refine
    else:
        d, _ = known_fields(RefineConfig, refine, "refine", SegmenterError)
        cfg = RefineConfig(**d)
    try:
        return cfg.validate()
    except ValueError as e:
        raise SegmenterError(f"segmenter {e}; fields: mode (none | guided), radius_px (px at 1024), eps") from e


def measure_fps(seg: Segmenter, n: int = 50, batch: int = 1, warmup: int = 3, x: np.ndarray | None = None) -> float:
    """Frames per second of the net alone at its input size, after ``warmup`` runs; ``x`` (N, 3, S, S) the
    input (default: ``batch`` random frames)."""
    if x is None:
        x = np.random.default_rng(0).random((batch, 3, seg.input_size, seg.input_size), dtype=np.float32)
    for _ in range(warmup):
        seg.run(x)
    t = time.perf_counter()
    for _ in range(n):
        seg.run(x)
    return float(n * len(x) / (time.perf_counter() - t))
