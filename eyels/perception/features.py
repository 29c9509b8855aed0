"""Masks → image features → :class:`Observation` (single frame, sub-pixel, pixels (col, row)).

A *line object* (the cannula, its shadow) is a band of half-width ``hw`` ending in a rounded cap.
The cannula's cap is a half disc of radius ``hw`` centred on the tip point; the shadow's cap is the
shadow of that hemisphere, an (elongated, possibly sheared) half ellipse centred on the shadow tip.
The estimator:

1. largest connected component of the class (small spurious blobs are ignored);
2. centre line by PCA of the component's pixels, refitted on the part near the tip end; the tip end
   is the end farther from the trocar (for the shadow too: the trocar lies on the retina, so it is
   its own shadow);
3. ``hw`` from the band's area per unit length just behind the cap;
4. sub-pixel boundary points (the 0.5 crossing between a pixel of the class and a background pixel;
   edges against an occluder, e.g. the cannula lying on its shadow, are not used) on the front cap,
   and a least-squares circle through them (Kåsa, refined by Gauss-Newton; a cap seen on one side only:
   a circle of the band's half-width through the visible arc). For the shadow a direct least-squares
   ellipse through the front half of the cap then places its centre, when it is plausible.
5. with ``shadow_dir_edges`` the shadow's direction is re-estimated from its band's two long edges just
   behind the cap (one direction shared by two parallel lines), not from the PCA of its pixels: where the
   rim cuts the band obliquely, or one edge is lost, the pixels' PCA tilts (on the poses of paper × learned
   episodes: median 14°, up to 41°, against 1.6° for the edges, oracle directions as truth), and the
   paper's p_esp = l_cs ∩ l_lp→t moves with the tilt. The tip is the same either way.
6. with ``shaft_cap_fit``, for the cannula (a straight shaft of one width): where the tip meets its
   shadow, a segmenter may grow a lobe on the cap, and the cap fit then fails (no tip) or takes a circle
   through the lobe (a tip several px off, a radius too large). When it fails, or its radius and the
   shaft's half-width (measured 4–12 half-widths behind the front) differ by ``shaft_width_tol``, the tip
   is placed on the shaft's centre line at the median of the positions the cap's boundary points give
   for a circle of the shaft's half-width; the lobe's points disagree with it and are left out.

A line object cut by the field-of-view rim right behind its cap (a *stub*: the shadow entering the view)
has no band to fit a line to. When the steps above fail on a component that touches the rim, its tip is
the centre of the circle that best fits its boundary against visible background (a fixed-seed RANSAC over
point triples), accepted only if that circle's arc spans ``stub_min_arc_deg``; its direction is the arc's
mid-direction (the cap is symmetric about the line). ``rim_stubs``: off in the library default (the
segmenter's keypoint figures), on in ``perception=learned`` (a shadow there is seen, and the paper's blind
insertion must stop); on ground-truth masks such a tip lies 1–4 px behind the true one (the shadow's cap is no
circle). With ``stub_ellipse`` a shadow stub's centre is refined by the ellipse of step 4 (on exact masks of
benchmark frames: 2.6 px off → 0.04–0.3 px).

A shadow whose cap the rim cuts near its centre has neither a band fit nor a stub. With ``light_line``
(and the hand-marked light-probe tip) its tip is then where the band's centre line crosses the image line
from the light tip through the cannula tip: the shadow of the tip lies on the 3-D ray from the light
through the tip, and a line's image is a line through its points' images. Accepted only where the two
lines cross at ``light_line_min_deg`` or more, within the field of view, beyond the cannula tip from the
light, and near the band's visible front end, which the rim must cut (the same cut the oracle reports as
visible up to the rim). A cap with no band behind it: the circle through its visible arc whose centre lies
on that line (a 1-D search along the line, then least squares), spanning ``light_line_min_arc_deg``, its
centre within one radius of the rim. Such a tip is a ``stub`` (presence for the paper's controller and the
robust wrapper's guard; no depth measurement for servo and metric).

A shadow whose cap is hidden — its front borders the target (in front of it) or the target's shadow (merged
with it, dark on dark: no edge between them) rather than background — has no cap to fit either (the cannula
does not count: a shadow tip under it is the tip meeting its shadow, which the robust wrapper's guard handles). With
``hidden_cap`` (and the light tip) its tip is where the band's centre line crosses that same light line
(:func:`shadow_behind_cover`), also a ``stub``. A ``cover`` region (the target shadow's, taken before the
cannula's shadow reached it) hides the cap too, where a segmenter calls the merged shadows all cannula shadow.

A class that is missing, too small, cut by the frame or the field-of-view rim at its tip end, or whose
cap fit is implausible gives ``None`` ("not visible"), never a guess.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from eyels.geometry import intersect_lines_2d
from eyels.contracts import HandMarks
from eyels.contracts import Observation

CANNULA, CANNULA_SHADOW, TARGET, TARGET_SHADOW = 1, 2, 3, 4


@dataclass(frozen=True)
class FeatureConfig:
    """Thresholds of the extraction, in pixels **at 1024 px** (scaled to the frame by ``scale``)."""

    min_line_area: float = 400.0  # px² at 1024; smaller components are "not visible"
    min_blob_area: float = 20.0
    band_to_hw: float = 3.0  # shadow: centre line from the band [tip - band_to_hw·hw, tip] (it bends, widens)
    cannula_band_to_hw: float = 10.0  # cannula: the same, longer (it is straight)
    cap_half_angle_deg: float = 75.0  # cap boundary points used: within this angle of the line's direction
    rim_margin: float = 4.0  # front end this close to the frame / FOV rim ⇒ the tip is cut off
    max_cap_residual: float = 3.0  # rms px (at 1024) of the cap's circle fit; worse ⇒ not a tip
    min_partial_arc_deg: float = 100.0  # a cap seen on one side only needs this much arc
    shadow_ellipse: bool = True  # refine the shadow tip by an ellipse fit (else: the cap's circle fit)
    min_cap_points: int = 12
    rim_stubs: bool = False  # a line object cut by the rim just behind its cap: its tip from the cap alone
    stub_radius_px: tuple[float, float] = (12.0, 120.0)  # ... a cap radius in this range (px at 1024)
    stub_inlier_px: float = 2.0  # ... boundary points this close to the cap circle are its arc (px at 1024)
    stub_min_arc_deg: float = 150.0  # ... which must span this much angle
    stub_max_len: float = 3.0  # ... and the whole component lies within this many cap radii of the tip
    stub_ellipse: bool = False  # ... a shadow stub's tip from the ellipse through its cap's front half (else: circle)
    shadow_dir_edges: bool = False  # the shadow's direction from its band's two edges (else: PCA of its pixels)
    min_edge_points: int = 5  # ... boundary points an edge needs to count
    light_line: bool = False  # a rim-cut shadow cap: its tip where the band meets the line light tip → cannula tip
    light_line_min_deg: float = 15.0  # ... if the two lines cross at this angle or more
    light_line_min_arc_deg: float = 90.0  # ... or, a cap with no band: the circle on that line through this much arc
    hidden_cap: bool = False  # a shadow whose cap is hidden (its front borders the target or the target's shadow, not the cannula): its tip where its band meets the line light tip → cannula tip
    hidden_cap_cover: float = 0.2  # ... if at least this fraction of the band front's outline borders those classes (not background)
    shaft_cap_fit: bool = False  # the cannula (a line fitted without elliptic_cap): a failed or too-wide cap fit is retried on the shaft's centre line and width (a tip merged with its shadow)
    shaft_cap_min_arc_deg: float = 90.0  # ... the cap's agreeing boundary points must span this much arc
    shaft_width_tol: float = 0.2  # ... also retried when the cap's radius and the shaft's half-width differ by this fraction
    stray_cannula_px: float = 0.0  # cannula pixels off the cannula's largest component, at least this far from it (px at 1024) and touching the cannula shadow, are cannula shadow: the net calls the shadow's dark ring around a bright target cannula (0: off)
    occluded_tip_px: float = 0.0  # the cannula cut by an occluder in front of it (the light probe): cannula pixels beyond the largest component's front, within its shaft's half-width of the shaft's centre line and starting within this gap of the front (px at 1024), carry the tip (:func:`tip_past_occluder`; 0: off)
    cannula_neck_frac: float = 0.0  # the cannula's pixels beyond its last cross-section this fraction of the shaft's width wide (plus the cap's taper) are dropped: a thin neck the net grows from the cap into the target's shadow (0: off)

    def validate(self) -> "FeatureConfig":
        for name in ("min_line_area", "min_blob_area", "band_to_hw", "cannula_band_to_hw", "cap_half_angle_deg", "rim_margin",
                     "max_cap_residual"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v >= 0):
                raise ValueError(f"features.{name} = {v!r}; allowed: a number ≥ 0")
        if not 10 <= self.cap_half_angle_deg <= 90:
            raise ValueError(f"features.cap_half_angle_deg = {self.cap_half_angle_deg}; allowed: [10, 90]")
        if not 1.0 <= float(self.light_line_min_deg) <= 90.0:
            raise ValueError(f"features.light_line_min_deg = {self.light_line_min_deg}; allowed: [1, 90] deg")
        if not 0.0 < float(self.hidden_cap_cover) <= 1.0:
            raise ValueError(f"features.hidden_cap_cover = {self.hidden_cap_cover}; allowed: (0, 1] (a fraction of the front's outline)")
        if not 0.0 < float(self.shaft_width_tol) <= 1.0:
            raise ValueError(f"features.shaft_width_tol = {self.shaft_width_tol}; allowed: (0, 1] (a fraction of the shaft's half-width)")
        if not 0.0 <= float(self.stray_cannula_px) <= 1024.0:
            raise ValueError(f"features.stray_cannula_px = {self.stray_cannula_px}; allowed: [0, 1024] px at 1024 (0: off)")
        if not 0.0 <= float(self.occluded_tip_px) <= 1024.0:
            raise ValueError(f"features.occluded_tip_px = {self.occluded_tip_px}; allowed: [0, 1024] px at 1024 (0: off)")
        if not 0.0 <= float(self.cannula_neck_frac) < 1.0:
            raise ValueError(f"features.cannula_neck_frac = {self.cannula_neck_frac}; allowed: [0, 1) (0: off)")
        if not 10.0 <= float(self.shaft_cap_min_arc_deg) <= 180.0:
            raise ValueError(f"features.shaft_cap_min_arc_deg = {self.shaft_cap_min_arc_deg}; allowed: [10, 180] deg")
        return self


@dataclass(frozen=True)
class LineFeature:
    """A line object's tip (col, row) px, unit direction towards the tip, half-width px, cap fit;
    ``stub_kind``: how a tip placed without its cap's full fit was placed ("": it was not, a full fit): ``rim`` (a rim
    stub's cap alone, 1–4 px behind the true tip), ``light_line`` (the band on the light line), ``light_line_cap``
    (a cap with no band, centred on the light line), ``hidden_cap`` (a hidden cap: the band on the light line)."""

    tip: np.ndarray
    direction: np.ndarray
    half_width: float
    area: int
    residual: float
    stub_kind: str = ""

    @property
    def stub(self) -> bool:
        """Placed without its cap's full fit (any ``stub_kind``)."""
        return bool(self.stub_kind)


