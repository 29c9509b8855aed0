"""The RCM robot: the small interface a real driver implements, and a simulated one.

A cannula pose is (insertion r mm, azimuth deg, polar deg) about the fixed trocar (docs/ARCHITECTURE.md, Frames). The
simulated robot executes step :class:`~eyels.contracts.Command` s, clamps them to its joint
limits, and can add actuation noise (relative, per executed step), backlash (dead band on direction
reversal, per axis) and latency (a command takes effect ``latency_frames`` frames later).
Plain floats on the hot path.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from eyels import geometry as g
from eyels.contracts import Command
from eyels.config_keys import known_fields


class RobotConfigError(ValueError):
    """A robot config value out of range."""


@dataclass(frozen=True)
class JointLimits:
    """Joint ranges: insertion depth r (mm) and polar angle (deg, downward from horizontal).

    The default r_max is the eye's diameter, so every point inside the eye is within reach of a
    trocar on the sphere (a shorter limit makes far targets unreachable: stalls that are not the
    controller's).
    """

    r_min_mm: float = 0.5
    r_max_mm: float = 24.0
    polar_min_deg: float = -30.0
    polar_max_deg: float = 89.0

    def validate(self) -> "JointLimits":
        if not 0.0 <= self.r_min_mm < self.r_max_mm:
            raise RobotConfigError(f"robot.r_min_mm/r_max_mm = {self.r_min_mm}/{self.r_max_mm}: "
                                   "need 0 ≤ r_min_mm < r_max_mm")
        if not -90.0 <= self.polar_min_deg < self.polar_max_deg <= 90.0:
            raise RobotConfigError(f"robot.polar_min_deg/polar_max_deg = {self.polar_min_deg}/"
                                   f"{self.polar_max_deg}: need -90 ≤ min < max ≤ 90 deg")
        return self


@dataclass(frozen=True)
class RobotConfig:
    """The ``robot`` block of the closed-loop config. Noise is the relative std of each executed
    step; backlash is the dead band (mm / deg) lost on a direction reversal; latency in frames."""

    r_min_mm: float = 0.5
    r_max_mm: float = 24.0
    polar_min_deg: float = -30.0
    polar_max_deg: float = 89.0
    noise_frac: float = 0.0
    backlash_r_mm: float = 0.0
    backlash_deg: float = 0.0
    latency_frames: int = 0
    stall_prob: float = 0.0  # per step, the chance that one joint (drawn at random) stalls ...
    stall_frames: int = 0  # ... for this many steps (its commands ignored)

    @property
    def limits(self) -> JointLimits:
        return JointLimits(self.r_min_mm, self.r_max_mm, self.polar_min_deg, self.polar_max_deg)

    def validate(self) -> "RobotConfig":
        self.limits.validate()
        if not 0.0 <= self.noise_frac <= 1.0:
            raise RobotConfigError(f"robot.noise_frac = {self.noise_frac}: allowed [0, 1]")
        if not (0.0 <= self.backlash_r_mm <= 1.0 and 0.0 <= self.backlash_deg <= 5.0):
            raise RobotConfigError(f"robot.backlash_r_mm/backlash_deg = {self.backlash_r_mm}/{self.backlash_deg}: "
                                   "allowed [0, 1] mm / [0, 5] deg")
        if not (0.0 <= self.stall_prob <= 1.0 and isinstance(self.stall_frames, int) and 0 <= self.stall_frames <= 100):
            raise RobotConfigError(f"robot.stall_prob/stall_frames = {self.stall_prob}/{self.stall_frames!r}: "
                                   "allowed [0, 1] / integer [0, 100]")
        if not (isinstance(self.latency_frames, int) and 0 <= self.latency_frames <= 100):
            raise RobotConfigError(f"robot.latency_frames = {self.latency_frames!r}: allowed integer [0, 100]")
        return self


def robot_config_from(mapping: Mapping | None) -> RobotConfig:
    """:class:`RobotConfig` from a mapping (e.g. Hydra's ``cfg.robot``); unknown keys fail by name."""
    d, known = known_fields(RobotConfig, mapping, "robot", RobotConfigError)
    out = {}
    for k, v in d.items():
        if k in ("latency_frames", "stall_frames"):
            if isinstance(v, bool) or int(v) != v:
                raise RobotConfigError(f"robot.{k} = {v!r}: allowed integer [0, 100]")
            out[k] = int(v)
        else:
            out[k] = float(v)
    return RobotConfig(**out).validate()


class RobotInterface(Protocol):
    """What the closed loop needs from a robot; a real RCM driver implements the same three things."""

    @property
    def limits(self) -> JointLimits: ...

    def joints(self) -> tuple[float, float, float]:
        """Current joint readings (r mm, azimuth deg, polar deg)."""
        ...

    def move(self, command: Command) -> None:
        """Execute one step motion (blocking until done, or queued with the robot's latency)."""
        ...


class _Backlash:
    """Dead band of width ``b`` between the motor side ``m`` and the joint ``q`` of one axis."""

    __slots__ = ("b", "m", "q")

    def __init__(self, q: float, b: float):
        self.b, self.m, self.q = b, q, q  # start engaged at neither end: the first move takes up b/2

    def step(self, dm: float) -> float:
        self.m += dm
        half = 0.5 * self.b
        if self.m - self.q > half:
            self.q = self.m - half
        elif self.q - self.m > half:
            self.q = self.m + half
        return self.q


class SimRobot:
    """A simulated RCM robot holding the cannula's pose about a fixed trocar ``rcm`` (mm).

    ``move`` applies a command's steps (with noise, backlash, latency) and clamps r and polar to
    ``limits``; ``clamped_steps`` counts the moves a limit cut short. The trocar never moves.
    """

    def __init__(self, rcm, pose: g.Pose, limits: JointLimits | None = None, noise_frac: float = 0.0,
                 backlash_r_mm: float = 0.0, backlash_deg: float = 0.0, latency_frames: int = 0,
                 rng: np.random.Generator | None = None, stall_prob: float = 0.0, stall_frames: int = 0):
        self.rcm = tuple(float(v) for v in rcm)
        self._limits = (limits or JointLimits()).validate()
        if (noise_frac > 0 or stall_prob > 0) and rng is None:
            raise RobotConfigError("SimRobot: noise_frac or stall_prob > 0 needs an rng")
        self.stall_prob, self.stall_frames = float(stall_prob), int(stall_frames)
        self._stall = [0, 0, 0]  # steps each joint (r, polar, azimuth) stays stalled
        self.noise_frac = float(noise_frac)
        self.rng = rng
        lim = self._limits
        self.r = min(max(float(pose.r_mm), lim.r_min_mm), lim.r_max_mm)
        self.az = float(pose.azimuth_deg)
        self.polar = min(max(float(pose.polar_deg), lim.polar_min_deg), lim.polar_max_deg)
        self._bl = None
        if backlash_r_mm > 0 or backlash_deg > 0:
            self._bl = (_Backlash(self.r, backlash_r_mm), _Backlash(self.az, backlash_deg),
                        _Backlash(self.polar, backlash_deg))
        self._queue: deque | None = deque([None] * latency_frames) if latency_frames > 0 else None
        self.clamped_steps = 0

    @classmethod
    def from_config(cls, cfg: RobotConfig, rcm, pose: g.Pose, rng: np.random.Generator | None = None) -> "SimRobot":
        return cls(rcm, pose, cfg.limits, cfg.noise_frac, cfg.backlash_r_mm, cfg.backlash_deg, cfg.latency_frames,
                   rng, cfg.stall_prob, cfg.stall_frames)

    @property
    def limits(self) -> JointLimits:
        return self._limits

    def joints(self) -> tuple[float, float, float]:
        return self.r, self.az, self.polar

    @property
    def pose(self) -> g.Pose:
        return g.Pose(self.r, self.az, self.polar)

    def tip(self) -> tuple[float, float, float]:
        """Cannula tip (mm) at the current pose."""
        th, ph = math.radians(self.az), math.radians(self.polar)
        cp = math.cos(ph)
        return (self.rcm[0] + self.r * cp * math.cos(th), self.rcm[1] + self.r * cp * math.sin(th),
                self.rcm[2] - self.r * math.sin(ph))

    def move(self, command: Command) -> None:
        """Execute a :class:`~eyels.contracts.Command`'s cannula step."""
        self.move_joints(command.d_r_mm, command.d_polar_deg, command.d_azimuth_deg)

    def move_joints(self, dr: float, dp: float, dh: float) -> None:
        """Execute one step: Δr mm, Δpolar deg, Δazimuth deg (with noise, backlash, latency; clamped to the limits)."""
        if self._queue is not None:
            self._queue.append((dr, dp, dh))
            step = self._queue.popleft()
            if step is None:
                return
            dr, dp, dh = step
        if self.stall_prob > 0.0:
            if self.rng.random() < self.stall_prob:
                self._stall[int(self.rng.integers(3))] = self.stall_frames
            steps = [dr, dp, dh]
            for i in range(3):
                if self._stall[i] > 0:
                    steps[i], self._stall[i] = 0.0, self._stall[i] - 1
            dr, dp, dh = steps
        if dr == 0.0 and dp == 0.0 and dh == 0.0:
            return
        if self.noise_frac > 0.0:
            e = self.rng.normal(0.0, self.noise_frac, 3)
            dr, dp, dh = dr * (1.0 + e[0]), dp * (1.0 + e[1]), dh * (1.0 + e[2])
        if self._bl is None:
            r, az, polar = self.r + dr, self.az + dh, self.polar + dp
        else:
            r, az, polar = self._bl[0].step(dr), self._bl[1].step(dh), self._bl[2].step(dp)
        lim = self._limits
        rc = min(max(r, lim.r_min_mm), lim.r_max_mm)
        pc = min(max(polar, lim.polar_min_deg), lim.polar_max_deg)
        if rc != r or pc != polar:
            self.clamped_steps += 1
            if self._bl is not None:  # the motor side stops at the limit too
                self._bl[0].m += rc - r
                self._bl[0].q = rc
                self._bl[2].m += pc - polar
                self._bl[2].q = pc
        self.r, self.az, self.polar = rc, az, pc
