"""Label-mask helpers (pixels (col, row)): components, centroids, sub-pixel boundaries, circle fits, and the
label edits the learned perception makes before extracting features."""

from __future__ import annotations

import math

import cv2
import numpy as np

CANNULA, CANNULA_SHADOW, TARGET, TARGET_SHADOW = 1, 2, 3, 4


def largest_component(mask: np.ndarray, min_area: float = 1.0) -> np.ndarray | None:
    """Boolean mask of the largest 8-connected component of ``mask``, or None if below ``min_area``."""
    found = largest_component_px(mask, min_area)
    return None if found is None else found[0]


def mask_bbox(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    """(y0, y1, x0, x1), the half-open bounding box of a boolean mask's pixels; None if it has none."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1


def largest_component_px(mask: np.ndarray, min_area: float) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """:func:`largest_component` (the mask, or None) and its pixels' ``(rows, cols)``, exactly as ``np.nonzero`` gives them.

    Labelled and scanned within the mask's bounding box only (the same components in the same raster
    order): on a 512-px frame this is several times cheaper than whole-frame passes.
    """
    mask = np.asarray(mask)
    found = box_components(mask)
    if found is None:
        return None
    (y0, x0), n, lab, stats = found
    if n <= 1:
        return None
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    if stats[k, cv2.CC_STAT_AREA] < min_area:
        return None
    crop = lab == k
    out = np.zeros(mask.shape, bool)
    out[y0:y0 + crop.shape[0], x0:x0 + crop.shape[1]] = crop
    r, c = np.nonzero(crop)
    return out, r + y0, c + x0


def box_components(mask: np.ndarray) -> tuple[tuple[int, int], int, np.ndarray, np.ndarray] | None:
    """The 8-connected components of a boolean mask, labelled within its bounding box: ((y0, x0) of the box, the
    label count with the background's, the box's label image, cv2's per-label stats); None for an empty mask."""
    box = mask_bbox(mask)
    if box is None:
        return None
    y0, y1, x0, x1 = box
    n, lab, stats, _ = cv2.connectedComponentsWithStats(np.ascontiguousarray(mask[y0:y1, x0:x1], dtype=np.uint8),
                                                        connectivity=8)
    return (y0, x0), n, lab, stats


def blob_centroid(mask: np.ndarray, min_area: float) -> np.ndarray | None:
    """Area centroid (col, row) of the largest component, or None."""
    found = largest_component_px(mask, min_area)
    if found is None:
        return None
    _, rows, cols = found
    return np.array([cols.mean(), rows.mean()])


def boundary_points(inside: np.ndarray, outside: np.ndarray, score: np.ndarray | None = None) -> np.ndarray:
    """Sub-pixel boundary samples (col, row) between 4-neighbour pixel pairs (inside, outside).

    Without ``score`` the sample is the pair's midpoint; with ``score`` (> 0 inside, e.g. a logit margin)
    it is the linear interpolation of the score's zero crossing between the two pixel centres.
    """
    pts = []
    for axis in (0, 1):
        a = [slice(None), slice(None)]
        b = [slice(None), slice(None)]
        a[axis] = slice(None, -1)
        b[axis] = slice(1, None)
        a, b = tuple(a), tuple(b)
        hit = (inside[a] & outside[b]) | (outside[a] & inside[b])
        r, c = np.nonzero(hit)
        t = np.full(len(r), 0.5)
        if score is not None and len(r):
            sa, sb = score[a][r, c].astype(float), score[b][r, c].astype(float)
            den = sa - sb
            ok = (sa * sb < 0) & (np.abs(den) > 1e-9)
            t[ok] = np.clip(sa[ok] / den[ok], 0.0, 1.0)
        if axis == 0:
            pts.append(np.stack([c, r + t], 1))
        else:
            pts.append(np.stack([c + t, r], 1))
    return np.concatenate(pts, 0).astype(float) if pts else np.zeros((0, 2))


def class_margin(logits: np.ndarray, c: int) -> np.ndarray:
    """(h, w, C) logits → logit of class ``c`` minus the largest other logit (> 0 where c wins)."""
    others = np.delete(logits, c, axis=2).max(axis=2)
    return logits[..., c] - others


def fit_circle(pts: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Least-squares circle through points (N, 2): centre, radius, rms radial residual (px).

    Algebraic (Kåsa) fit, refined by a few Gauss-Newton steps on the geometric distance.
    """
    x, y = pts[:, 0], pts[:, 1]
    A = np.stack([x, y, np.ones_like(x)], 1)
    sol, *_ = np.linalg.lstsq(A, x * x + y * y, rcond=None)
    c = np.array([sol[0] / 2, sol[1] / 2])
    r = math.sqrt(max(sol[2] + c @ c, 1e-9))
    for _ in range(5):
        d = pts - c
        rho = np.hypot(d[:, 0], d[:, 1])
        rho = np.where(rho > 1e-9, rho, 1e-9)
        J = np.stack([-d[:, 0] / rho, -d[:, 1] / rho, -np.ones_like(rho)], 1)
        res = rho - r
        step, *_ = np.linalg.lstsq(J, -res, rcond=None)
        c = c + step[:2]
        r = r + step[2]
        if np.abs(step).max() < 1e-4:
            break
    d = pts - c
    res = np.hypot(d[:, 0], d[:, 1]) - r
    return c, float(abs(r)), float(np.sqrt(np.mean(res**2)))


def fit_circle_fixed(pts: np.ndarray, r: float, c0: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre of the circle of radius ``r`` closest (least squares) to points (N, 2), from ``c0``: centre, rms."""
    c = np.asarray(c0, float).copy()
    for _ in range(10):
        d = pts - c
        rho = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)
        J = -d / rho[:, None]
        step, *_ = np.linalg.lstsq(J, -(rho - r), rcond=None)
        c += step
        if np.abs(step).max() < 1e-4:
            break
    d = pts - c
    return c, float(np.sqrt(np.mean((np.hypot(d[:, 0], d[:, 1]) - r) ** 2)))


def target_shadow_region(labels: np.ndarray, point, max_dist_px: float) -> np.ndarray | None:
    """The target-shadow component of ``labels`` that contains the marked target-shadow ``point``
    (col, row) or lies within ``max_dist_px`` of it (the nearest), as a boolean mask; None if none."""
    m = np.ascontiguousarray(labels == TARGET_SHADOW, dtype=np.uint8)
    n, lab = cv2.connectedComponents(m, connectivity=8)
    if n <= 1:
        return None
    rows, cols = np.nonzero(lab)
    d = np.hypot(cols - float(point[0]), rows - float(point[1]))
    k = int(np.argmin(d))
    if d[k] > max_dist_px:
        return None
    return lab == lab[rows[k], cols[k]]


def claim_stray_cannula(labels: np.ndarray, min_gap_px: float) -> np.ndarray:
    """``labels`` with each cannula component but the largest that touches the cannula shadow and lies at least
    ``min_gap_px`` from the largest relabelled cannula shadow.

    The cannula is one body entering from its trocar; where its shadow runs under a bright target the net may call
    the dark ring around the target cannula, and the shadow's band then ends at a "cannula" it cannot hide under
    (a ring 120 px at 512 from the cannula tip, say, with the shadow's cap on it: the shadow is then called missing).
    """
    can = np.ascontiguousarray(labels == CANNULA, dtype=np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(can, connectivity=8)
    if n <= 2:
        return labels
    main = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    shadow = cv2.dilate(np.ascontiguousarray(labels == CANNULA_SHADOW, dtype=np.uint8), np.ones((3, 3), np.uint8)) > 0
    if not shadow.any():
        return labels
    dist = None
    out = labels
    for k in range(1, n):
        if k == main:
            continue
        x, y, w, h = stats[k, :4]
        comp = lab[y:y + h, x:x + w] == k
        if not (comp & shadow[y:y + h, x:x + w]).any():
            continue
        if dist is None:  # distance (px) to the largest component
            dist = cv2.distanceTransform(np.ascontiguousarray(lab != main, dtype=np.uint8), cv2.DIST_L2, 3)
        if float(dist[y:y + h, x:x + w][comp].min()) < min_gap_px:
            continue
        if out is labels:
            out = labels.copy()
        out[y:y + h, x:x + w][comp] = CANNULA_SHADOW
    return out


def claim_for_cannula_shadow(labels: np.ndarray, static: np.ndarray) -> np.ndarray:
    """``labels`` with the target-shadow pixels outside ``static`` (the target shadow's region, which does
    not move while the light and the target stay) that touch the cannula shadow relabelled cannula shadow.

    Both shadows are equally dark, so where the cannula's shadow runs into the target's a segmenter may
    call the cannula shadow's cap target shadow; the static region says which part cannot be.
    """
    extra = (labels == TARGET_SHADOW) & ~static
    cs = labels == CANNULA_SHADOW
    if not extra.any() or not cs.any():
        return labels
    both = extra | cs
    y0, y1, x0, x1 = mask_bbox(both)  # the components lie within it: labelled there only
    extra, cs = extra[y0:y1, x0:x1], cs[y0:y1, x0:x1]
    _, lab = cv2.connectedComponents(np.ascontiguousarray(both[y0:y1, x0:x1], dtype=np.uint8), connectivity=8)
    touching = np.unique(lab[cs])
    claim = extra & np.isin(lab, touching[touching > 0])
    if not claim.any():
        return labels
    out = labels.copy()
    out[y0:y1, x0:x1][claim] = CANNULA_SHADOW
    return out