@dataclass(frozen=True)
class Features:
    """Everything one label mask gives (px, (col, row)); ``None`` = not visible."""

    tip: LineFeature | None
    shadow: LineFeature | None
    target: np.ndarray | None
    target_shadow: np.ndarray | None
    info: dict = field(default_factory=dict)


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


def _pca(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c = xy.mean(0)
    d = xy - c
    w, v = np.linalg.eigh(d.T @ d)
    return c, v[:, np.argmax(w)]


def _axis_from_trocar(xy: np.ndarray, trocar: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PCA centre ``c`` and unit axis ``u`` of the points ``xy``, ``u`` oriented from the trocar to the far end
    (the end farther from the trocar is the tip end), and each point's coordinate ``s`` along it."""
    c, u = _pca(xy)
    s = (xy - c) @ u
    if np.linalg.norm(c + s.min() * u - trocar) > np.linalg.norm(c + s.max() * u - trocar):
        u, s = -u, -s
    return c, u, s


def _box_around(centre: np.ndarray, reach: int, shape: tuple[int, int]) -> tuple[int, int, int, int]:
    """(y0, y1, x0, x1): the pixels within ``reach`` of ``centre`` (col, row), clipped to a frame of ``shape``."""
    H, W = shape
    return (int(max(centre[1] - reach, 0)), int(min(centre[1] + reach + 1, H)),
            int(max(centre[0] - reach, 0)), int(min(centre[0] + reach + 1, W)))


def _visible_boundary(comp: np.ndarray, box: tuple[int, int, int, int], occluder: np.ndarray | None, fov,
                      rim_gap: float = 1.0, frame_edge: bool = False, score: np.ndarray | None = None) -> np.ndarray:
    """Sub-pixel boundary points (col, row) of ``comp`` within ``box`` = (y0, y1, x0, x1) against visible
    background only: not ``occluder``, more than ``rim_gap`` px inside the field-of-view rim (beyond it nothing
    is seen) and, with ``frame_edge``, not on the frame's outermost pixels."""
    y0, y1, x0, x1 = box
    inside = comp[y0:y1, x0:x1]
    outside = ~inside
    if occluder is not None:
        outside &= ~occluder[y0:y1, x0:x1]
    if fov is not None or frame_edge:
        gy, gx = np.mgrid[y0:y1, x0:x1]
        if fov is not None:
            outside &= np.hypot(gx - fov[0], gy - fov[1]) < fov[2] - rim_gap
        if frame_edge:
            H, W = comp.shape
            outside &= (gx > 0) & (gy > 0) & (gx < W - 1) & (gy < H - 1)
    return boundary_points(inside, outside, score) + np.array([x0, y0])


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


def extract_line(mask: np.ndarray, trocar: np.ndarray, *, occluder: np.ndarray | None = None,
                 elliptic_cap: bool = False, fov: tuple[float, float, float] | None = None,
                 cfg: FeatureConfig = FeatureConfig(), scale: float = 0.5,
                 score=None, neck_frac: float = 0.0, component=None) -> LineFeature | None:
    """Tip and direction of the line object in boolean ``mask`` (see the module docstring).

    ``trocar``: image point (col, row) the object comes from. ``occluder``: pixels that may hide the
    object (their edges are not used). ``fov``: (col, row, radius) px of the field-of-view circle.
    ``scale``: frame size / 1024 (the thresholds in ``cfg`` are given at 1024 px). ``score``: optional
    ``score(y0, y1, x0, x1) -> (h, w)`` soft margin of the class (> 0 inside) for sub-pixel edges.
    ``neck_frac`` > 0: first drop the pixels beyond the last 1-px slice across the axis that is at least this fraction
    of the object's (median) width, plus the cap's taper (the cannula: ``cfg.cannula_neck_frac``).
    ``component``: ``mask``'s largest component as :func:`largest_component_px` gives it, when the caller has it.
    """
    found = component if component is not None else largest_component_px(mask, cfg.min_line_area * scale * scale)
    if found is None:
        return None
    comp, rows, cols = found
    xy = np.stack([cols, rows], 1).astype(float)
    axis = _axis_from_trocar(xy, trocar)
    if neck_frac > 0.0:
        keep = _without_neck(axis[2], neck_frac, 3.0 * scale)
        if not keep.all():
            comp = comp.copy()
            comp[rows[~keep], cols[~keep]] = False
            rows, cols, xy = rows[keep], cols[keep], xy[keep]
            axis = _axis_from_trocar(xy, trocar)
    out = _line_from_band(comp, xy, axis, occluder, elliptic_cap, fov, cfg, scale, score)
    if not elliptic_cap and cfg.shaft_cap_fit:
        shaft = _shaft_line(xy, axis)
        if shaft is not None and (out is None or abs(out.half_width - shaft[2]) > cfg.shaft_width_tol * shaft[2]):
            out = _cap_on_shaft(comp, xy, shaft, occluder, fov, cfg, scale) or out
    if out is None and cfg.rim_stubs and fov is not None:
        out = _line_from_stub(comp, rows, cols, occluder, fov, cfg, scale, elliptic_cap)
    return out


def _without_neck(s: np.ndarray, frac: float, margin_px: float) -> np.ndarray:
    """Which pixels (their coordinates ``s`` along the axis, px) to keep: up to the last 1-px slice at least ``frac``
    of the shaft's width wide (the median slice), plus the cap's taper from there to its front and ``margin_px``."""
    b = np.floor(s - s.min()).astype(int)
    w = np.bincount(b)
    wref = float(np.median(w[w > 0]))
    wide = np.nonzero(w >= frac * wref)[0]
    if len(wide) == 0:
        return np.ones(len(s), bool)
    taper = 0.5 * wref * (1.0 - math.sqrt(1.0 - frac * frac))
    return b <= wide.max() + taper + margin_px


def _line_from_band(comp, xy, axis, occluder, elliptic_cap, fov, cfg, scale, score) -> LineFeature | None:
    """:func:`extract_line` for a component with a band behind its cap (steps 2–4 of the module docstring);
    ``xy``: its pixels (col, row), ``axis``: their :func:`_axis_from_trocar`."""
    c, u, s = axis
    front = float(s.max())
    # half-width near the front: area per unit length of the last stretch of the band
    near = s > front - cfg.band_to_hw * 2 * max(len(xy) / max(front - float(s.min()), 1.0) / 2.0, 1.0)
    L = float(front - s[near].min())
    r = max(near.sum() / max(L, 1.0) / 2.0, 1.0)
    centre = c + (front - r) * u
    # boundary of the object against visible background (not against an occluder), near the tip
    y0, y1, x0, x1 = _box_around(centre, int(4 * r + 4), comp.shape)
    if x1 - x0 < 3 or y1 - y0 < 3:
        return None
    bp_all = _visible_boundary(comp, (y0, y1, x0, x1), occluder, fov,
                               score=None if score is None else score(y0, y1, x0, x1))
    res = float("inf")
    partial = False
    for _ in range(3):
        # local centre line from the band just behind the cap
        sb = (xy - centre) @ u
        db = np.abs((xy - centre) @ np.array([-u[1], u[0]]))
        band = (sb < -0.3 * r) & (sb > -(cfg.band_to_hw if elliptic_cap else cfg.cannula_band_to_hw) * r) & (db < 2 * r)
        if band.sum() >= 10:
            c_b, u_b = _pca(xy[band])
            u = u_b if u_b @ u > 0 else -u_b
            centre = c_b + float((centre - c_b) @ u) * u
        d = bp_all - centre
        rho = np.hypot(d[:, 0], d[:, 1])
        cosang = (d @ u) / np.maximum(rho, 1e-9)
        sel = (rho > 0.5 * r) & (rho < 1.5 * r) & (cosang > math.cos(math.radians(cfg.cap_half_angle_deg)))
        if sel.sum() < cfg.min_cap_points:
            return None
        side = (d[sel, 0] * u[1] - d[sel, 1] * u[0]) / np.maximum(rho[sel], 1e-9)  # sin of the angle to u
        if side.min() > -0.5 or side.max() < 0.5:
            # the cap is seen on one side only (an occluder or the rim hides the rest): a circle of the
            # band's half-width through the visible arc, if that arc spans enough angle
            ang = np.degrees(np.arctan2(side, cosang[sel]))
            if ang.max() - ang.min() < cfg.min_partial_arc_deg:
                return None
            sb = (xy - centre) @ u
            band = (sb < -0.3 * r) & (sb > -2.3 * r)
            r_band = float(band.sum()) / (2.0 * 2.0 * r) if band.any() else r
            centre, res = fit_circle_fixed(bp_all[sel], r_band, centre)
            r = r_band
            partial = True
            continue
        centre, r, res = fit_circle(bp_all[sel])
        partial = False
    if elliptic_cap and not partial:
        centre = _ellipse_centre(bp_all, centre, u, r, cfg)
    # the band behind the cap must be there: a stub cut by the rim has no reliable line
    sb = (xy - centre) @ u
    if np.count_nonzero((sb < -0.2 * r) & (sb > -1.2 * r)) < 1.0 * r * r:
        return None
    # the tip point itself must be in view; a cap cut by the frame or the rim is fine as long as enough
    # of its arc was seen (checked above: edges beyond the rim or the frame are never used)
    if not _tip_acceptable(centre, res, comp.shape, fov, cfg, scale):
        return None
    if elliptic_cap and cfg.shadow_dir_edges:
        u = _edge_direction(comp, centre, r, u, occluder, fov, cfg)
    return LineFeature(tip=centre, direction=u.copy(), half_width=r, area=len(xy), residual=res)


def _ellipse_centre(bp: np.ndarray, centre: np.ndarray, u: np.ndarray, r: float, cfg: FeatureConfig) -> np.ndarray:
    """The shadow's cap is a conic section of the light's cone around the tip, not a circle: the centre of a
    direct least-squares ellipse through the cap's front half (±90° of ``u`` about the circle fit's ``centre``,
    radius ``r``), where it is plausible; else ``centre``. ``bp``: the cap's boundary points (col, row) px."""
    d = bp - centre
    rho = np.hypot(d[:, 0], d[:, 1])
    cosang = (d @ u) / np.maximum(rho, 1e-9)
    sel = (rho > 0.5 * r) & (rho < 1.6 * r) & (cosang > 0.0)
    side = (d[:, 0] * u[1] - d[:, 1] * u[0]) / np.maximum(rho, 1e-9)
    if sel.sum() >= cfg.min_cap_points and side[sel].min() < -0.8 and side[sel].max() > 0.8:
        (ex, ey), (ea, eb), _ = cv2.fitEllipseDirect(bp[sel].astype(np.float32))
        ec = np.array([ex, ey])
        if np.linalg.norm(ec - centre) < 0.5 * r and 1.2 * r < min(ea, eb) and max(ea, eb) < 4 * r:
            return ec
    return centre


def _shaft_line(xy: np.ndarray, axis: tuple[np.ndarray, np.ndarray, np.ndarray]
                ) -> tuple[np.ndarray, np.ndarray, float] | None:
    """A straight shaft's centre line (point, unit direction towards the tip) and half-width (px), from its
    stretch 4–12 rough half-widths behind the front, away from the cap (where a segmenter may merge the tip
    with its shadow); the half-width is the median over 1-px slices across the line of half their extent
    across it (pixel centres, plus half a pixel each side). ``xy``: the component's pixels (col, row), ``axis``:
    their :func:`_axis_from_trocar`. ``None`` for a component too short to have that stretch. (Not half the
    slices' pixel counts: along a pixel diagonal, 45° ± 1°, the slices hold alternately one and two rows of
    pixels, and that median was 30 % short.)"""
    c, u, s = axis
    front = float(s.max())
    r0 = max(len(xy) / max(front - float(s.min()), 1.0) / 2.0, 1.0)
    shaft = (s >= front - 12.0 * r0) & (s < front - 4.0 * r0)
    if float(s.min()) > front - 12.0 * r0 or shaft.sum() < 10:
        return None
    c_b, u_b = _pca(xy[shaft])
    u = u_b if u_b @ u > 0 else -u_b
    d = xy[shaft] - c_b
    t, q = d @ u, d @ np.array([-u[1], u[0]])
    b = np.floor(t - t.min()).astype(int)
    lo, hi = np.full(b.max() + 1, np.inf), np.full(b.max() + 1, -np.inf)
    np.minimum.at(lo, b, q)
    np.maximum.at(hi, b, q)
    seen = np.isfinite(lo)
    return c_b, u, max(float(np.median(hi[seen] - lo[seen])) / 2.0 + 0.5, 1.0)


def tip_past_occluder(can: np.ndarray, found, trocar: np.ndarray, fov, cfg: FeatureConfig,
                      scale: float) -> LineFeature | None:
    """The cannula's tip on a piece of it seen past an occluder in front of it (the light probe crossing the shaft).

    ``found``: ``can``'s largest component as :func:`largest_component_px` gives it. Other cannula pieces of at
    least r² px (r: the shaft's half-width) lying beyond its front, within r + 2 px (at 1024) of the shaft's centre
    line and starting within ``cfg.occluded_tip_px`` (at 1024) of the front, are the shaft's continuation; the tip
    is placed on the centre line by the cap of the joined mask (:func:`_cap_on_shaft`), the gap in front of the
    pieces counting as occluder (its edges are no cap). None when there is no such piece or no cap on it.
    """
    comp, rows, cols = found
    others = box_components(can & ~comp)  # (no other cannula pixels, the common case: no shaft fit needed)
    if others is None:
        return None
    xy = np.stack([cols, rows], 1).astype(float)
    shaft = _shaft_line(xy, _axis_from_trocar(xy, trocar))
    if shaft is None:
        return None
    c_b, u, r = shaft
    n = np.array([-u[1], u[0]])
    front = float(((xy - c_b) @ u).max())
    (y0, x0), k, lab, stats = others
    reach, gap = r + max(2.0 * scale, 1.0), cfg.occluded_tip_px * scale
    pieces, start = [], math.inf
    for i in range(1, k):
        if stats[i, cv2.CC_STAT_AREA] < r * r:
            continue
        pr, pc = np.nonzero(lab == i)
        p = np.stack([pc + x0, pr + y0], 1).astype(float)
        t, q = (p - c_b) @ u, (p - c_b) @ n
        if float(np.abs(q).max()) <= reach and front < float(t.min()) <= front + gap:
            pieces.append(p)
            start = min(start, float(t.min()))
    if not pieces:
        return None
    joined = comp.copy()
    for p in pieces:
        joined[p[:, 1].astype(int), p[:, 0].astype(int)] = True
    jxy = np.concatenate([xy, *pieces])
    # the gap between the front and the pieces, across the shaft: what hides the cannula there is no cap edge
    by0, by1, bx0, bx1 = _box_around(c_b + 0.5 * (front + start) * u, int(0.5 * (start - front) + 2 * r + 4), can.shape)
    gy, gx = np.mgrid[by0:by1, bx0:bx1]
    d = np.stack([gx - c_b[0], gy - c_b[1]], -1)
    occ = np.zeros(can.shape, bool)
    occ[by0:by1, bx0:bx1] = ((d @ u > front - 1.0) & (d @ u < start + 1.0) & (np.abs(d @ n) <= reach + 1.0)
                             & ~joined[by0:by1, bx0:bx1])
    return _cap_on_shaft(joined, jxy, shaft, occ, fov, cfg, scale)


def _cap_on_shaft(comp: np.ndarray, xy: np.ndarray, shaft: tuple[np.ndarray, np.ndarray, float],
                  occluder: np.ndarray | None, fov, cfg: FeatureConfig, scale: float) -> LineFeature | None:
    """A straight shaft's tip on its centre line ``shaft`` = (point, direction, half-width r) from
    :func:`_shaft_line`: the tip's position s along the line is the median of s_p = t_p − √(r² − q_p²) over
    the cap's boundary points (t_p, q_p: along and across the line). Points of a lobe (the tip merged with
    its shadow) disagree with the median and are left out; at least ``min_cap_points`` must agree within
    2 px (at 1024) and span ``shaft_cap_min_arc_deg`` of arc."""
    c_b, u, r = shaft
    front_t = float(((xy - c_b) @ u).max())
    box = _box_around(c_b + (front_t - r) * u, int(3 * r + 4), comp.shape)
    if box[1] - box[0] < 3 or box[3] - box[2] < 3:
        return None
    bp = _visible_boundary(comp, box, occluder, fov)
    n = np.array([-u[1], u[0]])
    t, q = (bp - c_b) @ u, (bp - c_b) @ n
    cap = (np.abs(q) < 0.95 * r) & (t > front_t - 2.5 * r)
    if cap.sum() < cfg.min_cap_points:
        return None
    s_p = t[cap] - np.sqrt(r * r - q[cap] ** 2)
    s_tip = float(np.median(s_p))
    centre = c_b + s_tip * u
    d = bp[cap] - centre
    err = np.hypot(d[:, 0], d[:, 1]) - r
    ok = np.abs(err) <= max(2.0 * scale, 0.5)
    if ok.sum() < cfg.min_cap_points:
        return None
    ang = np.degrees(np.arctan2(d[ok] @ n, d[ok] @ u))
    if ang.max() - ang.min() < cfg.shaft_cap_min_arc_deg:
        return None
    s_tip = float(np.median(s_p[ok]))
    centre = c_b + s_tip * u
    d = bp[cap][ok] - centre
    res = float(np.sqrt(np.mean((np.hypot(d[:, 0], d[:, 1]) - r) ** 2)))
    if not _tip_acceptable(centre, res, comp.shape, fov, cfg, scale):
        return None
    return LineFeature(tip=centre, direction=u.copy(), half_width=r, area=len(xy), residual=res)


def _edge_direction(comp: np.ndarray, centre: np.ndarray, r: float, u: np.ndarray, occluder: np.ndarray | None,
                    fov, cfg: FeatureConfig) -> np.ndarray:
    """The band's direction from its two long edges just behind the cap (``band_to_hw`` half-widths): one
    direction shared by two parallel lines (the pooled scatter of each side's boundary points about its own
    mean), so a rim or an occluder that cuts one edge shorter, or cuts the band obliquely, does not tilt it
    as it tilts the PCA of the band's pixels. ``u`` itself when neither side has ``min_edge_points``."""
    bp = _visible_boundary(comp, _box_around(centre, int((cfg.band_to_hw + 1.5) * r + 4), comp.shape), occluder, fov,
                           rim_gap=2.0)
    out = u
    for _ in range(3):
        d = bp - centre
        s, q = d @ out, d @ np.array([-out[1], out[0]])
        band = (s < -0.3 * r) & (s > -cfg.band_to_hw * r) & (np.abs(q) > 0.5 * r) & (np.abs(q) < 1.6 * r)
        scatter = np.zeros((2, 2))
        for side in (band & (q > 0), band & (q < 0)):
            if side.sum() >= cfg.min_edge_points:
                e = bp[side] - bp[side].mean(0)
                scatter += e.T @ e
        if not scatter.any():
            return out
        w, v = np.linalg.eigh(scatter)
        n = v[:, int(np.argmax(w))]
        out = n if n @ out > 0 else -n
    return out


def _tip_acceptable(centre: np.ndarray, res: float, shape: tuple[int, int], fov, cfg: FeatureConfig,
                    scale: float) -> bool:
    """The tip point ``rim_margin`` inside the frame and the field of view, its cap fit's rms residual
    (px) within ``max_cap_residual``."""
    H, W = shape
    margin = cfg.rim_margin * scale
    if not (margin <= centre[0] <= W - 1 - margin and margin <= centre[1] <= H - 1 - margin):
        return False
    if fov is not None and math.hypot(centre[0] - fov[0], centre[1] - fov[1]) > fov[2] - margin:
        return False
    return res <= cfg.max_cap_residual * max(scale * 2, 0.5)


def _line_from_stub(comp: np.ndarray, rows: np.ndarray, cols: np.ndarray, occluder: np.ndarray | None,
                    fov: tuple[float, float, float], cfg: FeatureConfig, scale: float,
                    elliptic_cap: bool = False) -> LineFeature | None:
    """A component cut by the field-of-view rim right behind its cap: the tip from the cap's arc alone;
    ``rows, cols``: its pixels (``np.nonzero(comp)``). With ``elliptic_cap`` and ``cfg.stub_ellipse`` (the
    shadow) the circle's centre is refined by the ellipse of the band fit (:func:`_ellipse_centre`)."""
    H, W = comp.shape
    y0, y1 = max(int(rows.min()) - 2, 0), min(int(rows.max()) + 3, H)
    x0, x1 = max(int(cols.min()) - 2, 0), min(int(cols.max()) + 3, W)
    gy, gx = np.mgrid[y0:y1, x0:x1]
    rad = np.hypot(gx - fov[0], gy - fov[1])
    inside = comp[y0:y1, x0:x1]
    at_rim = inside & ((rad > fov[2] - 3.0) | (gx <= 1) | (gy <= 1) | (gx >= W - 2) | (gy >= H - 2))
    if not at_rim.any():
        return None  # not a stub: the band fit's verdict stands
    outside = ~inside & (rad < fov[2] - 1.0) & (gx > 0) & (gy > 0) & (gx < W - 1) & (gy < H - 1)
    if occluder is not None:
        outside &= ~occluder[y0:y1, x0:x1]
    bp = boundary_points(inside, outside) + np.array([x0, y0])
    n = len(bp)
    if n < cfg.min_cap_points:
        return None
    # circles through fixed-seed triples of boundary points (same mask → same tip); the one with most inliers
    rng = np.random.default_rng(0)
    tri = bp[rng.integers(0, n, (400, 3))]
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    d = 2.0 * (a[:, 0] * (b[:, 1] - c[:, 1]) + b[:, 0] * (c[:, 1] - a[:, 1]) + c[:, 0] * (a[:, 1] - b[:, 1]))
    ok = np.abs(d) > 1e-6
    a, b, c, d = a[ok], b[ok], c[ok], d[ok]
    sa, sb, sc = (a ** 2).sum(1), (b ** 2).sum(1), (c ** 2).sum(1)
    cx = (sa * (b[:, 1] - c[:, 1]) + sb * (c[:, 1] - a[:, 1]) + sc * (a[:, 1] - b[:, 1])) / d
    cy = (sa * (c[:, 0] - b[:, 0]) + sb * (a[:, 0] - c[:, 0]) + sc * (b[:, 0] - a[:, 0])) / d
    r = np.hypot(a[:, 0] - cx, a[:, 1] - cy)
    lo, hi = (v * scale for v in cfg.stub_radius_px)
    keep = (r >= lo) & (r <= hi)
    if not keep.any():
        return None
    cx, cy, r = cx[keep], cy[keep], r[keep]
    dist = np.abs(np.hypot(bp[None, :, 0] - cx[:, None], bp[None, :, 1] - cy[:, None]) - r[:, None])
    tol = cfg.stub_inlier_px * scale
    best = int(np.argmax((dist < tol).sum(1)))
    inl = bp[dist[best] < tol]
    if len(inl) < cfg.min_cap_points:
        return None
    centre, radius, res = fit_circle(inl)
    if not lo <= radius <= hi:
        return None
    arc = _arc_axis(inl, centre)
    if arc is None or arc[1] < cfg.stub_min_arc_deg:
        return None
    u = arc[0]
    if float(np.hypot(cols - centre[0], rows - centre[1]).max()) > cfg.stub_max_len * radius:
        return None  # a longer object is no stub: the band fit's verdict stands
    rim_c = np.array([gx[at_rim].mean(), gy[at_rim].mean()])
    if float((centre - rim_c) @ u) <= 0.0:
        return None  # the arc must face away from where the object enters the view
    if elliptic_cap and cfg.stub_ellipse:
        centre = _ellipse_centre(bp, centre, u, radius, cfg)
    if not _tip_acceptable(centre, res, comp.shape, fov, cfg, scale):
        return None
    return LineFeature(tip=centre, direction=u, half_width=float(radius), area=int(rows.size), residual=res,
                       stub_kind="rim")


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
    bp = _visible_boundary(comp, box, occluder, fov, frame_edge=True)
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
    arc = _arc_axis(bp[inl], c)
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
    c, u, s = _axis_from_trocar(xy, trocar)
    front = float(s.max())
    reach = min(front - float(s.min()), 120.0 * scale)
    near = s > front - reach
    hw = max(float(near.sum()) / max(reach, 1.0) / 2.0, 1.0)
    near = s > front - min(reach, 8.0 * hw)
    if near.sum() < 10 or reach < 3.0 * hw:
        return None
    c, ub = _pca(xy[near])
    u = ub if ub @ u > 0 else -ub
    return c, u, hw, near, float(((xy[near] - c) @ u).max())


def shadow_behind_cover(mask: np.ndarray, tip: LineFeature, light_tip: np.ndarray, trocar: np.ndarray,
                        cover: np.ndarray, fov, cfg: FeatureConfig = FeatureConfig(),
                        scale: float = 0.5, cannula: np.ndarray | None = None, component=None) -> LineFeature | None:
    """The tip of a shadow ``mask`` whose cap is hidden: its front borders ``cover`` (the target in front of the
    shadow, the target's shadow merged with it — dark on dark, no edge between them) rather than background, so
    no cap fit is possible. Never under the ``cannula``: a shadow tip hidden there is the tip meeting its shadow,
    and a tip placed beside it would hide that (held-out seed 2027, episode 85: a contact). The shadow of the tip lies on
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
    y0, y1, x0, x1 = _box_around(c + front * u, int(3 * hw + 4), mask.shape)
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


def _arc_axis(points: np.ndarray, centre: np.ndarray) -> tuple[np.ndarray, float] | None:
    """An arc of ``points`` about ``centre``: its unit mid-direction and its angular span (deg) about it; None
    when the points surround the centre evenly (no mid-direction)."""
    v = points - centre
    ang = np.arctan2(v[:, 1], v[:, 0])
    mid = np.array([np.cos(ang).mean(), np.sin(ang).mean()])
    if np.hypot(*mid) < 1e-6:
        return None
    u = mid / np.hypot(*mid)
    da = ang - math.atan2(u[1], u[0])
    rel = np.degrees(np.arctan2(np.sin(da), np.cos(da)))
    return u, float(rel.max() - rel.min())


def extract_features(labels: np.ndarray, trocar: np.ndarray, fov: tuple[float, float, float] | None = None,
                     cfg: FeatureConfig = FeatureConfig(), blobs: bool = True,
                     logits: np.ndarray | None = None, shadow_occluder: np.ndarray | None = None,
                     light_tip: np.ndarray | None = None, cover: np.ndarray | None = None) -> Features:
    """All features of a (H, W) label mask (DESIGN §2 classes); ``trocar`` (col, row) px.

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
    if cfg.occluded_tip_px > 0.0 and can_comp is not None:
        tip = tip_past_occluder(can, can_comp, trocar, fov, cfg, scale) or tip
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
    (benchmark 168: the ring 120 px at 512 from the cannula tip, the shadow's cap on it, the shadow called missing).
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


def observation_from_features(f: Features, marks: HandMarks, size: int, **info) -> Observation:
    """The controller's Observation: measured cannula / shadow tips, hand-marked static points."""
    return Observation(
        size=size,
        tip=None if f.tip is None else f.tip.tip, tip_dir=None if f.tip is None else f.tip.direction,
        shadow_tip=None if f.shadow is None else f.shadow.tip,
        shadow_dir=None if f.shadow is None else f.shadow.direction,
        target=marks.target, target_shadow=marks.target_shadow, light_tip=marks.light_tip, trocar=marks.trocar,
        info={"seg_target": f.target, "seg_target_shadow": f.target_shadow,
              "shadow_stub": f.shadow is not None and f.shadow.stub,
              "shadow_stub_kind": f.shadow.stub_kind if f.shadow is not None else "", **info})
