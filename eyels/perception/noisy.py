"""A perception wrapper for the robustness sweeps: seeded Gaussian keypoint noise and dropped frames.

``NoisyPerception(inner, noise_px, drop_prob, shadow_drop_prob, dir_noise_deg)`` wraps any
:class:`eyels.perception.base.Perception`. Per observed frame, in this order:

- with probability ``drop_prob`` the frame is dropped: cannula and shadow both missing (``None``),
  ``info["dropped"] = True`` (a frame the segmenter could not read);
- otherwise, with probability ``shadow_drop_prob``, the cannula shadow alone is missing;
- every measured keypoint left (cannula tip, shadow tip) gets isotropic Gaussian noise of std
  ``noise_px`` (px **of the actual frame**, like ``mark_error_px``), and each direction a Gaussian
  rotation of std ``dir_noise_deg``.

Hand marks (target, target shadow, light tip, trocar) are untouched: they are marked once per episode
(``mark_error_px`` of the oracle models their error). The noise comes from a generator spawned from
the episode rng at :meth:`reset`, so the same episode seed gives the same noisy observations, and
the episode rng's own stream (robot noise) is not consumed.

In the closed loop the keys ``perception.noise_px``, ``perception.drop_prob``,
``perception.shadow_drop_prob`` and ``perception.dir_noise_deg`` (config group ``noise``, merged into
``perception``) select it: :func:`wrap_from_config` pops them and wraps only when one is non-zero, so
a noise-free run is bit-identical to the unwrapped perception.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from eyels.config_keys import check_ranges, num
from eyels.contracts import HandMarks, Observation, TaskSpec

@dataclass(frozen=True)
class NoiseConfig:
    """The perception-config keys this wrapper owns (popped before the inner perception is built)."""

    noise_px: float = num(0.0, 0.0, 50.0, "px")  # Gaussian std of the tip and shadow-tip keypoints (px of the frame)
    drop_prob: float = num(0.0, 0.0, 1.0)  # probability a frame is dropped (cannula and shadow both missing)
    shadow_drop_prob: float = num(0.0, 0.0, 1.0)  # probability the cannula shadow alone is missing
    dir_noise_deg: float = num(0.0, 0.0, 45.0, "deg")  # Gaussian std of the tip / shadow direction
    outlier_prob: float = num(0.0, 0.0, 1.0)  # probability a keypoint (tip or shadow tip) jumps for one frame ...
    outlier_px: float = num(80.0, 20.0, 1000.0, "px")  # ... by 20 px to this much, in a random direction
    fail_prob: float = num(0.0, 0.0, 1.0)  # probability the perception raises on a frame (PerceptionFault)


NOISE_KEYS = tuple(f.name for f in fields(NoiseConfig))


class NoisyPerceptionError(ValueError):
    """A noise option out of range."""


class PerceptionFault(RuntimeError):
    """An injected perception failure (``fail_prob``): the closed loop must end the episode lost, not move blind."""


def _check(cond: bool, name: str, value, allowed: str) -> None:
    if not cond:
        raise NoisyPerceptionError(f"perception.{name} = {value!r} is out of range: {allowed}")


class NoisyPerception:
    """Wraps ``inner`` and corrupts its measured keypoints (see the module doc). Attributes the closed
    loop reads from a perception (``trocar``, ``probe_span_deg``, ``set_trocar``, ...) pass through."""

    def __init__(self, inner, noise_px: float = 0.0, drop_prob: float = 0.0, shadow_drop_prob: float = 0.0,
                 dir_noise_deg: float = 0.0, outlier_prob: float = 0.0, outlier_px: float = 80.0,
                 fail_prob: float = 0.0):
        check_ranges(NoiseConfig(noise_px, drop_prob, shadow_drop_prob, dir_noise_deg, outlier_prob, outlier_px,
                                 fail_prob), "perception", NoisyPerceptionError)
        self.outlier_prob, self.outlier_px, self.fail_prob = float(outlier_prob), float(outlier_px), float(fail_prob)
        self.inner = inner
        self.noise_px = float(noise_px)
        self.drop_prob = float(drop_prob)
        self.shadow_drop_prob = float(shadow_drop_prob)
        self.dir_noise_deg = float(dir_noise_deg)
        self._rng: np.random.Generator | None = None

    def __getattr__(self, name):
        if name == "inner":  # not set yet (unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.inner, name)

    def reset(self, task: TaskSpec, marks: HandMarks | None = None, rng: np.random.Generator | None = None) -> None:
        """Reset the inner perception and spawn this episode's noise stream from ``rng``."""
        self.inner.reset(task, marks, rng)
        self._rng = rng.spawn(1)[0] if rng is not None else np.random.default_rng(0)

    def observe(self, frame, joints, marks: HandMarks, **kw) -> Observation:
        if self._rng is None:
            raise NoisyPerceptionError("NoisyPerception.observe before reset: call reset(task, marks, rng) first")
        return self.corrupt(self.inner.observe(frame, joints, marks, **kw))

    def corrupt(self, obs: Observation) -> Observation:
        """The noisy version of ``obs`` (draws from this episode's noise stream)."""
        rng = self._rng
        u = rng.random(2)
        if u[0] < self.drop_prob:
            return replace(obs, tip=None, tip_dir=None, shadow_tip=None, shadow_dir=None,
                           info={**obs.info, "dropped": True})
        info = obs.info
        sh, sh_dir = obs.shadow_tip, obs.shadow_dir
        if u[1] < self.shadow_drop_prob:
            sh, sh_dir = None, None
            info = {**info, "shadow_dropped": True}
        e = rng.normal(0.0, 1.0, 6)  # always drawn, so the stream does not depend on what is visible
        tip, tip_dir = obs.tip, obs.tip_dir
        if tip is not None:
            tip = np.asarray(tip, float) + self.noise_px * e[:2]
            tip_dir = _rotate(tip_dir, self.dir_noise_deg * e[4])
        if sh is not None:
            sh = np.asarray(sh, float) + self.noise_px * e[2:4]
            sh_dir = _rotate(sh_dir, self.dir_noise_deg * e[5])
        if self.outlier_prob > 0.0 and rng.random() < self.outlier_prob:  # (drawn only when on: streams unchanged)
            which, mag, ang = int(rng.integers(2)), rng.uniform(20.0, self.outlier_px), rng.uniform(0.0, 2 * math.pi)
            jump = mag * np.array([math.cos(ang), math.sin(ang)])
            if which == 0 and tip is not None:
                tip = np.asarray(tip, float) + jump
            elif which == 1 and sh is not None:
                sh = np.asarray(sh, float) + jump
        if self.fail_prob > 0.0 and rng.random() < self.fail_prob:
            raise PerceptionFault("the perception failed on this frame (an injected fault)")
        return replace(obs, tip=tip, tip_dir=tip_dir, shadow_tip=sh, shadow_dir=sh_dir, info=info)


