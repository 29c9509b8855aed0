"""Masks → image features → :class:`Observation` (single frame, sub-pixel, pixels (col, row)).

The line objects' tips come from :mod:`eyels.perception.lines` (its docstring has the estimator); this module places
a shadow tip its cap does not show (:func:`shadow_on_light_line`, :func:`shadow_behind_cover`), puts one frame's
features together (:func:`extract_features`) and makes the controller's Observation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from eyels.contracts import HandMarks, Observation, ShadowQuality
from eyels.geometry import intersect_lines_2d
from eyels.perception.lines import (FeatureConfig, LineFeature, arc_axis, axis_from_trocar, box_around, extract_line,
                                    pca, visible_boundary)  # noqa: F401
from eyels.perception.masks import (CANNULA, CANNULA_SHADOW, TARGET, TARGET_SHADOW, blob_centroid, boundary_points,
                                    box_components, claim_for_cannula_shadow, claim_stray_cannula, class_margin,
                                    fit_circle, fit_circle_fixed, largest_component, largest_component_px, mask_bbox,
                                    target_shadow_region)  # noqa: F401 (re-exported)


@dataclass(frozen=True)
class Features:
    """Everything one label mask gives (px, (col, row)); ``None`` = not visible."""

    tip: LineFeature | None
    shadow: LineFeature | None
    target: np.ndarray | None
    target_shadow: np.ndarray | None
    info: dict = field(default_factory=dict)


def shadow_on_light_line(mask: np.ndarray, tip: LineFeature, light_tip: np.ndarray, trocar: np.ndarray,
                         fov: tuple[float, float, float], cfg: FeatureConfig = FeatureConfig(),
                         scale: float = 0.5, occluder: np.ndarray | None = None, component=None) -> LineFeature | None:
    """The tip of a shadow ``mask`` whose cap the field-of-view rim cuts, on the image line from ``light_tip``
    through the cannula ``tip`` (beyond it): where the band's centre line crosses that line, or, for a cap
    with no band behind it, the centre on that line of the circle through the cap's visible arc. None when
    neither fits (see the module docstring). ``occluder``: pixels whose edges with the shadow are not its edges.
    ``component``: as for :func:`extract_line`."""
    found = component if component is not None else largest_component_px(mask, cfg.min_line_area * scale * scale)
    if found is None:
        return None
    comp, rows, cols = found
    xy = np.stack([cols, rows], 1).astype(float)
    # the net leaves the darkened last px before the rim unlabelled: "at the rim" is within this of it
    rim_px = 3.0 + 2.0 * cfg.rim_margin * scale
    if not (np.hypot(xy[:, 0] - fov[0], xy[:, 1] - fov[1]) > fov[2] - rim_px).any():
        return None  # not cut by the rim: the band and stub fits' verdict stands
    t = np.asarray(tip.tip, float)
    v = t - np.asarray(light_tip, float)
    if np.hypot(*v) < 1e-6:
        return None
    v = v / np.hypot(*v)
    out = _band_crossing(xy, t, v, trocar, fov, cfg, scale, rim_px)
    if out is None:
        out = _cap_on_line(comp, rows, cols, t, v, occluder, fov, cfg, scale, rim_px)
    # up to the rim itself, where the oracle too still sees a tip (its cap is then cut at its centre), give or
    # take the rim margin
    H, W = mask.shape
    if (out is None or not (0.0 <= out.tip[0] <= W - 1 and 0.0 <= out.tip[1] <= H - 1)
            or math.hypot(out.tip[0] - fov[0], out.tip[1] - fov[1]) > fov[2] + cfg.rim_margin * scale):
        return None
    return out


def _band_crossing(xy: np.ndarray, t: np.ndarray, v: np.ndarray, trocar: np.ndarray, fov, cfg: FeatureConfig,
                   scale: float, rim_px: float) -> LineFeature | None:
    """:func:`shadow_on_light_line` for a band cut across by the rim: its centre line ∩ the line t + a·v."""
    band = _band_front(xy, trocar, scale)
    if band is None:
        return None  # no band to speak of
    c, u, hw, near, front = band
    p = intersect_lines_2d(t, v, c, u, min_sin=math.sin(math.radians(cfg.light_line_min_deg)))
    if p is None:
        return None  # the two lines cross too flat
    a, b = float((p - t) @ v), float((p - c) @ u)  # p = t + a·v = c + b·u (u, v unit)
    if a <= 0.0 or not front - 3.0 * hw <= b <= front + hw:
        return None
    # the front must be the rim's cut, across the band: band pixels at the rim near the crossing
    at_rim = np.hypot(xy[near, 0] - fov[0], xy[near, 1] - fov[1]) > fov[2] - rim_px
    if not at_rim.any() or float(np.hypot(*(xy[near][at_rim] - p).T).min()) > 2.0 * hw:
        return None
    sr = (xy[near][at_rim] - c) @ u
    if float(sr.max() - sr.min()) > 2.0 * hw:
        return None  # the rim runs along the band, not across it: its visible part's centre line is off
    return LineFeature(tip=p, direction=u.copy(), half_width=hw, area=len(xy), residual=0.0, stub_kind="light_line")


def _cap_on_line(comp: np.ndarray, rows: np.ndarray, cols: np.ndarray, t: np.ndarray, v: np.ndarray,
                 occluder: np.ndarray | None, fov, cfg: FeatureConfig, scale: float, rim_px: float) -> LineFeature | None:
    """:func:`shadow_on_light_line` for a cap with no band: the circle centred on t + a·v through the cap's
    visible arc. The line enters the cap at a_in, and a circle centred on it at a has radius a − a_in: a 1-D
    search for the a with most boundary points on its circle, refined by least squares on (a, radius)."""
    H, W = comp.shape
    lo, hi = (r * scale for r in cfg.stub_radius_px)
    # where the line first enters the component, beyond the cannula tip
    steps = np.arange(0.0, 2.0 * fov[2], 0.5)
    pts = t[None, :] + steps[:, None] * v[None, :]
    ok = (pts[:, 0] >= 0) & (pts[:, 1] >= 0) & (pts[:, 0] <= W - 1) & (pts[:, 1] <= H - 1)
    hit = np.zeros(len(steps), bool)
    q = np.round(pts[ok]).astype(int)
    hit[ok] = comp[q[:, 1], q[:, 0]]
    if not hit.any():
        return None
    a_in = float(steps[int(np.argmax(hit))])
    box = (max(int(rows.min()) - 2, 0), min(int(rows.max()) + 3, H), max(int(cols.min()) - 2, 0),
           min(int(cols.max()) + 3, W))
    bp = visible_boundary(comp, box, occluder, fov, frame_edge=True)
    if len(bp) < cfg.min_cap_points:
        return None
    tol = cfg.stub_inlier_px * scale
    cand = np.arange(a_in + lo, a_in + hi, 0.5)
    if len(cand) == 0:
        return None
    centres = t[None, :] + cand[:, None] * v[None, :]
    dist = np.hypot(bp[None, :, 0] - centres[:, None, 0], bp[None, :, 1] - centres[:, None, 1])
    k = int(np.argmax((np.abs(dist - (cand - a_in)[:, None]) < tol).sum(1)))
    a, rho = float(cand[k]), float(cand[k] - a_in)
    for _ in range(5):  # Gauss-Newton on (a, rho) over the inliers
        c = t + a * v
        d = bp - c
        dn = np.hypot(d[:, 0], d[:, 1])
        inl = np.abs(dn - rho) < tol
        if inl.sum() < cfg.min_cap_points:
            return None
        J = np.stack([-(d[inl] @ v) / np.maximum(dn[inl], 1e-9), -np.ones(int(inl.sum()))], 1)
        step = np.linalg.lstsq(J, -(dn[inl] - rho), rcond=None)[0]
        a, rho = a + float(step[0]), rho + float(step[1])
    c = t + a * v
    d = bp - c
    dn = np.hypot(d[:, 0], d[:, 1])
    inl = np.abs(dn - rho) < tol
    if a <= 0.0 or not lo <= rho <= hi or inl.sum() < cfg.min_cap_points:
        return None
    if fov[2] - math.hypot(c[0] - fov[0], c[1] - fov[1]) > rho + rim_px:
        return None  # the rim does not cut this cap: not the case this fit is for
    res = float(np.sqrt(np.mean((dn[inl] - rho) ** 2)))
    arc = arc_axis(bp[inl], c)
    if arc is None or arc[1] < cfg.light_line_min_arc_deg or res > cfg.max_cap_residual * max(scale * 2, 0.5):
        return None
    return LineFeature(tip=c, direction=arc[0], half_width=rho, area=int(rows.size), residual=res,
                       stub_kind="light_line_cap")


def _band_front(xy: np.ndarray, trocar: np.ndarray, scale: float
                ) -> tuple[np.ndarray, np.ndarray, float, np.ndarray, float] | None:
    """A band's last stretch (at most 8 of its half-widths, 120 px at 1024): a point c on its centre line, the line's
    unit direction u towards the front, the half-width (area per unit length, px), which of ``xy`` lie in that
    stretch, and its front (the stretch's largest coordinate along u from c); None for a component with no band to
    speak of (shorter than 3 half-widths)."""
    c, u, s = axis_from_trocar(xy, trocar)
    front = float(s.max())
    reach = min(front - float(s.min()), 120.0 * scale)
    near = s > front - reach
    hw = max(float(near.sum()) / max(reach, 1.0) / 2.0, 1.0)
    near = s > front - min(reach, 8.0 * hw)
    if near.sum() < 10 or reach < 3.0 * hw:
        return None
    c, ub = pca(xy[near])
    u = ub if ub @ u > 0 else -ub
    return c, u, hw, near, float(((xy[near] - c) @ u).max())


def shadow_behind_cover(mask: np.ndarray, tip: LineFeature, light_tip: np.ndarray, trocar: np.ndarray,
                        cover: np.ndarray, fov, cfg: FeatureConfig = FeatureConfig(),
                        scale: float = 0.5, cannula: np.ndarray | None = None, component=None) -> LineFeature | None:
    """The tip of a shadow ``mask`` whose cap is hidden: its front borders ``cover`` (the target in front of the
    shadow, the target's shadow merged with it — dark on dark, no edge between them) rather than background, so
    no cap fit is possible. Never under the ``cannula``: a shadow tip hidden there is the tip meeting its shadow,
    and a tip placed beside it would hide that (and can lead to a contact). The shadow of the tip lies on
    the image line from ``light_tip`` through the cannula ``tip``, and on the band's centre line: the tip is
    where they cross, accepted where they cross at ``light_line_min_deg`` or more, beyond the cannula tip
    from the light, from 3 half-widths behind the band's visible front (a segmenter may grow the band into the
    merged shadows) to 4 beyond it, on a shadow or cover pixel (a shadow tip is never on background) in the
    field of view, and when ``hidden_cap_cover`` of the front's outline borders ``cover``. A ``stub`` tip
    (presence and p_esp for the paper's controller, no depth for servo and metric). ``component``: as for
    :func:`extract_line`."""
    found = component if component is not None else largest_component_px(mask, cfg.min_line_area * scale * scale)
    if found is None:
        return None
    comp, rows, cols = found
    xy = np.stack([cols, rows], 1).astype(float)
    band = _band_front(xy, trocar, scale)
    if band is None:
        return None
    c, u, hw, near, front = band
    t = np.asarray(tip.tip, float)
    v = t - np.asarray(light_tip, float)
    if np.hypot(*v) < 1e-6:
        return None
    v = v / np.hypot(*v)
    p = intersect_lines_2d(t, v, c, u, min_sin=math.sin(math.radians(cfg.light_line_min_deg)))
    if p is None:
        return None
    a, b = float((p - t) @ v), float((p - c) @ u)
    if a <= 0.0 or not front - 3.0 * hw <= b <= front + 4.0 * hw:
        return None
    H, W = mask.shape
    q = np.round(p).astype(int)
    if not (0 <= q[0] < W and 0 <= q[1] < H) or not (comp[q[1], q[0]] or cover[q[1], q[0]]):
        return None
    if cannula is not None and cannula[q[1], q[0]]:
        return None
    if fov is not None and math.hypot(p[0] - fov[0], p[1] - fov[1]) > fov[2] - cfg.rim_margin * scale:
        return None
    # the front's outline: the pixels just outside the component within a half-width of its visible front
    y0, y1, x0, x1 = box_around(c + front * u, int(3 * hw + 4), mask.shape)
    inside = comp[y0:y1, x0:x1]
    ring = cv2.dilate(inside.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool) & ~inside
    gy, gx = np.nonzero(ring)
    at_front = (np.stack([gx + x0, gy + y0], 1) - c) @ u > front - hw
    if not at_front.any():
        return None
    covered = cover[y0:y1, x0:x1][gy[at_front], gx[at_front]]
    if covered.mean() < cfg.hidden_cap_cover:
        return None  # the front is seen against background: its cap fit's verdict stands
    return LineFeature(tip=p, direction=u.copy(), half_width=hw, area=len(xy), residual=0.0, stub_kind="hidden_cap")


def extract_features(labels: np.ndarray, trocar: np.ndarray, fov: tuple[float, float, float] | None = None,
                     cfg: FeatureConfig = FeatureConfig(), blobs: bool = True,
                     logits: np.ndarray | None = None, shadow_occluder: np.ndarray | None = None,
                     light_tip: np.ndarray | None = None, cover: np.ndarray | None = None) -> Features:
    """All features of a (H, W) label mask (classes of docs/ARCHITECTURE.md, Frames); ``trocar`` (col, row) px.

    ``blobs=False`` skips the target / target-shadow centroids (hand-marked in the closed loop).
    ``logits``: the (H, W, C) frame logits the labels came from; their class margins place the edges
    at sub-pixel positions (without them an edge sits midway between its two pixels).
    ``shadow_occluder``: pixels besides the cannula whose edges with the cannula shadow are no shadow
    edges (the target in front of it, the target's own shadow under it: dark on dark). ``light_tip``: the
    hand-marked light-probe tip (col, row) px, for ``cfg.light_line`` (:func:`shadow_on_light_line`) and
    ``cfg.hidden_cap`` (:func:`shadow_behind_cover`). ``cover``: the target shadow's region taken before the
    cannula's shadow reached it, whose pixels hide the cannula shadow's cap as the other classes do, for
    ``cfg.hidden_cap`` (a segmenter may call the merged shadows all cannula shadow). It changes neither the
    shadow's mask nor the cap fits: taking its pixels out of them, paper × learned landed 44 of benchmark
    targets 0–115 instead of 54.
    """
    labels = np.asarray(labels)
    if labels.ndim != 2:
        raise ValueError(f"labels must be a (H, W) label mask; got shape {labels.shape}")
    scale = labels.shape[0] / 1024.0
    trocar = np.asarray(trocar, float)
    if cfg.stray_cannula_px > 0.0:
        labels = claim_stray_cannula(labels, cfg.stray_cannula_px * scale)
    can = labels == CANNULA

    def score(c):
        if logits is None:
            return None
        return lambda y0, y1, x0, x1: class_margin(logits[y0:y1, x0:x1], c)

    can_comp = largest_component_px(can, cfg.min_line_area * scale * scale)
    tip = None if can_comp is None else extract_line(can, trocar, fov=fov, cfg=cfg, scale=scale, score=score(CANNULA),
                                                     neck_frac=cfg.cannula_neck_frac, component=can_comp)
    occ = can if shadow_occluder is None else can | shadow_occluder
    shadow = labels == CANNULA_SHADOW
    sh_comp = largest_component_px(shadow, cfg.min_line_area * scale * scale)  # (one labelling for all three)
    if sh_comp is None:
        return _with_blobs(labels, tip, None, cfg, scale, blobs)
    sh = extract_line(shadow, trocar, occluder=occ, elliptic_cap=cfg.shadow_ellipse, fov=fov,
                      cfg=cfg, scale=scale, score=score(CANNULA_SHADOW), component=sh_comp)
    if sh is None and cfg.light_line and tip is not None and light_tip is not None and fov is not None:
        sh = shadow_on_light_line(shadow, tip, light_tip, trocar, fov, cfg, scale, occluder=occ, component=sh_comp)
    if sh is None and cfg.hidden_cap and tip is not None and light_tip is not None:
        # not the cannula: a shadow tip hidden under it is the tip meeting its shadow (the guard's case)
        hidden = (labels == TARGET) | (labels == TARGET_SHADOW)
        if cover is not None:
            hidden |= cover
        sh = shadow_behind_cover(shadow, tip, light_tip, trocar, hidden, fov, cfg, scale, cannula=can,
                                 component=sh_comp)
    return _with_blobs(labels, tip, sh, cfg, scale, blobs)


def _with_blobs(labels: np.ndarray, tip: LineFeature | None, sh: LineFeature | None, cfg: FeatureConfig,
                scale: float, blobs: bool) -> Features:
    """The Features of ``tip`` and ``sh``, with the target / target-shadow centroids when ``blobs``."""
    if not blobs:
        return Features(tip, sh, None, None)
    amin = cfg.min_blob_area * scale * scale
    return Features(tip, sh, blob_centroid(labels == TARGET, amin), blob_centroid(labels == TARGET_SHADOW, amin))


def observation_from_features(f: Features, marks: HandMarks, size: int, shadow_gap_px: float | None = None,
                              **info) -> Observation:
    """The controller's Observation: measured cannula / shadow tips (and how the shadow tip was placed), hand marks."""
    quality = None
    if f.shadow is not None:
        quality = ShadowQuality(f.shadow.stub_kind) if f.shadow.stub_kind else ShadowQuality.FULL
    return Observation(
        size=size,
        tip=None if f.tip is None else f.tip.tip, tip_dir=None if f.tip is None else f.tip.direction,
        shadow_tip=None if f.shadow is None else f.shadow.tip,
        shadow_dir=None if f.shadow is None else f.shadow.direction,
        target=marks.target, target_shadow=marks.target_shadow, light_tip=marks.light_tip, trocar=marks.trocar,
        info={"seg_target": f.target, "seg_target_shadow": f.target_shadow, **info}, shadow_quality=quality,
        shadow_gap_px=shadow_gap_px, light_trocar=marks.light_trocar)
