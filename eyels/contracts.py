"""The contracts between the simulator, perception and control (docs/ARCHITECTURE.md, "Contracts").

Every type here is plain data, in image pixels (col, row), millimetres and degrees:

- :class:`HandMarks`: what the surgeon marks on the screen (target, target shadow, light-probe tip, trocars);
- :class:`TaskSpec`: what the surgeon states at the start (the target's kind) and the view's geometry;
- :class:`Observation`: what perception reports of one frame, plus the joint readings and the marks;
- :class:`Command`: what a controller asks of the two instruments in one frame, plus its verdict.

No 3-D truth crosses these: the simulator fills them from its scene, a real system from its camera, its robots
and the surgeon.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np

Px = np.ndarray  # shape (2,), (col, row) in pixels
Joints = tuple[float, float, float]  # (r mm, azimuth deg, polar deg) about the instrument's trocar


class TargetKind(str, enum.Enum):
    """A target in the vitreous (``floating``, its shadow apart) or on the retina (``retinal``, one mark)."""

    FLOATING = "floating"
    RETINAL = "retinal"


class ShadowQuality(str, enum.Enum):
    """How the cannula-shadow tip of an Observation was placed.

    ``FULL``: from its cap's fit (a depth measurement). The others are *stubs*, placed without a full cap fit: a
    presence cue, biased by 1–4 px: ``RIM`` (the cap of a shadow entering the view at its rim), ``LIGHT_LINE`` (the
    band's crossing with the line from the light tip through the cannula tip), ``LIGHT_LINE_CAP`` (a cap with no band,
    centred on that line), ``HIDDEN_CAP`` (a cap hidden by the target or its shadow: the band on that line).
    ``NONE``: no shadow tip.
    """

    NONE = "none"
    FULL = "full"
    RIM = "rim"
    LIGHT_LINE = "light_line"
    LIGHT_LINE_CAP = "light_line_cap"
    HIDDEN_CAP = "hidden_cap"

    @property
    def stub(self) -> bool:
        return self not in (ShadowQuality.NONE, ShadowQuality.FULL)


@dataclass(frozen=True)
class HandMarks:
    """Hand-marked image points (col, row) px; they may lie outside the frame. A retinal target is one mark:
    ``target_shadow`` is then ``target`` itself. ``light_trocar``: the light probe's trocar (None: not marked)."""

    target: Px
    target_shadow: Px
    light_tip: Px
    trocar: Px
    light_trocar: Px | None = None


@dataclass(frozen=True)
class View:
    """The microscope's frame: ``size`` px square, and its circular field of view (centre and radius, px)."""

    size: int
    fov_center: tuple[float, float]
    fov_radius_px: float


@dataclass(frozen=True)
class TaskSpec:
    """What is fixed for an episode before the first motion: the target's kind as the surgeon states it, the view,
    and the two robots' registration: the light probe's trocar in the cannula trocar's frame (mm; None: unknown),
    which keeps the instruments apart from their joint readings. Controllers read the kind from here, never from the
    marks."""

    kind: TargetKind
    view: View
    light_trocar_mm: tuple[float, float, float] | None = None

    @property
    def retinal(self) -> bool:
        return self.kind is TargetKind.RETINAL


@dataclass(frozen=True)
class Observation:
    """Image-space measurements of one frame (pixels) plus the hand marks and the joint readings.

    ``tip_dir`` / ``shadow_dir`` are unit image vectors pointing along the cannula (resp. its shadow) towards
    its tip. A ``None`` means "not visible in this frame", never a guess. ``joints`` are the cannula robot's own
    readings (r mm, azimuth deg, polar deg), ``light_joints`` the light probe's; never 3-D scene truth.
    ``shadow_quality``: how the shadow tip was placed (None: not said, a full fit when there is a tip); ``shadow_gap_px``: with the tip seen but no shadow tip, the
    distance from the tip to the nearest shadow pixels (the masks' share of a shadow merged with the cannula).
    """

    size: int
    tip: Px | None
    tip_dir: Px | None
    shadow_tip: Px | None
    shadow_dir: Px | None
    target: Px
    target_shadow: Px
    light_tip: Px
    trocar: Px
    joints: Joints | None = None
    info: dict = field(default_factory=dict)
    shadow_quality: ShadowQuality | None = None
    shadow_gap_px: float | None = None
    light_joints: Joints | None = None
    light_trocar: Px | None = None

    @property
    def shadow_stub(self) -> bool:
        """Is the shadow tip a stub (placed without its cap's full fit)?"""
        return self.shadow_tip is not None and self.shadow_quality is not None and self.shadow_quality.stub

    @property
    def cannula_visible(self) -> bool:
        return self.tip is not None and self.tip_dir is not None

    @property
    def shadow_visible(self) -> bool:
        return self.shadow_tip is not None and self.shadow_dir is not None


@dataclass(frozen=True)
class Command:
    """One frame's step motion (mm, degrees) plus the controller's verdict.

    Signs: ``d_r_mm`` > 0 inserts the cannula (ΔR in), ``d_polar_deg`` > 0 turns it down towards the retina
    (ΔV down), ``d_azimuth_deg`` > 0 turns it counter-clockwise seen from the microscope (ΔH, about +z from +x).
    ``light`` is a step of the light probe's joints (Δr mm, Δazimuth deg, Δpolar deg), or None. ``arrive`` is the
    paper's StartiOCT (the episode ends in success); ``abort`` a reason string when the controller gives up
    (outcome ``lost``); ``phase`` names the branch that produced it.
    """

    d_r_mm: float = 0.0
    d_polar_deg: float = 0.0
    d_azimuth_deg: float = 0.0
    arrive: bool = False
    abort: str | None = None
    phase: str = ""
    light: tuple[float, float, float] | None = None

    @property
    def is_motion(self) -> bool:
        return self.d_r_mm != 0.0 or self.d_polar_deg != 0.0 or self.d_azimuth_deg != 0.0

    def label(self) -> str:
        """Short human-readable form for overlays and logs, e.g. ``'R+ V- H+ [insert]'``."""
        if self.arrive:
            return "StartiOCT [arrive]"
        if self.abort:
            return f"abort: {self.abort}"
        parts = [f"{ax}{'+' if v > 0 else '-'}" for ax, v in
                 (("R", self.d_r_mm), ("V", self.d_polar_deg), ("H", self.d_azimuth_deg)) if v != 0.0]
        if self.light is not None and any(self.light):
            parts.append("light")
        return (" ".join(parts) or "hold") + (f" [{self.phase}]" if self.phase else "")


HOLD = Command(phase="hold")