def _rotate(d, angle_deg: float):
    if d is None or angle_deg == 0.0:
        return d
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([c * d[0] - s * d[1], s * d[0] + c * d[1]])


def split_noise(perception_cfg: dict) -> tuple[dict, dict]:
    """(inner perception config, noise options) from a plain perception config dict."""
    d = dict(perception_cfg)
    noise = {k: d.pop(k) for k in NOISE_KEYS if k in d}
    return d, noise


#: the options that switch the wrapper on (the others only shape what they switch on)
ACTIVE_KEYS = ("noise_px", "drop_prob", "shadow_drop_prob", "dir_noise_deg", "outlier_prob", "fail_prob")


def noise_on(noise: dict) -> bool:
    """Does this perception config (or its noise options) ask for any corruption?"""
    return any(float(noise.get(k) or 0.0) for k in ACTIVE_KEYS)


def wrap_from_config(perception, noise: dict):
    """``perception`` wrapped in :class:`NoisyPerception` when any noise option is non-zero, else as is."""
    noisy = NoisyPerception(perception, **{k: v for k, v in (noise or {}).items() if v is not None})  # validates
    if noise_on(noise or {}):
        return noisy
    return perception

__all__ = ["NOISE_KEYS", "NoisyPerception", "NoisyPerceptionError", "PerceptionFault", "split_noise",
           "wrap_from_config"]
