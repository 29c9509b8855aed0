"""The procedural microscope renderer: a frame and its exact labels from a :class:`Scene`.

Static layers are cached: per camera the retina point behind every pixel, the field-of-view mask
and the vignetting; per (camera, texture) the fundus albedo; per (camera, texture, light) the lit
background with and without the direct light. A frame then costs only work inside small regions
around the cannula, its shadow, the target and the light probe, plus a few cheap full-frame ops
(blur, colour gain, a noise tile at a random offset).

Every label is an exact per-pixel geometric test on the retina point (or camera ray) of the pixel
centre: a pixel is cannula shadow iff the segment from the light to its retina point passes within
the shaft radius of the shaft (a capsule), cannula iff its camera ray does, and so on. Nearer
surfaces win (z-buffer), so a shadow hidden under the cannula is labeled cannula.

Label order, last wins: retinal lesion (target) < target shadow < cannula shadow (a shadow falling on a
retinal target or on the target's shadow is labeled cannula shadow, so the shadow tip is never cut) <
objects in front of the retina by depth: cannula, target flap, light probe (the probe is background:
it has no class). Shadows are labeled only inside the light cone and the circular field of view;
everything outside the field of view is black and background.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from eyels import geometry as g
import eyels.render.objects as ob
from eyels.render.cache import LRU, CameraCache, load_photo
from eyels.render.config import RenderConfig, RenderError, render_config_from
from eyels.render.fundus import EXTENT_MM, fundus_texture, mean_colour
from eyels.scene import Scene


@dataclass
class Frame:
    """One rendered frame: RGB image, class map (classes of docs/ARCHITECTURE.md, Frames), keypoints, and its scene."""

    image: np.ndarray  # (H, W, 3) uint8 RGB
    mask: np.ndarray  # (H, W) uint8 class ids
    keypoints: dict[str, ob.Keypoint]
    scene: Scene
    info: dict = field(default_factory=dict)


# --------------------------------------------------------------------------- small vector helpers


def _closest(p0: np.ndarray, P: tuple[np.ndarray, np.ndarray, np.ndarray], q0: np.ndarray, q1: np.ndarray):
    """Closest points of the segments p0–P (P per pixel, as x, y, z component arrays) and q0–q1.

    Returns (distance, s on p0–P, t on q0–q1). The same clamped method and the same arithmetic, in
    the same order, as :func:`eyels.geometry.segment_segment_distance` (Ericson §5.1.9), so the
    distances agree with it to the last bit; component arrays just avoid (N, 3) reductions.
    """
    px, py, pz = P
    d1x, d1y, d1z = px - p0[0], py - p0[1], pz - p0[2]
    d2 = q1 - q0
    r = p0 - q0
    a = d1x * d1x + d1y * d1y + d1z * d1z
    e = float(d2 @ d2)
    f = float(np.sum(d2 * r, axis=-1))
    c = d1x * r[0] + d1y * r[1] + d1z * r[2]
    b = d1x * d2[0] + d1y * d2[1] + d1z * d2[2]
    denom = a * e - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(denom > 1e-12, np.clip((b * f - c * e) / denom, 0.0, 1.0), 0.0)
        t = (b * s + f) / e
        s = np.where(t < 0.0, np.clip(-c / a, 0.0, 1.0), np.where(t > 1.0, np.clip((b - c) / a, 0.0, 1.0), s))
    t = np.clip(t, 0.0, 1.0)
    wx = (p0[0] + s * d1x) - (q0[0] + t * d2[0])
    wy = (p0[1] + s * d1y) - (q0[1] + t * d2[1])
    wz = (p0[2] + s * d1z) - (q0[2] + t * d2[2])
    return np.sqrt(wx * wx + wy * wy + wz * wz), s, t


def _dot(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", u, v)


def _unit(v: np.ndarray) -> np.ndarray:
    if v.ndim == 2:
        return v / np.maximum(np.sqrt(_dot(v, v)), 1e-12)[:, None]
    return v / max(float(np.linalg.norm(v)), 1e-12)


def _tone(x: np.ndarray, knee: float = 0.72) -> np.ndarray:
    """Soft highlight roll-off above ``knee`` (display units 0..1), like a camera's shoulder."""
    x = np.asarray(x, np.float32)
    over = np.maximum(x - knee, 0.0)
    return np.minimum(x, knee) + (1.0 - knee) * (1.0 - np.exp(-over / (1.0 - knee)))


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


