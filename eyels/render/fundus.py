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


def _noise(rng: np.random.Generator, n: int, cells: int) -> np.ndarray:
    """Smooth value noise (≈ unit std): a cells×cells random grid upsampled (bicubic) to n×n."""
    g = rng.standard_normal((cells, cells)).astype(np.float32)
    return cv2.resize(g, (n, n), interpolation=cv2.INTER_CUBIC)


def _smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _grow_vessels(rng: np.random.Generator, seeds: list, mac: tuple[float, float], extent: float,
                  arc_radius: float = 3.1, max_steps: int = 5000):
    """Random-walk vessel growth. A seed is (kind, x, y, heading, width, curvature, orbit) with
    ``orbit`` = ±1 for an arcade that bends around the macula (counter-/clockwise), 0 for a free
    vessel. Returns a list of (kind, points (k, 2) mm, widths (k,) mm)."""
    out = []
    step = 0.07
    mx, my = mac
    stack = list(seeds)
    steps = 0
    while stack and steps < max_steps:
        kind, x, y, heading, w, curv, orbit = stack.pop()
        xs, ys, ws = [x], [y], [w]
        jit = rng.normal(0.0, 0.035, 500)
        br = rng.random(500)
        j = 0
        while w > 0.018 and abs(x) < extent and abs(y) < extent and j < 500 and steps < max_steps:
            rx, ry = x - mx, y - my
            rm = math.hypot(rx, ry)
            if rm < 0.55:  # the foveal avascular zone
                break
            if orbit:
                tang = math.atan2(ry, rx) + orbit * math.pi / 2
                want = tang + orbit * 0.6 * math.tanh((rm - arc_radius) / 1.5)
                heading += 0.08 * (((want - heading + math.pi) % (2 * math.pi)) - math.pi)
            heading += curv * step + jit[j]
            x += step * math.cos(heading)
            y += step * math.sin(heading)
            w *= 0.996
            xs.append(x)
            ys.append(y)
            ws.append(w)
            if br[j] < step / (1.1 + 5.0 * w):
                side = 1.0 if rng.random() < 0.5 else -1.0
                cw = w * rng.uniform(0.5, 0.8)
                stack.append((kind, x, y, heading + side * math.radians(rng.uniform(30, 70)), cw,
                              float(rng.normal(0.0, 0.15)), 0))
                w *= 0.9
            j += 1
            steps += 1
        if len(xs) > 1:
            out.append((kind, np.stack([xs, ys], 1), np.asarray(ws)))
    return out


