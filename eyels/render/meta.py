"""The per-frame metadata record: the full scene, the keypoints and label statistics.

``frame_meta`` writes it; ``scene_from_meta`` / ``keypoints_from_meta`` read it back so anyone can
re-derive every keypoint from the recorded scene and compare.
"""

from __future__ import annotations

import numpy as np

from eyels import geometry as g
from eyels.render.objects import CLASS_NAMES, KEYPOINT_NAMES, Keypoint, keypoints
from eyels.scene import Scene


def frame_meta(frame, image_rel: str, mask_rel: str) -> dict:
    """The metadata record of one frame (scene, poses, keypoints, plus label statistics).

    Fields: ``image``, ``mask`` (paths relative to the dataset folder), ``camera`` {z_mm, focal_px, size},
    ``light`` [x, y, z], ``light_probe`` {...}, ``rcm``, ``pose`` {r_mm, azimuth_deg, polar_deg},
    ``target`` {xyz, kind}, ``keypoints`` {name: {xy: [col, row], visible}}, ``tip_xyz``,
    ``shadow_tip_xyz``, ``target_shadow_xyz``, ``tip_clearance_mm``, ``class_pixels``, ...
    """
    sc: Scene = frame.scene
    d = {"image": str(image_rel), "mask": str(mask_rel)}
    d.update(sc.to_dict())
    d["keypoints"] = {k: frame.keypoints[k].to_dict() for k in KEYPOINT_NAMES}
    tip = sc.tip
    d["tip_xyz"] = [float(v) for v in tip]
    d["shadow_tip_xyz"] = [float(v) for v in g.shadow_point(sc.L, tip, sc.eye_radius)]
    t = np.asarray(sc.target.xyz, float)
    ts = t if sc.target.kind == "retinal" else g.shadow_point(sc.L, t, sc.eye_radius)
    d["target_shadow_xyz"] = [float(v) for v in ts]
    d["tip_clearance_mm"] = g.tip_clearance(tip, sc.eye_radius)
    d["shaft_clearance_mm"] = g.shaft_clearance(np.asarray(sc.rcm), tip, sc.eye_radius)
    counts = np.bincount(frame.mask.reshape(-1), minlength=len(CLASS_NAMES))
    d["class_pixels"] = {name: int(counts[i]) for i, name in enumerate(CLASS_NAMES)}
    if frame.info:
        d["render"] = frame.info
    return d


def scene_from_meta(rec: dict) -> Scene:
    """The :class:`Scene` recorded in a metadata line (validated)."""
    return Scene.from_dict(rec)


def keypoints_from_meta(rec: dict) -> dict[str, Keypoint]:
    """Recompute the keypoints from the recorded scene (pure geometry)."""
    return keypoints(scene_from_meta(rec))
