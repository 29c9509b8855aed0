"""Pure geometry of what the renderer draws and labels: the target's membrane flap or lesion, the
light-probe shaft, occlusion tests, and the keypoints with their visibility flags.

Nothing here draws pixels; the renderer and the tests both use these functions, so a label and
its independent check come from the same definitions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from eyels import geometry as g
from eyels.scene import Scene

#: the light probe (endo-illuminator) shaft radius, mm (a 25 G light pipe)
LIGHT_PROBE_RADIUS_MM = 0.26

CLASS_NAMES = ("background", "cannula", "cannula_shadow", "target", "target_shadow")
KEYPOINT_NAMES = ("cannula_tip", "cannula_shadow_tip", "target", "target_shadow", "light_tip", "trocar")

BACKGROUND, CANNULA, CANNULA_SHADOW, TARGET, TARGET_SHADOW = range(5)


@dataclass(frozen=True)
class Keypoint:
    """An image point (col, row) px — it may lie outside the frame — and whether it can be seen."""

    xy: np.ndarray
    visible: bool

    def to_dict(self) -> dict:
        return {"xy": [float(self.xy[0]), float(self.xy[1])], "visible": bool(self.visible)}


# --------------------------------------------------------------------------- the target's shape


@dataclass(frozen=True)
class Flap:
    """A floating target's membrane flap: a planar leaf with the target point at its tip (on its edge).

    ``origin`` is the target point; ``u``, ``v`` span the plane, ``normal`` = u × v. ``outline`` holds
    the polygon in plane coordinates (s, w) mm; ``raster`` is its inside-mask over ``extent``
    (s0, s1, w0, w1) at ``raster.shape`` resolution, for exact per-pixel tests.
    """

    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray
    normal: np.ndarray
    outline: np.ndarray
    raster: np.ndarray
    rim: np.ndarray
    extent: tuple[float, float, float, float]

    def vertices(self, per_edge: int = 1) -> np.ndarray:
        """Outline vertices in the world (mm); ``per_edge`` > 1 subdivides every edge."""
        o = self.outline
        if per_edge > 1:
            nxt = np.roll(o, -1, axis=0)
            t = np.linspace(0.0, 1.0, per_edge, endpoint=False)[None, :, None]
            o = (o[:, None, :] + t * (nxt - o)[:, None, :]).reshape(-1, 2)
        return self.origin + o[:, :1] * self.u + o[:, 1:] * self.v

    def hit(self, origin: np.ndarray, ends: np.ndarray, t_max: float = 1.0):
        """Where segments origin→ends (N, 3) cross the flap: (hit mask (N,), segment parameter t (N,)).

        A hit needs 0 < t < t_max and the crossing inside the outline.
        """
        o = np.asarray(origin, float)
        e = np.asarray(ends, float).reshape(-1, 3)
        d = e - o
        den = d @ self.normal
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((self.origin - o) @ self.normal) / den
        ok = np.isfinite(t) & (t > 1e-9) & (t < t_max)
        x = o + np.where(ok, t, 0.0)[:, None] * d - self.origin
        s, w = x @ self.u, x @ self.v
        s0, s1, w0, w1 = self.extent
        h, wd = self.raster.shape
        ci = np.floor((s - s0) / (s1 - s0) * wd).astype(np.int64)
        ri = np.floor((w - w0) / (w1 - w0) * h).astype(np.int64)
        inb = ok & (ci >= 0) & (ci < wd) & (ri >= 0) & (ri < h)
        hit = np.zeros(len(e), bool)
        hit[inb] = self.raster[ri[inb], ci[inb]]
        return hit, t

    def rim_weight(self, origin: np.ndarray, ends: np.ndarray) -> np.ndarray:
        """0..1 closeness to the outline (for a bright rim) where the segments cross the plane."""
        o = np.asarray(origin, float)
        e = np.asarray(ends, float).reshape(-1, 3)
        d = e - o
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((self.origin - o) @ self.normal) / (d @ self.normal)
        x = o + np.nan_to_num(t)[:, None] * d - self.origin
        s, w = x @ self.u, x @ self.v
        s0, s1, w0, w1 = self.extent
        h, wd = self.rim.shape
        ci = np.clip(((s - s0) / (s1 - s0) * wd).astype(np.int64), 0, wd - 1)
        ri = np.clip(((w - w0) / (w1 - w0) * h).astype(np.int64), 0, h - 1)
        return self.rim[ri, ci]


def _shape_rng(scene: Scene) -> np.random.Generator:
    t = [int(round(c * 1e6)) & 0xFFFFFFFF for c in scene.target.xyz]
    return np.random.default_rng(np.random.SeedSequence([int(scene.texture_seed) & 0xFFFFFFFF, 77, *t]))


@lru_cache(maxsize=64)
def _flap_cached(texture_seed: int, xyz: tuple[float, float, float]) -> Flap:
    t = [int(round(c * 1e6)) & 0xFFFFFFFF for c in xyz]
    rng = np.random.default_rng(np.random.SeedSequence([int(texture_seed) & 0xFFFFFFFF, 77, *t]))
    T = np.asarray(xyz, float)
    # plane normal: tilted from +z (towards the microscope) by up to 40 degrees
    tilt = math.radians(rng.uniform(5.0, 40.0))
    az = rng.uniform(0.0, 2.0 * math.pi)
    n = np.array([math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), math.cos(tilt)])
    a = np.cross(n, [1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.cross(n, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    ang = rng.uniform(0.0, 2.0 * math.pi)
    u = math.cos(ang) * a + math.sin(ang) * b
    if u[2] < 0:  # the leaf extends from the target point upwards, never into the retina
        u = -u
    v = np.cross(n, u)
    length = rng.uniform(0.55, 0.95)
    width = rng.uniform(0.30, 0.55)
    k = 14
    s = length * (1.0 - np.cos(np.linspace(0.0, math.pi, k + 1))) / 2.0  # denser near both ends
    prof = np.clip(np.sin(np.pi * s / length), 0.0, 1.0) ** 0.75
    prof[-1] = 0.0
    up = width * 0.55 * prof * (1.0 + 0.18 * rng.standard_normal(k + 1)) * np.minimum(1.0, 3.0 * s / length + 0.2)
    lo = -width * 0.45 * prof * (1.0 + 0.18 * rng.standard_normal(k + 1)) * np.minimum(1.0, 3.0 * s / length + 0.2)
    # a ragged torn end
    up[-3:] *= rng.uniform(0.6, 1.2, 3)
    lo[-3:] *= rng.uniform(0.6, 1.2, 3)
    up[0] = lo[0] = 0.0
    outline = np.concatenate([np.stack([s, up], 1), np.stack([s[::-1], lo[::-1]], 1)[1:-1]], axis=0)
    pad = 0.02
    s0, s1 = float(outline[:, 0].min() - pad), float(outline[:, 0].max() + pad)
    w0, w1 = float(outline[:, 1].min() - pad), float(outline[:, 1].max() + pad)
    res = 384
    scale = res / max(s1 - s0, w1 - w0)
    W = int(math.ceil((s1 - s0) * scale))
    H = int(math.ceil((w1 - w0) * scale))
    s1, w1 = s0 + W / scale, w0 + H / scale
    raster = np.zeros((H, W), np.uint8)
    pts = np.stack([(outline[:, 0] - s0) * scale - 0.5, (outline[:, 1] - w0) * scale - 0.5], 1)
    cv2.fillPoly(raster, [np.round(pts * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
    dist = cv2.distanceTransform(raster, cv2.DIST_L2, 3) / scale  # mm to the outline
    rim = np.exp(-dist / 0.03).astype(np.float32) * raster
    return Flap(T, u, v, n, outline, raster.astype(bool), rim, (s0, s1, w0, w1))


def target_flap(scene: Scene) -> Flap | None:
    """The floating target's membrane flap (deterministic in the scene); None for a retinal target."""
    if scene.target.kind != "floating":
        return None
    return _flap_cached(int(scene.texture_seed), tuple(float(c) for c in scene.target.xyz))


