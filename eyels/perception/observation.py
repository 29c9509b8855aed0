"""The Observation: everything one frame tells the controller, in image pixels only.

Perception (oracle or learned) fills the measured fields; the hand-marked fields (target, target
shadow, light-probe tip, trocar) come from what a surgeon marks on the screen. A ``None`` means
"not visible in this frame" — never a guess. Pixel coordinates are (col, row) floats, OpenCV's
convention (DESIGN §2); they may lie outside the frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from eyels import geometry as g

Px = np.ndarray  # shape (2,), (col, row) in pixels


@dataclass(frozen=True)
class Observation:
    """Image-space measurements of one frame (pixels) plus the hand marks.

    ``tip_dir`` / ``shadow_dir`` are unit image vectors pointing along the cannula (resp. its shadow)
    towards its tip. ``joints`` are the robot's own joint readings (r mm, azimuth deg, polar deg)
    when a controller is allowed to use them; never 3-D scene truth.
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
    joints: tuple[float, float, float] | None = None
    info: dict = field(default_factory=dict)

    @property
    def cannula_visible(self) -> bool:
        return self.tip is not None and self.tip_dir is not None

    @property
    def shadow_visible(self) -> bool:
        return self.shadow_tip is not None and self.shadow_dir is not None


def marks_retinal(target, target_shadow, size: int, retinal_px: float = 1.0) -> bool:
    """Are the hand-marked target and target shadow within ``retinal_px`` (px at 1024) of each other in a
    ``size``-px frame: a retinal target (it lies on its own shadow)?"""
    d = float(np.hypot(*(np.asarray(target_shadow, float) - np.asarray(target, float))))
    return d <= float(retinal_px) * g.px_scale(int(size))


def without_stub_shadow(obs: Observation) -> Observation:
    """``obs`` with a rim-stub shadow (``info["shadow_stub"]``, placed from its cap alone) as not visible.

    For controllers that take the shadow tip as a depth measurement (servo, metric): a stub's tip lies
    1–4 px behind the true one, enough to put an extrapolated retina too low. Presence alone is what the
    paper's enabling shadow and the robust wrapper's guard need.
    """
    if not obs.info.get("shadow_stub"):
        return obs
    return replace(obs, shadow_tip=None, shadow_dir=None)
