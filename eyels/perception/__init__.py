"""Perception: frames (or the scene's exact projections) → :class:`Observation`."""

from eyels.perception.observation import Observation

__all__ = ["Observation"]