# --------------------------------------------------------------------------- the renderer


class Renderer:
    """Renders frames with exact labels. Build once, call :meth:`render` per frame.

    ``Renderer(cfg)`` validates the config (and loads ``texture_path``) at once, so bad input fails
    at build time with the field's name and allowed range.
    """

    def __init__(self, cfg: RenderConfig | dict | None = None):
        self.cfg = render_config_from(cfg)
        self._photo = load_photo(self.cfg.texture_path) if self.cfg.texture_path else None
        self._cams: dict = {}
        self._albedo = LRU(self.cfg.texture_cache)
        self._lit = LRU(self.cfg.texture_cache)
        self._noise: dict = {}

    # ---------------------------------------------------------------- static layers

    def _camera(self, scene: Scene) -> CameraCache:
        cam = scene.camera
        key = (cam.size, cam.z_mm, cam.focal_px, scene.eye_radius, scene.visible_radius)
        cc = self._cams.get(key)
        if cc is None:
            if len(self._cams) >= 4:
                self._cams.pop(next(iter(self._cams)))
            cc = CameraCache(cam, scene.eye_radius, scene.visible_radius, self.cfg.vignetting)
            cc.key = key
            self._cams[key] = cc
        return cc

    def _albedo_for(self, scene: Scene, cc: CameraCache):
        key = (cc.key, None if self._photo is not None else int(scene.texture_seed))

        def make():
            P = cc.P
            if self._photo is None:
                tn = int(min(2048, max(256, round(cc.n * 1.25))))
                tex = fundus_texture(int(scene.texture_seed), tn)
                mx = ((P[:, 0] + EXTENT_MM) / (2 * EXTENT_MM) * tn - 0.5).astype(np.float32)
                my = ((EXTENT_MM - P[:, 1]) / (2 * EXTENT_MM) * tn - 0.5).astype(np.float32)
            else:
                tex = self._photo
                h, w = tex.shape[:2]
                rho = self.cfg.texture_fill * min(h, w) / 2.0
                mx = ((w - 1) / 2.0 + P[:, 0] / scene.visible_radius * rho).astype(np.float32)
                my = ((h - 1) / 2.0 - P[:, 1] / scene.visible_radius * rho).astype(np.float32)
            mx = np.nan_to_num(mx, nan=-10.0).reshape(cc.n, cc.n)
            my = np.nan_to_num(my, nan=-10.0).reshape(cc.n, cc.n)
            alb = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT).reshape(-1, 3)
            alb[~cc.fov] = 0.0
            return alb, mean_colour(tex)

        return self._albedo.get_or(key, make)

    def _irradiance(self, scene: Scene, X: np.ndarray, normals: np.ndarray | None) -> np.ndarray:
        """Direct light at points X (N, 3) before exposure normalisation; cone and distance fall-off.

        With ``normals`` the cosine of incidence is included.
        """
        L = scene.L
        d = L - X
        dist = np.sqrt(_dot(d, d))
        ldir = d / np.maximum(dist, 1e-9)[:, None]
        ax = np.asarray(scene.light.axis, float)
        cos_a = -(ldir @ ax)
        half = math.radians(scene.light.half_angle_deg)
        inner = half * (1.0 - self.cfg.cone_edge)
        cone = _smoothstep((cos_a - math.cos(half)) / max(math.cos(inner) - math.cos(half), 1e-9))
        if self.cfg.beam_focus > 0:  # a brighter core: Gaussian beam profile in the angle off the axis
            ang = np.arccos(np.clip(cos_a, -1.0, 1.0)) / half
            cone = cone * ((1.0 - self.cfg.beam_focus) + self.cfg.beam_focus * np.exp(-2.0 * ang * ang))
        e = cone / np.maximum(dist, 0.3) ** self.cfg.light_falloff_power
        if normals is not None:
            e = e * np.clip(_dot(normals, ldir), 0.0, None)
        return e

    def _lit_for(self, scene: Scene, cc: CameraCache):
        lkey = (tuple(scene.light.position), tuple(scene.light.axis), scene.light.half_angle_deg)
        key = (cc.key, None if self._photo is not None else int(scene.texture_seed), lkey)

        def make():
            alb, mean_c = self._albedo_for(scene, cc)
            P = cc.P
            f = cc.fov
            direct = np.zeros(len(P), np.float64)
            Pf = P[f]
            direct[f] = self._irradiance(scene, Pf, -Pf / scene.eye_radius)
            peak = float(np.percentile(direct[f], 99.5)) if f.any() else 1.0
            knorm = self.cfg.light_gain / max(peak, 1e-12)
            direct = (direct * knorm).astype(np.float32)
            cone_ok = np.zeros(len(P), bool)
            cone_ok[f] = ob.in_cone(scene, Pf)
            vig = cc.vignette[:, None]
            amb = self.cfg.ambient
            full = np.clip(_tone(alb * (amb + direct[:, None]) * vig) * 255.0, 0, 255)
            shadow = np.clip(_tone(alb * (amb + (1.0 - self.cfg.shadow_strength) * direct[:, None]) * vig) * 255.0,
                             0, 255)
            return {"full": full.astype(np.uint8), "shadow": shadow.astype(np.uint8),
                    "full_f": full.astype(np.float32), "shadow_f": shadow.astype(np.float32),
                    "cone_ok": cone_ok, "knorm": knorm, "mean_albedo": mean_c}

        return self._lit.get_or(key, make)

    def _noise_tiles(self, n: int):
        pad = 97
        key = (n, self.cfg.noise_sigma)
        if key not in self._noise:
            rng = np.random.default_rng(np.random.SeedSequence([n, 9001]))
            z = rng.normal(0.0, self.cfg.noise_sigma, (n + pad, n + pad, 3))
            # a little spatial correlation, like a demosaiced sensor
            z = cv2.GaussianBlur(z.astype(np.float32), (0, 0), 0.6) * 1.6
            self._noise[key] = (np.clip(np.round(z), 0, 255).astype(np.uint8),
                                np.clip(np.round(-z), 0, 255).astype(np.uint8), pad)
        return self._noise[key]

    # ---------------------------------------------------------------- footprints

    @staticmethod
    def _draw_tube(canvas, xy: np.ndarray, hw: np.ndarray):
        """Paint a polyline of varying half-width (px); return its bbox (c0, r0, c1, r1)."""
        ok = np.all(np.isfinite(xy), axis=1) & np.isfinite(hw)
        xy, hw = xy[ok], hw[ok]
        if len(xy) == 0:
            return None
        n = canvas.shape[0]
        lim = 8.0 * n
        xy = np.clip(xy, -lim, lim)
        hw = np.minimum(hw, 2.0 * n)
        for i in range(len(xy) - 1):
            th = int(math.ceil(2 * max(hw[i], hw[i + 1]))) + 1
            p0 = (int(round(xy[i, 0] * 16)), int(round(xy[i, 1] * 16)))
            p1 = (int(round(xy[i + 1, 0] * 16)), int(round(xy[i + 1, 1] * 16)))
            cv2.line(canvas, p0, p1, 1, th, lineType=cv2.LINE_8, shift=4)
        cv2.circle(canvas, (int(round(xy[-1, 0] * 16)), int(round(xy[-1, 1] * 16))),
                   int(math.ceil(hw[-1] * 16)), 1, -1, lineType=cv2.LINE_8, shift=4)
        m = float(hw.max()) + 2
        return (xy[:, 0].min() - m, xy[:, 1].min() - m, xy[:, 0].max() + m, xy[:, 1].max() + m)

    @staticmethod
    def _draw_poly(canvas, xy: np.ndarray, pad: float):
        if not np.all(np.isfinite(xy)):
            return None
        n = canvas.shape[0]
        xy = np.clip(xy, -8.0 * n, 8.0 * n)
        pts = np.round(xy * 16).astype(np.int32)
        cv2.fillPoly(canvas, [pts], 1, lineType=cv2.LINE_8, shift=4)
        cv2.polylines(canvas, [pts], True, 1, int(math.ceil(2 * pad)) + 1, lineType=cv2.LINE_8, shift=4)
        m = pad + 2
        return (xy[:, 0].min() - m, xy[:, 1].min() - m, xy[:, 0].max() + m, xy[:, 1].max() + m)

    def _capsule_footprint(self, cc: CameraCache, a: np.ndarray, b: np.ndarray, radius: float) -> np.ndarray:
        cam = cc.cam
        k = np.linspace(0.0, 1.0, 4)[:, None]  # a 3-D segment projects to a straight line
        X = a + k * (b - a)
        xy = g.project(cam, X)
        hw = cam.focal_px * radius / (cam.z_mm - X[:, 2]) + 2.0
        return cc.footprint(lambda cv: self._draw_tube(cv, xy, hw))

    def _shadow_footprint(self, cc: CameraCache, scene: Scene, a: np.ndarray, b: np.ndarray,
                          radius: float) -> np.ndarray:
        cam = cc.cam
        L = scene.L
        k = (1.0 - np.cos(np.linspace(0.0, math.pi / 2, 28)))[:, None]  # denser towards the tip (b)
        X = a + k * (b - a)
        S = g.shadow_point(L, X, scene.eye_radius)
        vis = S[:, 2] < 0.0
        if not vis.any():
            return np.zeros(0, np.int64)
        # keep one sample beyond each end of the visible part so the tube spans it
        i = np.flatnonzero(vis)
        lo, hi = max(0, i[0] - 1), min(len(S) - 1, i[-1] + 1)
        S, X = S[lo:hi + 1], X[lo:hi + 1]
        mag = np.linalg.norm(S - L, axis=1) / np.maximum(np.linalg.norm(X - L, axis=1), 1e-6)
        nrm = -S / scene.eye_radius
        cos_inc = np.abs(np.sum(_unit(L - S) * nrm, axis=1))
        r_eff = radius + 2.5 * self.cfg.shadow_softness_mm
        hw = cam.focal_px * r_eff * mag / np.maximum(cam.z_mm - S[:, 2], 1e-6) / np.maximum(cos_inc, 0.15) + 2.5
        xy = g.project(cam, S)
        return cc.footprint(lambda cv: self._draw_tube(cv, xy, hw))

    # ---------------------------------------------------------------- objects

    def _shade_capsule(self, scene, cc, lit, idx, a, b, radius, albedo, spec, shininess, emissive=None):
        """Camera-ray hits of a capsule at pixels ``idx``: (hit idx, depth, rgb 0..255)."""
        C = cc.cam.position
        dist, s, t = _closest(C, cc.comps(idx), a, b)
        hit = dist <= radius
        if not hit.any():
            return idx[:0], np.zeros(0), np.zeros((0, 3), np.float32)
        idx, dist, s, t = idx[hit], dist[hit], s[hit], t[hit]
        P = cc.P[idx]
        d = _unit(P - C)
        ax = b - a
        e = ax / np.linalg.norm(ax)
        Xa = a + t[:, None] * ax
        # cylinder body: normal from the perpendicular offset and the side facing the camera
        w = (C + s[:, None] * (P - C)) - Xa
        h = np.clip(dist / radius, 0.0, 1.0)
        # the camera is far away: one "towards the camera" direction across the shaft serves all pixels
        d0 = _unit(P.mean(axis=0) - C)
        m = _unit(-(d0 - (d0 @ e) * e))
        wu = w / np.maximum(dist, 1e-12)[:, None]
        n_cyl = h[:, None] * wu + np.sqrt(1.0 - h * h)[:, None] * m
        # end caps: the sphere about the clamped end point
        cap = (t <= 0.0) | (t >= 1.0)
        n = n_cyl
        X = Xa + radius * n_cyl
        if cap.any():
            oc = Xa[cap] - C
            tc = _dot(oc, d[cap]) - np.sqrt(np.clip(radius**2 - dist[cap] ** 2, 0.0, None))
            Xs = C + tc[:, None] * d[cap]
            n = n.copy()
            n[cap] = _unit(Xs - Xa[cap])
            X[cap] = Xs
        depth = np.sqrt(_dot(X - C, X - C))
        v = -d
        irr = self._irradiance(scene, X, None) * lit["knorm"]
        irr = 2.5 * irr / (2.5 + irr)  # instruments close to the light: compress (the camera's exposure)
        ldir = _unit(scene.L - X)
        ndl = np.clip(_dot(n, ldir), 0.0, None)
        hv = _unit(ldir + v)
        ndh = np.clip(_dot(n, hv), 0.0, None)
        ndv = np.clip(_dot(n, v), 0.0, 1.0)
        amb = self.cfg.ambient
        alb = np.asarray(albedo, np.float32)
        vig = cc.vignette[idx]
        diffuse = (amb * 1.6 + ndl * irr) * (0.45 + 0.55 * ndv) * vig
        # highlight from the probe, plus the microscope's coaxial light: a faint streak mid-shaft
        shine = (spec * irr * ndh**shininess * (ndl > 0) + 0.35 * spec * amb * ndv ** (shininess * 0.5)) * vig
        # the metal mirrors the lit fundus below it: an orange sheen on the downward-facing side
        down = np.clip(-(2.0 * ndv * n[:, 2] - v[:, 2]), 0.0, 1.0)
        sheen = 0.35 * (amb + 0.5 * self.cfg.light_gain) * down * (0.3 + 0.7 * (1 - ndv)) * vig
        basis = np.stack([alb, np.array([1.0, 0.98, 0.95], np.float32), lit["mean_albedo"].astype(np.float32)])
        col = np.stack([diffuse, shine, sheen], 1).astype(np.float32) @ basis
        if emissive is not None:
            col = col + emissive(X) * vig[:, None]
        col = _tone(col) * 255.0
        return idx, depth, np.clip(col, 0, 255).astype(np.float32)

    def _flap_fragments(self, scene, cc, lit, flap: ob.Flap):
        cam = cc.cam
        xy = g.project(cam, flap.vertices(4))
        idx = cc.footprint(lambda cv: self._draw_poly(cv, xy, 2.0))
        if len(idx) == 0:
            return idx, np.zeros(0), np.zeros((0, 3), np.float32), np.zeros(0, np.float32)
        C = cam.position
        P = cc.P[idx]
        hit, t = flap.hit(C, P)
        idx, P, t = idx[hit], P[hit], t[hit]
        X = C + t[:, None] * (P - C)
        depth = t * np.sqrt(_dot(P - C, P - C))
        n = np.where((flap.normal @ (C - X).T)[:, None] >= 0, flap.normal, -flap.normal)
        irr = self._irradiance(scene, X, None) * lit["knorm"]
        ldir = _unit(scene.L - X)
        # a thin membrane is lit from either side (light passes through it)
        ndl = np.abs(_dot(n, ldir))
        rim = flap.rim_weight(C, P)
        base = np.array([0.86, 0.80, 0.74], np.float32)
        col = base[None, :] * (self.cfg.ambient * 1.4 + irr * (0.35 + 0.65 * ndl))[:, None]
        col = col + (rim * 0.35 * (self.cfg.ambient + irr))[:, None] * np.array([1.0, 0.95, 0.9])
        col = _tone(col * cc.vignette[idx][:, None]) * 255.0
        alpha = np.clip(0.55 + 0.35 * rim, 0.0, 0.95).astype(np.float32)
        return idx, depth, np.clip(col, 0, 255).astype(np.float32), alpha

    # ---------------------------------------------------------------- the frame

    def render(self, scene: Scene, rng: np.random.Generator) -> Frame:
        cfg = self.cfg
        size = scene.camera.size
        if not isinstance(size, (int, np.integer)) or isinstance(size, bool) or size < 64:
            raise RenderError(f"scene.camera.size = {size!r} is out of range: an integer number of pixels ≥ 64")
        if cfg.image_size is not None and int(size) != cfg.image_size:
            raise RenderError(f"scene.camera.size = {size} does not match render.image_size = {cfg.image_size}")
        cc = self._camera(scene)
        lit = self._lit_for(scene, cc)
        n = cc.n
        N = n * n
        cam = cc.cam
        C = cam.position
        L = scene.L
        R = scene.eye_radius
        r_c = g.CANNULA_RADIUS_MM
        a, b = ob.cannula_segment(scene)
        mask = np.zeros(N, np.uint8)
        img = lit["full"].copy()
        full_f, shadow_f = lit["full_f"], lit["shadow_f"]

        # ---- shadows on the retina
        shadow_alpha = np.zeros(N, np.float32)
        touched = []
        idx_cs = self._shadow_footprint(cc, scene, a, b, r_c)
        if len(idx_cs):
            dist, s, _ = _closest(L, cc.comps(idx_cs), a, b)
            lab = (dist <= r_c) & lit["cone_ok"][idx_cs]
            # penumbra from an extended light: grows with the occluder-retina distance
            soft = cfg.shadow_softness_mm * np.clip(1.0 - s, 0.05, 1.0) * 2.0
            alpha = np.clip(0.5 - (dist - r_c) / np.maximum(2.0 * soft, 1e-6), 0.0, 1.0)
            keep = alpha > 0
            shadow_alpha[idx_cs[keep]] = alpha[keep]
            touched.append(idx_cs[keep])
            cs_lab = idx_cs[lab]
        else:
            cs_lab = idx_cs

        flap = ob.target_flap(scene)
        ts_lab = np.zeros(0, np.int64)
        if flap is not None:
            sxy = g.project(cam, g.shadow_point(L, flap.vertices(6), R))
            idx_ts = cc.footprint(lambda cv: self._draw_poly(cv, sxy, 2.5))
            if len(idx_ts):
                hit, _ = flap.hit(L, cc.P[idx_ts])
                hit &= lit["cone_ok"][idx_ts]
                ts_lab = idx_ts[hit]
                k = cfg.target_shadow_strength / max(cfg.shadow_strength, 1e-6)
                prev = shadow_alpha[ts_lab]
                shadow_alpha[ts_lab] = 1.0 - (1.0 - prev) * (1.0 - min(k, 1.0))
                touched.append(ts_lab)
        if touched:
            if len(touched) == 1:
                U = touched[0]
            else:  # the union of two index sets, each without repeats
                flag = np.zeros(N, bool)
                flag[touched[0]] = True
                U = np.concatenate([touched[0], touched[1][~flag[touched[1]]]])
            al = shadow_alpha[U][:, None]
            img[U] = (full_f[U] + (shadow_f[U] - full_f[U]) * al + 0.5).astype(np.uint8)

        # ---- a retinal target: a lesion / laser mark on the retina
        les_lab = np.zeros(0, np.int64)
        if scene.target.kind == "retinal":
            T = np.asarray(scene.target.xyz, float)
            rl = ob.lesion_radius_mm(scene)
            cxy = g.project(cam, T)
            rpx = cam.focal_px * rl / (cam.z_mm - T[2]) * 1.6 + 3.0
            idx_l = cc.footprint(lambda cv: (cv.__setitem__(
                (slice(max(0, int(cxy[1] - rpx)), max(0, int(cxy[1] + rpx) + 1)),
                 slice(max(0, int(cxy[0] - rpx)), max(0, int(cxy[0] + rpx) + 1))), 1),
                (cxy[0] - rpx, cxy[1] - rpx, cxy[0] + rpx, cxy[1] + rpx))[1])
            if len(idx_l):
                rho = np.linalg.norm(cc.P[idx_l] - T, axis=1) / rl
                inside = rho <= 1.0
                les_lab = idx_l[inside]
                sel = idx_l[rho < 1.0]
                rs = rho[rho < 1.0]
                core = 1.0 - _smoothstep((rs - 0.4) / 0.3)
                ring = np.exp(-((rs - 0.8) ** 2) / (2 * 0.11**2)) * (1.0 - _smoothstep((rs - 0.93) / 0.07))
                fac = 1.0 + core[:, None] * np.array([0.45, 1.35, 1.9]) - ring[:, None] * np.array([0.55, 0.6, 0.55])
                img[sel] = np.clip(img[sel] * fac + 0.5, 0, 255).astype(np.uint8)

        # labels on the retina surface: later wins (cannula shadow over target shadow / lesion)
        mask[les_lab] = ob.TARGET
        mask[ts_lab] = ob.TARGET_SHADOW
        mask[cs_lab] = ob.CANNULA_SHADOW

        # ---- objects in front of the retina, z-buffered
        frags = []  # (idx, depth, rgb, alpha, cls)
        idx_c = self._capsule_footprint(cc, a, b, r_c)
        if len(idx_c):
            i, dpt, rgb = self._shade_capsule(scene, cc, lit, idx_c, a, b, r_c, cfg.cannula_albedo,
                                              cfg.cannula_specular, cfg.cannula_shininess)
            frags.append((i, dpt, rgb, np.ones(len(i), np.float32), ob.CANNULA))
        if cfg.render_light_probe:
            pa, pb = ob.probe_segment(scene)
            idx_p = self._capsule_footprint(cc, pa, pb, ob.LIGHT_PROBE_RADIUS_MM)
            if len(idx_p):
                def glow(X):
                    dd = np.linalg.norm(X - pb, axis=1)
                    return (np.exp(-dd / 0.5) * 1.2)[:, None] * np.array([1.0, 0.97, 0.88])

                i, dpt, rgb = self._shade_capsule(scene, cc, lit, idx_p, pa, pb, ob.LIGHT_PROBE_RADIUS_MM,
                                                  (0.45, 0.46, 0.5), 0.6, 20.0, emissive=glow)
                frags.append((i, dpt, rgb, np.ones(len(i), np.float32), ob.BACKGROUND))
        if flap is not None:
            i, dpt, rgb, al = self._flap_fragments(scene, cc, lit, flap)
            frags.append((i, dpt, rgb, al, ob.TARGET))
        frags = [f for f in frags if len(f[0])]
        if frags:
            idx_all = np.concatenate([f[0] for f in frags])
            dep_all = np.concatenate([f[1] for f in frags])
            rgb_all = np.concatenate([f[2] for f in frags])
            al_all = np.concatenate([f[3] for f in frags])
            cls_all = np.concatenate([np.full(len(f[0]), f[4], np.uint8) for f in frags])
            order = np.lexsort((-dep_all, idx_all))  # by pixel, far → near
            idx_s = idx_all[order]
            first = np.r_[True, idx_s[1:] != idx_s[:-1]]
            start = np.maximum.accumulate(np.where(first, np.arange(len(idx_s)), 0))
            rank = np.arange(len(idx_s)) - start
            for r in range(int(rank.max()) + 1):
                o = order[rank == r]
                i = idx_all[o]
                aa = al_all[o][:, None]
                img[i] = (img[i] * (1.0 - aa) + rgb_all[o] * aa + 0.5).astype(np.uint8)
                mask[i] = cls_all[o]

        kps = ob.keypoints(scene)
        img = img.reshape(n, n, 3)

        # ---- the light probe's glowing tip
        lt = kps["light_tip"]
        if cfg.render_light_probe and lt.visible and cfg.glow_px > 0:
            rg = cfg.glow_px * g.px_scale(n)
            x0, y0 = lt.xy
            c0, c1 = max(0, int(x0 - 3 * rg)), min(n, int(x0 + 3 * rg) + 2)
            r0, r1 = max(0, int(y0 - 3 * rg)), min(n, int(y0 + 3 * rg) + 2)
            if c1 > c0 and r1 > r0:
                yy, xx = np.mgrid[r0:r1, c0:c1]
                d2 = ((xx - x0) ** 2 + (yy - y0) ** 2) / (rg * rg)
                gl = (np.exp(-d2 * 2.0) * 1.0 + np.exp(-d2 * 0.35) * 0.35)[..., None] * np.array([255, 250, 230])
                sub = img[r0:r1, c0:c1].astype(np.float32) + gl
                img[r0:r1, c0:c1] = np.clip(sub, 0, 255).astype(np.uint8)

        # ---- optics and sensor (seeded)
        sig = float(rng.uniform(*cfg.blur_px)) * g.px_scale(n)
        if sig > 0.15:
            img = cv2.GaussianBlur(img, (0, 0), sig)
        gain = float(1.0 + cfg.brightness_jitter * rng.standard_normal())
        cg = gain * (1.0 + cfg.color_jitter * rng.standard_normal(3))
        lut = np.clip(np.arange(256, dtype=np.float32)[:, None] * cg[None, :].astype(np.float32) + 0.5, 0, 255)
        if cfg.gamma != 1.0:  # a camera's other response curve (appearance shift)
            lut = np.clip(255.0 * (lut / 255.0) ** (1.0 / cfg.gamma) + 0.5, 0, 255)
        img = cv2.LUT(img, lut.astype(np.uint8).reshape(1, 256, 3))
        pos, neg, pad = self._noise_tiles(n)
        oy, ox = (int(v) for v in rng.integers(0, pad, 2))
        if cfg.noise_sigma > 0:
            img = cv2.add(img, pos[oy:oy + n, ox:ox + n])
            img = cv2.subtract(img, neg[oy:oy + n, ox:ox + n])
        img = cv2.bitwise_and(img, cc.fov3)

        return Frame(image=img, mask=mask.reshape(n, n), keypoints=kps, scene=scene,
                     info={"blur_sigma_px": sig, "gain_rgb": [float(v) for v in cg]})


def render(scene: Scene, rng: np.random.Generator, cfg: RenderConfig | None = None) -> Frame:
    """One-off convenience: build a renderer and render one frame (use a :class:`Renderer` for many)."""
    return Renderer(cfg).render(scene, rng)
