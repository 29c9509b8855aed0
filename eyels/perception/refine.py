"""Edge-aware refinement of the segmenter's class probabilities at the frame's size (a guided filter).

The net sees the frame area-resized to its input (256 px for 512 px frames), so its upsampled
logits put every class edge within about a net pixel of the truth, and small objects (a target is
about 20 px across) lose their corners. The guided filter (He, Sun and Tang, "Guided image
filtering", 2010/2013) makes each class probability locally an affine function of the frame's
own brightness, so the upsampled edges snap to the image's edges:

    q_c = mean_w(a_c) · I + mean_w(b_c),  a_c = cov_w(I, p_c) / (var_w(I) + eps),  b_c = mean_w(p_c) − a_c · mean_w(I)

over square windows w of radius r. The guide I is the frame's value channel (max of R, G, B) in
[0, 1]: on the validation frames (seed 90001) it did about as well as a three-channel guide, which
needs a 3×3 solve per pixel, and better on the cannula's tip than the grey level. The target's plane
has its own guide, the grey level by default: the red fundus fills the value channel, so a target's
rim shows more in the green-weighted grey (validation target IoU 0.931 against 0.923 with the value
channel; the other classes were best with the value channel). The filter is linear in p, so the
background plane is one minus the others.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

REFINE_MODES = ("none", "guided")
GUIDES = ("value", "grey")
TARGET_PLANE = 2  # the target's index among the foreground planes (classes 1 … 4; docs/ARCHITECTURE.md, Frames)


@dataclass(frozen=True)
class RefineConfig:
    """``mode``: none | guided. ``radius_px``: window radius in px **at 1024** (scaled to the frame, at
    least 1 px). ``eps``: the filter's regulariser, in (brightness in [0, 1])²; smaller follows weaker edges.
    ``target_guide``: the guide of the target's plane, value | grey (the other planes use the value channel)."""

    mode: str = "none"
    radius_px: float = 8.0
    eps: float = 1e-4
    target_guide: str = "grey"

    def validate(self) -> RefineConfig:
        if self.mode not in REFINE_MODES:
            raise ValueError(f"refine.mode = {self.mode!r}; allowed: {list(REFINE_MODES)}")
        if not 0.0 < float(self.radius_px) <= 64.0:
            raise ValueError(f"refine.radius_px = {self.radius_px!r}; allowed: (0, 64] px at 1024")
        if not 0.0 < float(self.eps) <= 1.0:
            raise ValueError(f"refine.eps = {self.eps!r}; allowed: (0, 1]")
        if self.target_guide not in GUIDES:
            raise ValueError(f"refine.target_guide = {self.target_guide!r}; allowed: {list(GUIDES)}")
        return self

    def radius_at(self, size: int) -> int:
        """The window radius in px of a frame ``size`` px high."""
        return max(1, int(round(float(self.radius_px) * size / 1024.0)))


def guide_of(image: np.ndarray, kind: str = "value") -> np.ndarray:
    """(H, W, 3) uint8 RGB → (H, W) float32 guide in [0, 1]: ``value`` (max of R, G, B) or ``grey``
    (cv2's luma, 0.299 R + 0.587 G + 0.114 B)."""
    if kind == "grey":
        v = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    else:
        v = cv2.max(cv2.max(image[..., 0], image[..., 1]), image[..., 2])
    return v.astype(np.float32) * np.float32(1.0 / 255.0)


def softmax_foreground(logits: np.ndarray) -> np.ndarray:
    """(H, W, C) logits → (H, W, C − 1) float32 probabilities of the foreground classes (1 … C − 1)."""
    planes = cv2.split(np.ascontiguousarray(logits, np.float32))
    m = planes[0]
    for q in planes[1:]:
        m = cv2.max(m, q)
    e = [cv2.exp(cv2.subtract(q, m)) for q in planes]
    inv = 1.0 / sum(e)
    fg = cv2.merge([cv2.multiply(q, inv) for q in e[1:]])
    return fg[..., None] if fg.ndim == 2 else fg  # (cv2.merge of one plane drops the axis)


