"""Helpers on the :class:`~eyels.contracts.Observation` every perception fills and every controller reads."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from eyels import geometry as g
from eyels.contracts import Observation


def marks_retinal(target, target_shadow, size: int, retinal_px: float = 1.0) -> bool:
    """Are the hand-marked target and target shadow within ``retinal_px`` (px at 1024) of each other in a
    ``size``-px frame: a retinal target (it lies on its own shadow)?"""
    d = float(np.hypot(*(np.asarray(target_shadow, float) - np.asarray(target, float))))
    return d <= float(retinal_px) * g.px_scale(int(size))


def without_stub_shadow(obs: Observation) -> Observation:
    """``obs`` with a stub shadow tip (``obs.shadow_stub``: placed without its cap's full fit) as not visible.

    For controllers that take the shadow tip as a depth measurement (servo, metric): a stub's tip lies
    1–4 px behind the true one, enough to put an extrapolated retina too low. Presence alone is what the
    paper's enabling shadow and the robust wrapper's guard need.
    """
    if not obs.shadow_stub:
        return obs
    return replace(obs, shadow_tip=None, shadow_dir=None)
