"""Disturbances of the simulated world (``disturb=``): eye motion, the light probe drifting or moved, corrupted frames.

Each is off at its default. They act on the world and the sensor, never on a controller:

- **eye motion**: the eye (and the instruments in it) moves against the microscope: every image point shifts by the
  eye's displacement, the surgeon's hand marks (taken at reset) do not. A physiological sway (``eye_amp_mm`` at
  ``eye_freq_hz``, the loop running at ``frame_rate_hz``) and a jump of ``eye_jump_mm`` at a random step in
  ``jump_steps``, each in a direction drawn per episode. mm in the eye's plane; the image shift is that × the camera's
  px per mm at the eye's centre.
- **light drift**: the light probe's joints creep ``light_drift_deg`` per step (azimuth and polar, a direction drawn
  per episode); its joint readings and the marks do not show it (a hand-held probe).
- **light moved**: at a random step in ``jump_steps`` the light probe's joints move by ``light_jump_deg`` (an assistant
  repositions it); the readings show it and the surgeon marks again.
- **corrupted frames**: with probability ``frame_fault_prob`` a frame is black, saturated, heavily blurred or torn (its
  lower half from the frame before). The oracle perception reads no frame: this one acts on learned perception only.

The draws come from their own generator (seeded by the run's seed and the episode), so a run with every disturbance
off is the run without this module.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from eyels.config_keys import check_ranges, known_fields, num

FRAME_FAULTS = ("black", "saturated", "blur", "torn")


class DisturbConfigError(ValueError):
    """A disturbance setting out of range."""


@dataclass(frozen=True)
class DisturbConfig:
    """``disturb``: mm, degrees, Hz, steps; each off at 0."""

    eye_amp_mm: float = num(0.0, 0.0, 1.0, "mm")  # physiological sway amplitude
    eye_freq_hz: float = num(0.25, 0.01, 5.0, "Hz")
    frame_rate_hz: float = num(10.0, 1.0, 1000.0, "Hz")  # frames (controller steps) per second
    eye_jump_mm: float = num(0.0, 0.0, 2.0, "mm")  # a jump of the eye at a random step
    light_drift_deg: float = num(0.0, 0.0, 1.0, "deg per step")  # the light probe's unseen creep
    light_jump_deg: float = num(0.0, 0.0, 30.0, "deg")  # the light probe moved once (readings and marks follow)
    jump_min_step: int = num(5, 0, 10_000, integer=True)  # jumps happen at a step drawn in [min, max]
    jump_max_step: int = num(40, 0, 10_000, integer=True)
    frame_fault_prob: float = num(0.0, 0.0, 1.0)  # a frame black, saturated, blurred or torn

    def validate(self) -> "DisturbConfig":
        check_ranges(self, "disturb", DisturbConfigError)
        if self.jump_min_step > self.jump_max_step:
            raise DisturbConfigError(f"disturb.jump_min_step = {self.jump_min_step} is out of range: "
                                     f"[0, jump_max_step = {self.jump_max_step}]")
        return self

    @property
    def active(self) -> bool:
        return any(getattr(self, k) > 0 for k in ("eye_amp_mm", "eye_jump_mm", "light_drift_deg", "light_jump_deg",
                                                  "frame_fault_prob"))


def disturb_config_from(mapping) -> DisturbConfig:
    """:class:`DisturbConfig` from a mapping (Hydra's ``cfg.disturb``); unknown keys fail by name."""
    if isinstance(mapping, DisturbConfig):
        return mapping.validate()
    d, _ = known_fields(DisturbConfig, mapping, "disturb", DisturbConfigError)
    return DisturbConfig(**d).validate()


@dataclass(frozen=True)
class EpisodeDisturbance:
    """One episode's draws: directions (unit 2-vectors), the sway's phase, the jumps' step."""

    eye_dir: tuple = (1.0, 0.0)
    eye_phase: float = 0.0
    jump_dir: tuple = (1.0, 0.0)
    jump_step: int = 0
    light_dir: tuple = (1.0, 0.0)  # (azimuth, polar) of the drift and of the jump


def draw(cfg: DisturbConfig, rng: np.random.Generator) -> EpisodeDisturbance:
    def unit():
        a = float(rng.uniform(0.0, 2.0 * math.pi))
        return (math.cos(a), math.sin(a))

    return EpisodeDisturbance(unit(), float(rng.uniform(0.0, 2.0 * math.pi)), unit(),
                              int(rng.integers(cfg.jump_min_step, cfg.jump_max_step + 1)), unit())


def eye_shift_mm(cfg: DisturbConfig, ep: EpisodeDisturbance, step: int) -> tuple[float, float]:
    """The eye's displacement (mm, camera x and y) at ``step``."""
    s = cfg.eye_amp_mm * math.sin(2.0 * math.pi * cfg.eye_freq_hz * step / cfg.frame_rate_hz + ep.eye_phase)
    j = cfg.eye_jump_mm if cfg.eye_jump_mm > 0 and step >= ep.jump_step else 0.0
    return (s * ep.eye_dir[0] + j * ep.jump_dir[0], s * ep.eye_dir[1] + j * ep.jump_dir[1])


def shift_image(img: np.ndarray, dx: float, dy: float, nearest: bool = False) -> np.ndarray:
    """``img`` translated by (dx, dy) px (col, row); what enters is black (label 0)."""
    import cv2  # (cv2 is albumentations' dependency; imported here so the oracle path never needs it)

    M = np.float32([[1, 0, dx], [0, 1, dy]])
    h, w = img.shape[:2]
    flags = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    return cv2.warpAffine(img, M, (w, h), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def corrupt(img: np.ndarray, kind: str, prev: np.ndarray | None) -> np.ndarray:
    """A corrupted copy of ``img`` (uint8 H×W×3): ``black``, ``saturated``, ``blur`` (σ = 2 % of the width) or ``torn``
    (its lower half from ``prev``, the frame before)."""
    import cv2

    if kind == "black":
        return np.zeros_like(img)
    if kind == "saturated":
        return np.clip(img.astype(np.int32) * 4 + 60, 0, 255).astype(np.uint8)
    if kind == "blur":
        return cv2.GaussianBlur(img, (0, 0), 0.02 * img.shape[1])
    if kind == "torn":
        out = img.copy()
        if prev is not None:
            h = img.shape[0] // 2
            out[h:] = prev[h:]
        return out
    raise ValueError(f"corrupt: unknown kind {kind!r}; allowed {FRAME_FAULTS}")
