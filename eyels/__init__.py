"""EyeLS: a shadow-guided instrument landing system for robotic eye surgery.

The package follows the data (docs/ARCHITECTURE.md): ``geometry`` and ``contracts`` → ``scene`` (3-D truth) →
``render`` (microscope frames and labels) → ``sim`` (the environment ``EyeLS/Landing-v0``, the boundary no 3-D
truth crosses) → ``perception`` (frame → Observation) → ``control`` (decide) → ``runner`` / ``closed_loop``
(episodes, metrics, reports) → ``studies`` and ``train``.

``import eyels`` registers the environment: ``gymnasium.make("EyeLS/Landing-v0")``.
"""

import gymnasium

__version__ = "0.1.0"

if "EyeLS/Landing-v0" not in gymnasium.registry:
    gymnasium.register(id="EyeLS/Landing-v0", entry_point="eyels.sim.env:EyeEnv")