def guided_filter(guide: np.ndarray, src: np.ndarray, radius: int, eps: float) -> np.ndarray:
    """The guided filter of ``src`` (H, W, K) float32, K ≤ 4, with the grey ``guide`` (H, W) float32: box
    windows of ``radius`` px (reflected at the border), regulariser ``eps``. (H, W, K) float32."""
    if guide.ndim != 2 or src.ndim != 3 or src.shape[:2] != guide.shape or not 1 <= src.shape[2] <= 4:
        raise ValueError(f"guide {guide.shape} must be (H, W) and src {src.shape} (H, W, K ≤ 4) of the same H, W")
    k = (2 * radius + 1, 2 * radius + 1)
    n = src.shape[2]

    def box(x):
        return cv2.boxFilter(x, -1, k, borderType=cv2.BORDER_REFLECT)

    def chans(x):  # cv2's elementwise ops want equal channel counts (and drop a trailing axis of 1)
        return cv2.merge([x] * n) if n > 1 else x

    g = np.ascontiguousarray(guide, np.float32)
    p = np.ascontiguousarray(src, np.float32) if n > 1 else np.ascontiguousarray(src[..., 0], np.float32)
    m_i = box(g)
    inv = 1.0 / (cv2.subtract(box(cv2.multiply(g, g)), cv2.multiply(m_i, m_i)) + np.float32(eps))
    gk, mk, ik = chans(g), chans(m_i), chans(inv)
    m_p = box(p)
    a = cv2.multiply(cv2.subtract(box(cv2.multiply(p, gk)), cv2.multiply(mk, m_p)), ik)
    b = cv2.subtract(m_p, cv2.multiply(a, mk))
    q = cv2.add(cv2.multiply(box(a), gk), box(b))
    return q if n > 1 else q[..., None]


def filter_foreground(image: np.ndarray, fg: np.ndarray, radius: int, cfg: RefineConfig) -> np.ndarray:
    """(H, W, C − 1) foreground probabilities of ``image`` → the same guided-filtered at ``radius`` px: every
    plane against the value channel, the target's against ``cfg.target_guide``."""
    if cfg.target_guide == "value" or fg.shape[2] <= TARGET_PLANE:
        return guided_filter(guide_of(image), fg, radius, cfg.eps)
    # each plane is filtered on its own: the target's is not filtered against the value channel at all
    others = [c for c in range(fg.shape[2]) if c != TARGET_PLANE]
    q = np.empty_like(fg, dtype=np.float32)
    q[..., others] = guided_filter(guide_of(image), np.ascontiguousarray(fg[..., others]), radius, cfg.eps)
    t = np.ascontiguousarray(fg[..., TARGET_PLANE:TARGET_PLANE + 1])
    q[..., TARGET_PLANE] = guided_filter(guide_of(image, cfg.target_guide), t, radius, cfg.eps)[..., 0]
    return q


def refined_foreground(image: np.ndarray, logits: np.ndarray, cfg: RefineConfig) -> np.ndarray:
    """(H, W, C) logits of ``image`` (H, W, 3) uint8, upsampled to the frame → (H, W, C − 1) refined
    probabilities of the foreground classes: their softmax, guided-filtered against the frame (see
    :func:`filter_foreground`). (Upsampling probabilities instead of logits gave blunter shadow tips on the
    validation frames.)"""
    if image.shape[:2] != logits.shape[:2]:
        raise ValueError(f"image {image.shape} and logits {logits.shape} must share (H, W)")
    return filter_foreground(image, softmax_foreground(logits), cfg.radius_at(image.shape[0]), cfg)


def probs_from_foreground(fg: np.ndarray) -> np.ndarray:
    """(H, W, C − 1) refined foreground probabilities → (H, W, C) probabilities (background first), clipped
    to [0, 1] and normalised per pixel. The filter is linear in p, so the background is one minus the rest."""
    f = np.clip(fg, 0.0, 1.0)
    bg = np.clip(1.0 - f.sum(axis=2, keepdims=True), 0.0, 1.0)
    q = np.concatenate([bg, f], axis=2)
    return q / np.maximum(q.sum(axis=2, keepdims=True), np.float32(1e-6))


