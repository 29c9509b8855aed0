"""EyeLS: a shadow-guided instrument landing system for robotic eye surgery.

The package follows the data: ``geometry`` and ``scene`` (3-D truth) → ``render`` (microscope
frames and labels) → ``perception`` (Observation) → ``control`` (decide) → ``robot`` (step motions)
→ ``closed_loop`` (episodes, metrics, reports).
"""

__version__ = "0.1.0"