def fundus_texture(seed: int, size: int, extent_mm: float = EXTENT_MM) -> np.ndarray:
    """An RGB albedo image (size, size, 3) float32 for the fundus of eye ``seed``."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 4242]))
    n = int(size)
    m = max(64, n // 2)  # smooth fields at half resolution
    ppm = n / (2.0 * extent_mm)
    ax = (np.arange(m, dtype=np.float32) + 0.5) * (2.0 * extent_mm / m) - extent_mm
    X = ax[None, :]
    Y = -ax[:, None]

    # ---- anatomy: macula near the centre, the disc ~4.3 mm nasal of it (left or right eye)
    mx, my = (float(v) for v in rng.normal(0.0, 0.7, 2))
    side = 0.0 if rng.random() < 0.5 else math.pi
    ang = math.radians(rng.normal(0.0, 7.0)) + side
    dd = rng.uniform(3.9, 4.6)
    dx, dy = mx + dd * math.cos(ang), my + dd * math.sin(ang)
    rd_ = math.hypot(dx, dy)
    if rd_ > 5.0:
        dx, dy = dx * 5.0 / rd_, dy * 5.0 / rd_

    # ---- background: orange-red, varied per eye; choroidal mottling; macular pigment
    base = np.array([0.80 + 0.05 * rng.normal(), 0.34 + 0.04 * rng.normal(), 0.15 + 0.03 * rng.normal()], np.float32)
    lo = _noise(rng, m, 5) * 0.05 + _noise(rng, m, 15) * 0.035
    mott = _noise(rng, m, 60) * 0.045
    tig = np.abs(_noise(rng, m, 110)) * (0.07 * rng.uniform(0.2, 1.0))
    r2m = (X - mx) ** 2 + (Y - my) ** 2
    mac = np.exp(-r2m / (2 * 1.2**2))
    fov = np.exp(-r2m / (2 * 0.3**2))
    r2d = (X - dx) ** 2 + (Y - dy) ** 2
    peri = np.exp(-r2d / (2 * 1.6**2)) * 0.08  # brighter around the disc
    chan = []
    for c, (kt, km, kf) in enumerate(((0.25, 0.20, 0.14), (1.0, 0.36, 0.25), (1.1, 0.30, 0.22))):
        v = base[c] * (1.0 + lo + mott - kt * tig + peri) * (1.0 - km * mac - kf * fov)
        chan.append(v)
    small = np.stack(chan, -1)
    # optic disc (ellipse) with cup and a faint pigment ring
    ex = rng.uniform(0.82, 0.95)
    rd = rng.uniform(0.78, 0.92)
    rr = np.sqrt(((X - dx) / ex) ** 2 + (Y - dy) ** 2)
    disc = (1.0 - _smoothstep(rd * 0.88, rd * 1.04, rr))[..., None]
    cup = (1.0 - _smoothstep(rd * 0.25, rd * 0.6, rr))[..., None]
    ring = np.exp(-((rr - rd * 1.06) ** 2) / (2 * (0.06 * rd) ** 2))[..., None] * 0.22
    disc_c = np.array([0.97, 0.70, 0.46], np.float32) * rng.uniform(0.93, 1.05)
    cup_c = np.array([1.0, 0.90, 0.74], np.float32)
    small = small * (1 - disc) + disc_c * disc * (1.0 + 0.04 * mott[..., None])
    small = small * (1 - 0.8 * cup) + cup_c * 0.8 * cup
    small *= 1.0 - ring * np.array([0.3, 0.55, 0.55], np.float32)
    alb = cv2.resize(small, (n, n), interpolation=cv2.INTER_LINEAR)

    # ---- vessels grown from the disc: two temporal arcades (vein + artery each) bending around the
    # macula, nasal vessels running away from it, small twigs towards the fovea
    rel = math.atan2(dy - my, dx - mx)
    seeds = []
    for orbit in (+1, -1):
        for kind, wmul in (("vein", 1.0), ("artery", 0.75)):
            h0 = rel + orbit * math.pi / 2 + rng.normal(0.0, 0.12) - orbit * 0.35
            w0 = 0.135 * wmul * rng.uniform(0.9, 1.1)
            seeds.append((kind, dx + rng.normal(0, 0.06), dy + rng.normal(0, 0.06), h0, w0, 0.0, orbit))
    for k in range(int(rng.integers(3, 5))):
        h0 = rel + rng.uniform(-1.1, 1.1)
        seeds.append(("vein" if k % 2 == 0 else "artery", dx + rng.normal(0, 0.06), dy + rng.normal(0, 0.06), h0,
                      rng.uniform(0.06, 0.095), float(rng.normal(0, 0.12)), 0))
    for _ in range(int(rng.integers(3, 7))):  # small vessels leaving the disc rim
        a0 = rng.uniform(0, 2 * math.pi)
        seeds.append(("artery" if rng.random() < 0.5 else "vein", dx + 0.5 * math.cos(a0), dy + 0.5 * math.sin(a0),
                      a0, rng.uniform(0.03, 0.05), float(rng.normal(0, 0.15)), 0))
    for _ in range(int(rng.integers(6, 12))):  # macular twigs pointing towards the fovea
        a0 = rng.uniform(0, 2 * math.pi)
        r0 = rng.uniform(2.0, 2.9)
        seeds.append(("artery" if rng.random() < 0.5 else "vein", mx + r0 * math.cos(a0), my + r0 * math.sin(a0),
                      a0 + math.pi + rng.normal(0, 0.25), rng.uniform(0.02, 0.032), float(rng.normal(0, 0.15)), 0))
    vessels = _grow_vessels(rng, seeds, (mx, my), extent_mm)
    canv = {"vein": np.zeros((n, n), np.uint8), "artery": np.zeros((n, n), np.uint8)}
    refl = np.zeros((n, n), np.uint8)
    for kind, pts, ws in vessels:
        px = np.stack([(pts[:, 0] + extent_mm) * ppm - 0.5, (extent_mm - pts[:, 1]) * ppm - 0.5], 1)
        q = np.round(px * 16).astype(np.int32)
        i = 0
        while i < len(q) - 1:
            j = min(len(q), i + 8)
            wpx = ws[i] * ppm
            th = max(1, int(round(wpx)))
            inten = 255.0 * min(1.0, 0.3 + 0.7 * ws[i] / 0.08) * min(1.0, wpx)  # thin vessels: faint
            cv2.polylines(canv[kind], [q[i:j]], False, int(inten), th, lineType=cv2.LINE_AA, shift=4)
            if wpx >= 3.5:
                cv2.polylines(refl, [q[i:j]], False, 255, max(1, th // 4), lineType=cv2.LINE_AA, shift=4)
            i = j - 1
    sig = max(0.5, 0.01 * ppm)
    vm = cv2.GaussianBlur(canv["vein"], (0, 0), sig).astype(np.float32) * (0.9 / 255.0)
    am = cv2.GaussianBlur(canv["artery"], (0, 0), sig).astype(np.float32) * (0.82 / 255.0)
    rm = cv2.GaussianBlur(refl, (0, 0), sig).astype(np.float32) * (0.16 / 255.0)
    vein_c = np.array([0.42, 0.07, 0.06], np.float32) * rng.uniform(0.9, 1.1)
    art_c = np.array([0.66, 0.15, 0.09], np.float32) * rng.uniform(0.9, 1.1)
    refl_c = np.array([1.0, 0.7, 0.55], np.float32)
    grain = cv2.resize(rng.standard_normal((n // 2, n // 2)).astype(np.float32), (n, n)) * 0.02 + 1.0
    for c in range(3):
        ch = alb[..., c]
        ch = ch * (1 - vm) + vein_c[c] * vm
        ch = ch * (1 - am) + art_c[c] * am
        alb[..., c] = (ch + rm * refl_c[c]) * grain
    return np.clip(alb, 0.0, 1.0)


def mean_colour(tex: np.ndarray) -> np.ndarray:
    """Average albedo (RGB) of a texture, used for the cannula's reflection of the fundus."""
    return tex.reshape(-1, 3).mean(axis=0)
