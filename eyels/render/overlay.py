"""Label overlays for looking at frames: class colours blended over the image, keypoint markers."""

from __future__ import annotations

import cv2
import numpy as np

from eyels.render.objects import KEYPOINT_NAMES

#: RGB colour of each class in overlays (background transparent)
CLASS_COLORS = np.array([[0, 0, 0], [0, 190, 255], [255, 0, 200], [0, 255, 0], [255, 255, 0]], np.uint8)
KEYPOINT_COLORS = {
    "cannula_tip": (0, 120, 255), "cannula_shadow_tip": (200, 0, 255), "target": (0, 200, 0),
    "target_shadow": (255, 200, 0), "light_tip": (255, 255, 255), "trocar": (255, 140, 0),
}
KEYPOINT_SHORT = {"cannula_tip": "tip", "cannula_shadow_tip": "shadow tip", "target": "target",
                  "target_shadow": "target shadow", "light_tip": "light", "trocar": "trocar"}


def colorize_mask(mask: np.ndarray) -> np.ndarray:
    """Class map → RGB image with the overlay colours."""
    return CLASS_COLORS[np.clip(mask, 0, len(CLASS_COLORS) - 1)]


def overlay(image: np.ndarray, mask: np.ndarray, keypoints: dict | None = None, alpha: float = 0.6,
            labels: bool = True, edges: bool = True) -> np.ndarray:
    """RGB image with the class map blended in, class outlines, and the keypoints marked.

    Visible keypoints are filled discs, hidden ones (inside the frame) crossed rings.
    """
    out = image.astype(np.float32).copy()
    m = mask > 0
    col = colorize_mask(mask).astype(np.float32)
    # lift dark pixels first so that the class colours read on shadows as well
    base = out[m] * 0.6 + 60.0
    out[m] = base * (1 - alpha) + col[m] * alpha
    out = np.clip(out, 0, 255).astype(np.uint8)
    n = image.shape[0]
    s = max(1, int(round(n / 512)))
    if edges:
        for c in range(1, len(CLASS_COLORS)):
            bm = (mask == c).astype(np.uint8)
            if bm.any():
                cnts, _ = cv2.findContours(bm, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
                cv2.drawContours(out, cnts, -1, tuple(int(v) for v in CLASS_COLORS[c]), s, cv2.LINE_AA)
    if keypoints:
        for name in KEYPOINT_NAMES:
            kp = keypoints.get(name)
            if kp is None:
                continue
            if name == "target_shadow" and "target" in keypoints and np.allclose(kp.xy, keypoints["target"].xy):
                continue  # a retinal target is its own shadow
            x, y = float(kp.xy[0]), float(kp.xy[1])
            if not (0 <= x < n and 0 <= y < n):
                continue
            c = KEYPOINT_COLORS[name]
            p = (int(round(x * 16)), int(round(y * 16)))
            if kp.visible:  # filled disc, white rim
                cv2.circle(out, p, 5 * s * 16, (255, 255, 255), -1, cv2.LINE_AA, shift=4)
                cv2.circle(out, p, 4 * s * 16, c, -1, cv2.LINE_AA, shift=4)
            else:  # hidden: a ring with a cross
                cv2.circle(out, p, 5 * s * 16, c, s, cv2.LINE_AA, shift=4)
                d = int(3.5 * s * 16)
                cv2.line(out, (p[0] - d, p[1] - d), (p[0] + d, p[1] + d), c, s, cv2.LINE_AA, shift=4)
                cv2.line(out, (p[0] - d, p[1] + d), (p[0] + d, p[1] - d), c, s, cv2.LINE_AA, shift=4)
            if labels:
                cv2.putText(out, KEYPOINT_SHORT[name], (int(x) + 7 * s, int(y) - 5 * s), cv2.FONT_HERSHEY_SIMPLEX,
                            0.38 * s, (0, 0, 0), 3 * s, cv2.LINE_AA)
                cv2.putText(out, KEYPOINT_SHORT[name], (int(x) + 7 * s, int(y) - 5 * s), cv2.FONT_HERSHEY_SIMPLEX,
                            0.38 * s, c, s, cv2.LINE_AA)
    return out