def lesion_radius_mm(scene: Scene) -> float:
    """Radius of a retinal target's lesion/marker, mm (deterministic in the scene)."""
    return float(_shape_rng(scene).uniform(0.24, 0.38))


# --------------------------------------------------------------------------- points and occlusion


def cannula_segment(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """The cannula's axis: (trocar = RCM, tip), mm."""
    return np.asarray(scene.rcm, float), scene.tip


def probe_segment(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """The light probe's axis: (its trocar, its tip = the light), mm."""
    return np.asarray(scene.light.trocar, float), scene.L


def target_shadow_point(scene: Scene) -> np.ndarray:
    """The target's shadow on the retina: the shadow of the point for a floating target, the target itself
    for a retinal one."""
    t = np.asarray(scene.target.xyz, float)
    return t if scene.target.kind == "retinal" else g.shadow_point(scene.L, t, scene.eye_radius)


def in_cone(scene: Scene, p: np.ndarray) -> np.ndarray:
    """True where points lie inside the light probe's illumination cone."""
    d = np.asarray(p, float) - scene.L
    ax = np.asarray(scene.light.axis, float)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = (d @ ax) / np.linalg.norm(d, axis=-1)
    return c >= math.cos(math.radians(scene.light.half_angle_deg))


def on_visible_retina(scene: Scene, p: np.ndarray) -> np.ndarray:
    """True where points lie on the lower hemisphere inside the visible disk."""
    p = np.asarray(p, float)
    return (p[..., 2] < 0.0) & g.in_visible_range(p, scene.visible_radius)


def in_fov_px(scene: Scene, xy: np.ndarray) -> np.ndarray:
    """True where image points lie inside the circular field of view (and the frame)."""
    cam = scene.camera
    xy = np.asarray(xy, float)
    r = g.fov_radius_px(cam, scene.visible_radius, scene.eye_radius)
    d = np.hypot(xy[..., 0] - cam.center, xy[..., 1] - cam.center)
    inside = (xy[..., 0] >= -0.5) & (xy[..., 0] <= cam.size - 0.5) & (xy[..., 1] >= -0.5) & (xy[..., 1] <= cam.size - 0.5)
    return np.isfinite(d) & (d <= r) & inside


def hidden_by_cannula(scene: Scene, p: np.ndarray) -> bool:
    """True where the camera's line of sight to ``p`` passes through the cannula before reaching it."""
    a, b = cannula_segment(scene)
    return bool(g.ray_hits_capsule(scene.camera.position, np.asarray(p, float), a, b, g.CANNULA_RADIUS_MM))


def hidden_by_probe(scene: Scene, p: np.ndarray) -> bool:
    a, b = probe_segment(scene)
    return bool(g.ray_hits_capsule(scene.camera.position, np.asarray(p, float), a, b, LIGHT_PROBE_RADIUS_MM))


def hidden_by_flap(scene: Scene, p: np.ndarray) -> bool:
    f = target_flap(scene)
    if f is None:
        return False
    hit, _ = f.hit(scene.camera.position, np.asarray(p, float)[None], t_max=1.0 - 1e-9)
    return bool(hit[0])


def pixel_retina(scene: Scene, xy: np.ndarray) -> np.ndarray | None:
    """The retina point behind the centre of the pixel that holds image point ``xy``; None outside."""
    cam = scene.camera
    c, r = np.round(np.asarray(xy, float))
    if not (0 <= c < cam.size and 0 <= r < cam.size):
        return None
    P = g.pixel_to_retina(cam, np.array([c, r]), scene.eye_radius)
    if not np.all(np.isfinite(P)) or not on_visible_retina(scene, P):
        return None
    return P


def keypoints(scene: Scene) -> dict[str, Keypoint]:
    """The six keypoints of docs/ARCHITECTURE.md, Frames: exact projections with visibility flags (pure geometry).

    visible = inside the circular field of view and not hidden behind the cannula (nor the light probe,
    nor the target's flap). The cannula shadow tip and a floating target's shadow also need to fall on
    the visible retina inside the light cone; the shadow tip's own pixel must show the shadow too (so
    a visible shadow tip always lies inside the shadow mask). A retinal target's shadow is the target.
    """
    cam = scene.camera
    tip = scene.tip
    L = scene.L
    T = np.asarray(scene.target.xyz, float)
    TS = target_shadow_point(scene)
    CS = g.shadow_point(L, tip, scene.eye_radius)
    rcm = np.asarray(scene.rcm, float)
    pts = np.stack([tip, CS, T, TS, L, rcm])
    xy = g.project(cam, pts)
    fov = in_fov_px(scene, xy)
    floating = scene.target.kind == "floating"
    # the pixel that holds the shadow tip: its own retina point must show the shadow as well
    P = pixel_retina(scene, xy[1])
    allp = np.vstack([pts, P[None] if P is not None else np.zeros((1, 3))])
    # every occlusion test at once: is the line of sight from the camera to each point blocked?
    C = cam.position
    a, b = cannula_segment(scene)
    pa, pb = probe_segment(scene)
    hid_c = g.segment_segment_distance(C, allp, a, b) <= g.CANNULA_RADIUS_MM
    hid_p = g.segment_segment_distance(C, allp, pa, pb) <= LIGHT_PROBE_RADIUS_MM
    flap = target_flap(scene)
    hid_f = flap.hit(C, allp, t_max=1.0 - 1e-9)[0] if flap is not None else np.zeros(len(allp), bool)
    lit = on_visible_retina(scene, allp) & in_cone(scene, allp)
    free = ~(hid_c | hid_p | hid_f)
    TIP, SH, TG, TSH, LT, TR, PIX = range(7)
    pix_ok = (P is not None and bool(lit[PIX] and free[PIX])
              and bool(g.segment_segment_distance(L, P, a, b) <= g.CANNULA_RADIUS_MM))
    vis = {
        "cannula_tip": bool(fov[TIP] and not hid_p[TIP] and not hid_f[TIP]),
        "cannula_shadow_tip": bool(fov[SH] and lit[SH] and free[SH]) and pix_ok,
        "target": bool(fov[TG] and not hid_c[TG] and not hid_p[TG]),
        "target_shadow": bool(fov[TSH] and not hid_c[TSH] and not hid_p[TSH]
                              and (not floating or (lit[TSH] and not hid_f[TSH]))),
        "light_tip": bool(fov[LT] and not hid_c[LT]),
        "trocar": bool(fov[TR] and not hid_c[TR] and not hid_p[TR]),
    }
    return {name: Keypoint(xy[i].copy(), vis[name]) for i, name in enumerate(KEYPOINT_NAMES)}
