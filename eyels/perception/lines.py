"""Line objects (the cannula, its shadow) from a class mask: tip, direction, half-width (sub-pixel, px (col, row)).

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
from dataclasses import dataclass

import cv2
import numpy as np

from eyels.perception.masks import (boundary_points, fit_circle, fit_circle_fixed, largest_component_px)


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


def pca(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c = xy.mean(0)
    d = xy - c
    w, v = np.linalg.eigh(d.T @ d)
    return c, v[:, np.argmax(w)]


def axis_from_trocar(xy: np.ndarray, trocar: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PCA centre ``c`` and unit axis ``u`` of the points ``xy``, ``u`` oriented from the trocar to the far end
    (the end farther from the trocar is the tip end), and each point's coordinate ``s`` along it."""
    c, u = pca(xy)
    s = (xy - c) @ u
    if np.linalg.norm(c + s.min() * u - trocar) > np.linalg.norm(c + s.max() * u - trocar):
        u, s = -u, -s
    return c, u, s


def box_around(centre: np.ndarray, reach: int, shape: tuple[int, int]) -> tuple[int, int, int, int]:
    """(y0, y1, x0, x1): the pixels within ``reach`` of ``centre`` (col, row), clipped to a frame of ``shape``."""
    H, W = shape
    return (int(max(centre[1] - reach, 0)), int(min(centre[1] + reach + 1, H)),
            int(max(centre[0] - reach, 0)), int(min(centre[0] + reach + 1, W)))


def visible_boundary(comp: np.ndarray, box: tuple[int, int, int, int], occluder: np.ndarray | None, fov,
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
    axis = axis_from_trocar(xy, trocar)
    if neck_frac > 0.0:
        keep = _without_neck(axis[2], neck_frac, 3.0 * scale)
        if not keep.all():
            comp = comp.copy()
            comp[rows[~keep], cols[~keep]] = False
            rows, cols, xy = rows[keep], cols[keep], xy[keep]
            axis = axis_from_trocar(xy, trocar)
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
    ``xy``: its pixels (col, row), ``axis``: their :func:`axis_from_trocar`."""
    c, u, s = axis
    front = float(s.max())
    # half-width near the front: area per unit length of the last stretch of the band
    near = s > front - cfg.band_to_hw * 2 * max(len(xy) / max(front - float(s.min()), 1.0) / 2.0, 1.0)
    L = float(front - s[near].min())
    r = max(near.sum() / max(L, 1.0) / 2.0, 1.0)
    centre = c + (front - r) * u
    # boundary of the object against visible background (not against an occluder), near the tip
    y0, y1, x0, x1 = box_around(centre, int(4 * r + 4), comp.shape)
    if x1 - x0 < 3 or y1 - y0 < 3:
        return None
    bp_all = visible_boundary(comp, (y0, y1, x0, x1), occluder, fov,
                               score=None if score is None else score(y0, y1, x0, x1))
    res = float("inf")
    partial = False
    for _ in range(3):
        # local centre line from the band just behind the cap
        sb = (xy - centre) @ u
        db = np.abs((xy - centre) @ np.array([-u[1], u[0]]))
        band = (sb < -0.3 * r) & (sb > -(cfg.band_to_hw if elliptic_cap else cfg.cannula_band_to_hw) * r) & (db < 2 * r)
        if band.sum() >= 10:
            c_b, u_b = pca(xy[band])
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
    their :func:`axis_from_trocar`. ``None`` for a component too short to have that stretch. (Not half the
    slices' pixel counts: along a pixel diagonal, 45° ± 1°, the slices hold alternately one and two rows of
    pixels, and that median was 30 % short.)"""
    c, u, s = axis
    front = float(s.max())
    r0 = max(len(xy) / max(front - float(s.min()), 1.0) / 2.0, 1.0)
    shaft = (s >= front - 12.0 * r0) & (s < front - 4.0 * r0)
    if float(s.min()) > front - 12.0 * r0 or shaft.sum() < 10:
        return None
    c_b, u_b = pca(xy[shaft])
    u = u_b if u_b @ u > 0 else -u_b
    d = xy[shaft] - c_b
    t, q = d @ u, d @ np.array([-u[1], u[0]])
    b = np.floor(t - t.min()).astype(int)
    lo, hi = np.full(b.max() + 1, np.inf), np.full(b.max() + 1, -np.inf)
    np.minimum.at(lo, b, q)
    np.maximum.at(hi, b, q)
    seen = np.isfinite(lo)
    return c_b, u, max(float(np.median(hi[seen] - lo[seen])) / 2.0 + 0.5, 1.0)


def _cap_on_shaft(comp: np.ndarray, xy: np.ndarray, shaft: tuple[np.ndarray, np.ndarray, float],
                  occluder: np.ndarray | None, fov, cfg: FeatureConfig, scale: float) -> LineFeature | None:
    """A straight shaft's tip on its centre line ``shaft`` = (point, direction, half-width r) from
    :func:`_shaft_line`: the tip's position s along the line is the median of s_p = t_p − √(r² − q_p²) over
    the cap's boundary points (t_p, q_p: along and across the line). Points of a lobe (the tip merged with
    its shadow) disagree with the median and are left out; at least ``min_cap_points`` must agree within
    2 px (at 1024) and span ``shaft_cap_min_arc_deg`` of arc."""
    c_b, u, r = shaft
    front_t = float(((xy - c_b) @ u).max())
    box = box_around(c_b + (front_t - r) * u, int(3 * r + 4), comp.shape)
    if box[1] - box[0] < 3 or box[3] - box[2] < 3:
        return None
    bp = visible_boundary(comp, box, occluder, fov)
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
    bp = visible_boundary(comp, box_around(centre, int((cfg.band_to_hw + 1.5) * r + 4), comp.shape), occluder, fov,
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
    arc = arc_axis(inl, centre)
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


def arc_axis(points: np.ndarray, centre: np.ndarray) -> tuple[np.ndarray, float] | None:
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
