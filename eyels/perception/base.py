"""The perception interface shared by every perception: a frame, joint readings and hand marks in."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from eyels.contracts import HandMarks, Joints, Observation, TaskSpec


class Perception(Protocol):
    """Turns one frame into an :class:`~eyels.contracts.Observation` (image space only).

    ``reset`` is called at an episode's start and whenever the hand marks change (the light probe moved);
    ``observe`` once per frame. Learned perception segments the frame; the oracle (on the simulator's side,
    privileged) projects the environment's scene exactly and ignores the frame.
    """

    def reset(self, task: TaskSpec, marks: HandMarks | None = None, rng: np.random.Generator | None = None) -> None: ...

    def observe(self, frame: np.ndarray | None, joints: Joints | None, marks: HandMarks) -> Observation: ...
