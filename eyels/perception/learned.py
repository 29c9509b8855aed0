"""Learned perception: a frame → segment it → masks → features → :class:`~eyels.contracts.Observation`.

The cannula tip and direction and the shadow tip and direction come from the segmenter's masks
(:mod:`eyels.perception.features`); the target, target shadow, light-probe tip and trocar are the hand
marks passed in, as in the paper's model test. A tip the masks do not show is ``None`` ("not visible"),
never a guess. An image goes in, never a scene.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from eyels.config_keys import check_ranges, known_fields, num
from eyels.contracts import HandMarks, TaskSpec
from eyels.perception.features import (CANNULA_SHADOW, TARGET, FeatureConfig, box_components,
                                       claim_for_cannula_shadow, extract_features, observation_from_features,
                                       target_shadow_region)
from eyels.contracts import Observation
from eyels.perception.segmenter import Segmenter, SegmenterError, zoom_margin_px, zoom_net
from eyels.perception.shadow_dir import RHO_RANGE, SectorMemory
MASK_SOURCES = ("net", "truth")
_ROOT = Path(__file__).resolve().parents[2]


class LearnedPerceptionError(ValueError):
    """A learned-perception option out of range."""


def resolve_checkpoint(path: str | Path) -> Path:
    """A relative checkpoint path is looked up in the working directory, then in the repository root."""
    p = Path(path).expanduser()
    if p.is_absolute() or p.is_file():
        return p
    alt = _ROOT / p
    return alt if alt.is_file() else p


@dataclass(frozen=True)
class LearnedConfig:
    """``perception=learned``: the segmenter and the mask → tip extraction (one source of defaults: the measured best
    learned setup). px at 1024 px."""

    checkpoint: str = "checkpoints/segmenter.pt"  # relative paths: the working directory, then the repository root
    masks: str = "net"  # net (the segmenter) | truth (the renderer's exact masks: the extraction alone)
    backend: str = "torch"  # torch | onnx (ONNX Runtime; exported from the checkpoint on first use)
    threads: int = num(1, 1, 64, integer=True)  # CPU threads of the net
    fast: bool = True  # BatchNorm folded into the convs and a class-by-class argmax (labels equal up to near-ties)
    onnx_path: str | None = None  # cache the exported ONNX model here (None: in memory)
    refine: dict | None = None  # the net's probabilities refined against the frame's edges (RefineConfig; None: off)
    zoom: bool = True  # segment the windows around the tips again at the frame's own resolution, read the tips again
    zoom_checkpoint: str | None = "checkpoints/segmenter_zoom.pt"  # that pass's net (None: checkpoint's)
    static_target_shadow: bool = True  # the target shadow's region from the first frame after the marks
    shadow_tip_bias_px: float = num(1.6, -20.0, 20.0, "px at 1024")  # the net's shadow-tip bias, subtracted
    #                                                                  for floating targets (train/seg.py mode=eval)
    shadow_dir_sector_rho: float = num(0.95, 0.0, RHO_RANGE[1])  # the sector model of the shadow's direction (0: off)
    features: dict = field(default_factory=lambda: {"min_partial_arc_deg": 45.0, "rim_stubs": True,
                                                    "shadow_dir_edges": False, "light_line": True,
                                                    "shaft_cap_fit": True, "stub_ellipse": True})
    floating_features: dict = field(default_factory=lambda: {"min_partial_arc_deg": 20.0, "stub_ellipse": False,
                                                             "stray_cannula_px": 40.0, "hidden_cap": False})

    def validate(self) -> "LearnedConfig":
        check_ranges(self, "perception", LearnedPerceptionError)
        if self.masks not in MASK_SOURCES:
            raise LearnedPerceptionError(f"perception.masks = {self.masks!r}: allowed {list(MASK_SOURCES)}")
        return self


class LearnedPerception:
    """Implements :class:`eyels.perception.base.Perception` with the segmenter (settings: :class:`LearnedConfig`).

    ``features``: overrides of :class:`~eyels.perception.features.FeatureConfig`; ``floating_features``: overrides of
    those while the target is a floating one (a retinal target's retina is extrapolated from its tips).
    ``static_target_shadow``: the target shadow's region is taken from the first frame after the marks (its
    component at the marked point); later target-shadow pixels outside it that touch the cannula shadow are cannula
    shadow, and the cannula shadow's edges against it or the target are not used for its tip.
    ``shadow_tip_bias_px``: the net's measured shadow-tip bias along the shadow's direction, subtracted from the
    band-placed tips of a floating target (a retinal target keeps the raw tip: its retina is extrapolated from the
    shadow, and the raw bias puts it too high, on the safe side). ``zoom``: the windows around the tips found are
    segmented a second time at the frame's own resolution and the tips read again off those labels.
    ``masks=truth``: the renderer's exact label mask, passed to :meth:`observe` by the closed loop (a privileged
    ablation: the extraction alone, as if the segmenter were perfect; no checkpoint is loaded).
    """

    def __init__(self, **settings):
        d, _ = known_fields(LearnedConfig, settings, "perception", LearnedPerceptionError)
        try:
            cfg = LearnedConfig(**d).validate()
        except TypeError as e:
            raise LearnedPerceptionError(f"perception: {e}") from None
        self.cfg = cfg
        fd, _ = known_fields(FeatureConfig, cfg.features, "perception.features", LearnedPerceptionError)
        self.fcfg = FeatureConfig(**fd).validate()
        fd, _ = known_fields(FeatureConfig, cfg.floating_features, "perception.floating_features",
                             LearnedPerceptionError)
        self.fcfg_floating = replace(self.fcfg, **fd).validate()
        self.masks = cfg.masks
        self.segmenter = None if cfg.masks == "truth" else Segmenter(
            resolve_checkpoint(cfg.checkpoint), backend=cfg.backend, threads=int(cfg.threads),
            onnx_path=cfg.onnx_path, refine=cfg.refine, fast=bool(cfg.fast))
        self.static_target_shadow = cfg.static_target_shadow
        self.shadow_tip_bias_px = float(cfg.shadow_tip_bias_px)
        self._ts_region: np.ndarray | None = None  # static_target_shadow: dilated region, once taken
        self._ts_taken = False
        self.shadow_dir_sector_rho = float(cfg.shadow_dir_sector_rho)
        self.zoom = cfg.zoom
        self.zoom_segmenter = self.segmenter
        if self.zoom and cfg.zoom_checkpoint and self.segmenter is not None:
            self.zoom_segmenter = zoom_net(resolve_checkpoint(cfg.zoom_checkpoint), self.segmenter,
                                           "perception.zoom_checkpoint", backend=cfg.backend,
                                           threads=int(cfg.threads), fast=bool(cfg.fast))
        self._sector: SectorMemory | None = None
        self._fov = None
        self._retinal = False
        self.timings = {"segment": 0.0, "features": 0.0, "frames": 0}

    def reset(self, task: TaskSpec, marks: HandMarks | None = None, rng=None) -> None:
        """A new episode, or new marks (the light moved): the field of view, and no per-episode state."""
        v = task.view
        self._fov = (float(v.fov_center[0]), float(v.fov_center[1]), float(v.fov_radius_px))
        self._retinal = task.retinal
        self._ts_region, self._ts_taken = None, False
        self._sector = SectorMemory(self.shadow_dir_sector_rho) if self.shadow_dir_sector_rho > 0 else None

    def observe(self, frame: np.ndarray, joints, marks: HandMarks, labels: np.ndarray | None = None) -> Observation:
        """Segment ``frame`` (uint8 H×W×3) and read the tips off the masks (``labels``: the exact label mask, with
        ``masks=truth`` only)."""
        if self._fov is None:
            raise LearnedPerceptionError("LearnedPerception.observe before reset(task)")
        if self.segmenter is None and labels is None:
            raise LearnedPerceptionError("perception.masks=truth needs the exact labels passed to observe()")
        size = int(frame.shape[0])
        t1 = time.perf_counter()
        labels = labels if self.segmenter is None else self.segmenter.predict(frame)
        t2 = time.perf_counter()
        retinal = self._retinal
        fcfg = self.fcfg if retinal else self.fcfg_floating
        net_labels = labels
        labels, feats = self._features(labels, marks, fcfg, size)
        if self.zoom and self.segmenter is not None and (feats.tip is not None or feats.shadow is not None):
            centres = [f.tip for f in (feats.tip, feats.shadow) if f is not None]
            zoomed = self.zoom_segmenter.zoom_labels(frame, net_labels, centres, zoom_margin_px(size))
            labels, feats = self._features(zoomed, marks, fcfg, size)
        gap = shadow_gap_px(labels, feats)
        if self.shadow_tip_bias_px and feats.shadow is not None and not feats.shadow.stub and not retinal:
            b = self.shadow_tip_bias_px * size / 1024.0
            feats = replace(feats, shadow=replace(feats.shadow, tip=feats.shadow.tip - b * feats.shadow.direction))
        if self._sector is not None and feats.shadow is not None and feats.tip is not None:
            sh, tip = feats.shadow, feats.tip
            d = self._sector.direction(tip.direction, tip.tip, marks.light_tip, sh.direction, sh.stub)
            feats = replace(feats, shadow=replace(sh, direction=d))
        t3 = time.perf_counter()
        tm = self.timings
        tm["segment"] += t2 - t1
        tm["features"] += t3 - t2
        tm["frames"] += 1
        obs = observation_from_features(feats, marks, size, shadow_gap_px=gap)
        return replace(obs, joints=joints) if joints is not None else obs

    def _features(self, labels: np.ndarray, marks, fcfg: FeatureConfig, size: int):
        """(labels as extracted from, features) of a frame's net labels with the options in use."""
        occ = None
        if self.static_target_shadow:
            labels, occ = self._static_target_shadow(labels, marks, size)
        elif fcfg.hidden_cap:
            self._take_target_shadow_region(labels, marks, size)
        feats = extract_features(labels, marks.trocar, fov=self._fov, cfg=fcfg, blobs=False, shadow_occluder=occ,
                                 light_tip=marks.light_tip, cover=self._ts_region if fcfg.hidden_cap else None)
        return labels, feats

    def _take_target_shadow_region(self, labels: np.ndarray, marks, size: int) -> None:
        """On the first frame after the marks: the target shadow's region (its component at the marked point,
        dilated by 4 px at 1024), which stays while the light and the target do; None if the frame shows none."""
        if self._ts_taken:
            return
        self._ts_taken = True
        s = size / 1024.0
        region = target_shadow_region(labels, marks.target_shadow, 40.0 * s)
        if region is not None:
            k = max(int(round(4.0 * s)), 1)
            self._ts_region = cv2.dilate(region.astype(np.uint8), np.ones((2 * k + 1, 2 * k + 1), np.uint8)) > 0

    def _static_target_shadow(self, labels: np.ndarray, marks, size: int):
        """``static_target_shadow``: (labels with the cannula shadow's claimed pixels, its extra occluder)."""
        self._take_target_shadow_region(labels, marks, size)
        if self._ts_region is None:
            return labels, labels == TARGET
        labels = claim_for_cannula_shadow(labels, self._ts_region)
        return labels, self._ts_region | (labels == TARGET)


def shadow_gap_px(labels: np.ndarray, feats, min_px: int = 20) -> float | None:
    """Image distance (px) from the cannula tip to the nearest pixel of a cannula-shadow component of at
    least ``min_px`` pixels, when the masks show the tip and such a component but no shadow tip (the robust
    wrapper's shadow guard, servo's merged-shadow state); else None. Smaller specks are no shadow: one
    mislabelled pixel beside the tip held the paper's guard backing out until the cannula left the view."""
    if feats.tip is None or feats.shadow is not None:
        return None
    found = box_components(labels == CANNULA_SHADOW)
    if found is None:
        return None
    (y0, x0), _, lab, stats = found
    big = np.flatnonzero(stats[1:, cv2.CC_STAT_AREA] >= min_px) + 1
    if big.size == 0:
        return None
    rows, cols = np.nonzero(np.isin(lab, big))
    return float(np.sqrt(((cols + x0 - feats.tip.tip[0]) ** 2 + (rows + y0 - feats.tip.tip[1]) ** 2).min()))


__all__ = ["LearnedPerception", "LearnedPerceptionError", "SegmenterError", "resolve_checkpoint", "shadow_gap_px"]
