"""The motion command a controller issues each frame: one step along the RCM's spherical axes.

Signs (DESIGN §2): ``d_r_mm`` > 0 inserts the cannula (ΔR in), ``d_polar_deg`` > 0 turns it down
towards the retina (ΔV down), ``d_azimuth_deg`` > 0 turns it counter-clockwise seen from the
microscope (ΔH, about +z from +x). A command may combine the three axes.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Command:
    """One frame's step motion (mm, degrees) plus the controller's verdict.

    ``arrive`` is the paper's StartiOCT (the episode ends in success); ``abort`` is a reason string
    when the controller gives up (outcome ``lost``); ``phase`` names the branch that produced it.
    """

    d_r_mm: float = 0.0
    d_polar_deg: float = 0.0
    d_azimuth_deg: float = 0.0
    arrive: bool = False
    abort: str | None = None
    phase: str = ""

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
        return (" ".join(parts) or "hold") + (f" [{self.phase}]" if self.phase else "")


HOLD = Command(phase="hold")
