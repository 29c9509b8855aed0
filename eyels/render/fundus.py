"""Procedural fundus textures: orange-red background, choroidal mottling, macula with fovea, optic
disc with cup, and a branching vessel tree (arteries and veins) — all from one integer seed.

A texture is an RGB albedo image (float32, 0..1) over the square x, y ∈ [-extent, extent] mm of the
retina seen from above; texture row 0 is +y (it looks like the camera image). The renderer samples
it at each pixel's retina point.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

EXTENT_MM = 7.0  #: half-side of the textured square (the visible disk has radius 6 mm)


def _noise(rng: np.random.Generator, n: int, cells: int, channels: int = 1) -> np.ndarray:
    """Smooth value noise in [-1, 1]-ish: a cells×cells random grid upsampled (bicubic) to n×n."""
    g = rng.standard_normal((cells, cells, channels)).astype(np.float32)
    out = cv2.resize(g, (n, n), interpolation=cv2.INTER_CUBIC)
    return out.reshape(n, n, channels)


def _smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def fundus_texture(seed: int, size: int, extent_mm: float = EXTENT_MM) -> np.ndarray:
    """An RGB albedo image (size, size, 3) float32 for the fundus of eye ``seed``."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 4242]))
    n = int(size)
    px_per_mm = n / (2.0 * extent_mm)
    ax = (np.arange(n, dtype=np.float32) + 0.5) / px_per_mm - extent_mm
    X = ax[None, :]
    Y = -ax[:, None]

    # ---- background colour: orange-red, brighter near the disc, varied per eye
    hue = rng.normal(0.0, 1.0)
    base = np.array([0.80 + 0.04 * hue, 0.33 + 0.04 * rng.normal(), 0.15 + 0.025 * rng.normal()], np.float32)
    lo = _noise(rng, n, 6, 3) * 0.05 + _noise(rng, n, 17, 1) * 0.04
    mid = _noise(rng, n, 70, 1)  # choroidal mottling
    tigroid = np.abs(_noise(rng, n, 140, 1)) * 0.06 * rng.uniform(0.3, 1.0)
    alb = base[None, None, :] * (1.0 + lo) * (1.0 + 0.05 * mid - tigroid * np.array([0.3, 1.0, 1.2], np.float32))

    # ---- macula and fovea
    mx, my = rng.normal(0.0, 0.6, 2)
    side = 1.0 if rng.random() < 0.5 else -1.0  # left / right eye: disc nasal of the macula
    ang = math.radians(rng.normal(0.0, 8.0)) + (0.0 if side > 0 else math.pi)
    dd = rng.uniform(3.9, 4.6)
    dx, dy = mx + dd * math.cos(ang), my + dd * math.sin(ang)
    # keep the disc (mostly) inside the view
    rdisc = math.hypot(dx, dy)
    if rdisc > 4.8:
        s = 4.8 / rdisc
        dx, dy = dx * s, dy * s
    r2m = (X - mx) ** 2 + (Y - my) ** 2
    mac = np.exp(-r2m / (2 * 1.1**2))[..., None]
    fov = np.exp(-r2m / (2 * 0.28**2))[..., None]
    alb *= 1.0 - mac * np.array([0.22, 0.35, 0.30], np.float32) - fov * np.array([0.15, 0.22, 0.2], np.float32)
    reflex = np.exp(-r2m / (2 * 0.05**2))[..., None] * 0.25
    alb += reflex * np.array([0.6, 0.5, 0.4], np.float32)

    # ---- vessels, grown from the disc
    veins = np.zeros((n, n), np.uint8)
    arts = np.zeros((n, n), np.uint8)
    refl = np.zeros((n, n), np.uint8)

    def to_px(p):
        return (p[0] + extent_mm) * px_per_mm - 0.5, (extent_mm - p[1]) * px_per_mm - 0.5

    segs: list[tuple[np.ndarray, float, float, float, float]] = []  # canvas id, p, heading, width, curvature
    toward_mac = math.atan2(my - dy, mx - dx)
    for k, (off, curv) in enumerate([(+0.75, -1), (-0.75, +1), (+2.2, 0), (-2.2, 0)]):
        for canvas, wmul in ((0, 1.0), (1, 0.72)):
            heading = toward_mac + off + rng.normal(0.0, 0.12) + (0.12 if canvas else -0.12) * np.sign(off)
            w0 = (0.125 if k < 2 else 0.095) * wmul * rng.uniform(0.9, 1.1)
            c = curv * rng.uniform(0.18, 0.3)
            segs.append((canvas, np.array([dx, dy]) + rng.normal(0, 0.08, 2), heading, w0, c))
    # small vessels from the disc rim in every direction
    for _ in range(int(rng.integers(4, 8))):
        a0 = rng.uniform(0, 2 * math.pi)
        segs.append((int(rng.integers(0, 2)), np.array([dx, dy]) + 0.5 * np.array([math.cos(a0), math.sin(a0)]),
                     a0, rng.uniform(0.03, 0.05), rng.normal(0, 0.2)))
    # macular twigs pointing to the fovea
    for _ in range(int(rng.integers(6, 12))):
        a0 = rng.uniform(0, 2 * math.pi)
        r0 = rng.uniform(1.8, 2.6)
        segs.append((int(rng.integers(0, 2)), np.array([mx + r0 * math.cos(a0), my + r0 * math.sin(a0)]),
                     a0 + math.pi + rng.normal(0, 0.3), rng.uniform(0.025, 0.04), rng.normal(0, 0.5)))

    step = 0.07
    max_segments = 6000
    count = 0
    while segs and count < max_segments:
        canvas, p, heading, w, curv = segs.pop()
        tgt = veins if canvas == 0 else arts
        length = 0.0
        pts = [to_px(p)]
        widths = [w]
        while w > 0.016 and abs(p[0]) < extent_mm and abs(p[1]) < extent_mm and count < max_segments:
            # steer around the fovea: never run into it
            rel = p - (mx, my)
            rm = math.hypot(*rel)
            if rm < 1.0:
                away = math.atan2(rel[1], rel[0])
                diff = (away - heading + math.pi) % (2 * math.pi) - math.pi
                heading += 0.25 * diff
            heading += curv * step + rng.normal(0.0, 0.09)
            curv *= 0.985
            p = p + step * np.array([math.cos(heading), math.sin(heading)])
            length += step
            w *= 0.9965
            pts.append(to_px(p))
            widths.append(w)
            count += 1
            if rng.random() < step / (0.75 + 3.0 * w):
                cw = w * rng.uniform(0.45, 0.75)
                side_b = 1.0 if rng.random() < 0.5 else -1.0
                segs.append((canvas, p.copy(), heading + side_b * math.radians(rng.uniform(25, 65)), cw,
                             rng.normal(0.0, 0.25)))
                w *= 0.92
        # draw this vessel as runs of nearly equal width
        arr = np.asarray(pts)
        wa = np.asarray(widths)
        i = 0
        while i < len(arr) - 1:
            j = min(len(arr), i + 6)
            th = max(1, int(round(wa[i] * px_per_mm)))
            poly = np.round(arr[i:j] * 16).astype(np.int32)
            cv2.polylines(tgt, [poly], False, 255, th, lineType=cv2.LINE_AA, shift=4)
            if wa[i] * px_per_mm >= 3.0:
                cv2.polylines(refl, [poly], False, 255, max(1, th // 4), lineType=cv2.LINE_AA, shift=4)
            i = j - 1

    blur = max(0.6, 0.012 * px_per_mm)
    vm = cv2.GaussianBlur(veins, (0, 0), blur).astype(np.float32)[..., None] / 255.0
    am = cv2.GaussianBlur(arts, (0, 0), blur).astype(np.float32)[..., None] / 255.0
    rm_ = cv2.GaussianBlur(refl, (0, 0), blur).astype(np.float32)[..., None] / 255.0
    vein_c = np.array([0.42, 0.075, 0.065], np.float32) * rng.uniform(0.9, 1.1)
    art_c = np.array([0.66, 0.15, 0.09], np.float32) * rng.uniform(0.9, 1.1)
    # the fovea region is vessel-free; vessels fade slightly in the macula
    fade = 1.0 - 0.6 * np.exp(-r2m / (2 * 0.6**2))[..., None]
    alb = alb * (1 - vm * 0.92 * fade) + vein_c * vm * 0.92 * fade
    alb = alb * (1 - am * 0.85 * fade) + art_c * am * 0.85 * fade
    alb = alb + rm_ * 0.18 * np.array([1.0, 0.7, 0.55], np.float32)

    # ---- optic disc with cup and a pigment ring (drawn over the vessel roots)
    ex = rng.uniform(0.8, 0.95)
    rd = rng.uniform(0.78, 0.92)
    rr = np.sqrt(((X - dx) / ex) ** 2 + (Y - dy) ** 2)[..., None]
    disc = 1.0 - _smoothstep(rd * 0.9, rd * 1.05, rr)
    ring = np.exp(-((rr - rd * 1.08) ** 2) / (2 * (0.06 * rd) ** 2)) * 0.25
    cup = 1.0 - _smoothstep(rd * 0.3, rd * 0.55, rr)
    disc_c = np.array([0.98, 0.72, 0.48], np.float32) * (1 + _noise(rng, n, 30, 1) * 0.04)
    cup_c = np.array([1.0, 0.92, 0.76], np.float32)
    # vessels stay visible over the disc (they emerge from its centre)
    vessels_on_disc = np.clip(vm + am, 0, 1) * 0.8
    alb = alb * (1 - disc * (1 - vessels_on_disc)) + disc_c * disc * (1 - vessels_on_disc)
    alb = alb * (1 - cup * 0.85) + cup_c * cup * 0.85
    alb *= 1.0 - ring * np.array([0.3, 0.5, 0.5], np.float32)

    # ---- fine grain
    alb *= 1.0 + _noise(rng, n, max(8, n // 3), 1) * 0.025
    return np.clip(alb, 0.0, 1.0).astype(np.float32)


def mean_colour(tex: np.ndarray) -> np.ndarray:
    """Average albedo (RGB) of a texture, used for the cannula's reflection of the fundus."""
    return tex.reshape(-1, 3).mean(axis=0)
