"""The perception interface shared by oracle and learned perception."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from eyels.perception.observation import Observation
from eyels.scene import Scene


class Perception(Protocol):
    """Turns the current simulated scene into an :class:`Observation` (image space only).

    ``reset`` is called once per episode (hand marks are taken there); ``observe`` once per step
    with the scene at the robot's current pose. Oracle perception projects the scene exactly;
    learned perception renders a frame and reads it with the segmenter. Neither leaks 3-D truth
    into the Observation.
    """

    def reset(self, scene: Scene, rng: np.random.Generator) -> None: ...

    def observe(self, scene: Scene, rng: np.random.Generator) -> Observation: ...
