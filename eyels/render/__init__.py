"""Procedural microscope frames with exact labels (class map + keypoints).

    from eyels.render import RenderConfig, Renderer
    frame = Renderer(RenderConfig()).render(scene, rng)
    frame.image, frame.mask, frame.keypoints

See :mod:`eyels.render.renderer` for how a frame is built and :mod:`eyels.render.objects` for the
geometry behind every label.
"""

from eyels.render.config import RenderConfig, RenderError, render_config_from
from eyels.render.meta import frame_meta, keypoints_from_meta, scene_from_meta
from eyels.render.objects import (
    CLASS_NAMES,
    KEYPOINT_NAMES,
    LIGHT_PROBE_RADIUS_MM,
    Keypoint,
    keypoints,
    target_flap,
)
from eyels.render.renderer import Frame, Renderer, render

__all__ = [
    "CLASS_NAMES", "KEYPOINT_NAMES", "LIGHT_PROBE_RADIUS_MM", "Frame", "Keypoint", "RenderConfig", "RenderError",
    "Renderer", "frame_meta", "keypoints", "keypoints_from_meta", "render", "render_config_from", "scene_from_meta",
    "target_flap",
]
