"""Perception: frames (or the scene's exact projections) → :class:`Observation`."""

from eyels.contracts import Observation

__all__ = ["Observation"]