def labels_from_foreground(fg: np.ndarray) -> np.ndarray:
    """(H, W, C − 1) refined foreground probabilities → (H, W) uint8 labels: the argmax over the background
    (one minus the rest) and the foreground classes, ties to the lower class (as ``np.argmax``)."""
    planes = cv2.split(fg) if fg.shape[2] > 1 else [fg[..., 0]]
    best = 1.0 - sum(planes)
    lab = np.zeros(best.shape, np.uint8)
    for c, q in enumerate(planes, start=1):
        m = q > best
        np.copyto(best, q, where=m)
        lab[m] = c
    return lab


def refined_logits(image: np.ndarray, logits: np.ndarray, cfg: RefineConfig) -> np.ndarray:
    """(H, W, C) upsampled logits → the log of the refined probabilities (same argmax and softmax as those
    probabilities); ``logits`` itself with ``cfg.mode == 'none'``."""
    if cfg.mode == "none":
        return logits
    return np.log(np.maximum(probs_from_foreground(refined_foreground(image, logits, cfg)), np.float32(1e-6)))


def refined_labels(image: np.ndarray, logits: np.ndarray, cfg: RefineConfig, tile: int = 32) -> np.ndarray:
    """(H, W) uint8 labels of the refined probabilities, computed only near the class edges.

    The argmax of the (H, W, C) upsampled ``logits`` is kept in every ``tile``-px square with no label change
    within the filter's radius; the other squares are refined, each on its own window padded by twice the
    radius plus one (all the pixels its result depends on), all windows stacked into one image so that the
    filter runs once. That gives the labels of the whole-frame filter at about a third of its cost; only
    pixels within a few px of the frame's border can differ (the frame is padded by reflection, where the
    whole-frame filter reflects each of its two box passes)."""
    if cfg.mode == "none":
        return np.argmax(logits, axis=2).astype(np.uint8)
    if image.shape[:2] != logits.shape[:2]:
        raise ValueError(f"image {image.shape} and logits {logits.shape} must share (H, W)")
    h, w = image.shape[:2]
    r = cfg.radius_at(h)
    lab = np.argmax(logits, axis=2).astype(np.uint8)
    edge = np.zeros((h, w), np.uint8)
    edge[:, 1:] |= lab[:, 1:] != lab[:, :-1]
    edge[1:, :] |= lab[1:, :] != lab[:-1, :]
    edge = cv2.dilate(edge, np.ones((2 * r + 1, 2 * r + 1), np.uint8))
    ny, nx = -(-h // tile), -(-w // tile)
    padded = np.zeros((ny * tile, nx * tile), np.uint8)
    padded[:h, :w] = edge
    flagged = np.argwhere(padded.reshape(ny, tile, nx, tile).any(axis=(1, 3)))
    if len(flagged) == 0:
        return lab
    pad = 2 * r + 1
    bottom, right = ny * tile - h + pad, nx * tile - w + pad
    img_p = cv2.copyMakeBorder(image, pad, bottom, pad, right, cv2.BORDER_REFLECT)
    log_p = cv2.copyMakeBorder(np.ascontiguousarray(logits, np.float32), pad, bottom, pad, right, cv2.BORDER_REFLECT)
    win = tile + 2 * pad
    ys, xs = flagged[:, 0] * tile, flagged[:, 1] * tile
    img_s = np.concatenate([img_p[y:y + win, x:x + win] for y, x in zip(ys, xs)], axis=0)
    log_s = np.concatenate([log_p[y:y + win, x:x + win] for y, x in zip(ys, xs)], axis=0)
    # the stacked windows are filtered at the frame's radius: RefineConfig scales radius_px by the height
    sub = labels_from_foreground(filter_foreground(img_s, softmax_foreground(log_s), r, cfg))
    out = np.zeros((ny * tile, nx * tile), np.uint8)
    out[:h, :w] = lab
    for k, (y, x) in enumerate(zip(ys, xs)):
        out[y:y + tile, x:x + tile] = sub[k * win + pad:k * win + pad + tile, pad:pad + tile]
    return out[:h, :w]
