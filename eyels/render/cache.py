"""The renderer's caches: per camera the retina point behind every pixel and the field of view; bounded LRUs."""

from __future__ import annotations

import math
from collections import OrderedDict
from pathlib import Path

import cv2
import numpy as np

from eyels import geometry as g
from eyels.render.config import RenderError


class CameraCache:
    """Per-camera static data: retina point behind every pixel, FOV mask, vignetting."""

    def __init__(self, cam: g.Camera, eye_radius: float, visible_radius: float, vignetting: float):
        n = cam.size
        self.cam = cam
        self.n = n
        cols, rows = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
        P = g.pixel_to_retina(cam, np.stack([cols, rows], -1), eye_radius).reshape(-1, 3)
        fov = np.isfinite(P[:, 0]) & (P[:, 2] < 0.0) & g.in_visible_range(P, visible_radius)
        P[~fov] = np.nan
        self.P = P
        self.Px, self.Py, self.Pz = (np.ascontiguousarray(P[:, i]) for i in range(3))
        self.fov = fov
        self.fov_u8 = fov.reshape(n, n).astype(np.uint8) * 255
        self.fov3 = np.repeat(self.fov_u8[..., None], 3, axis=2)
        rpx = g.fov_radius_px(cam, visible_radius, eye_radius)
        rho = np.hypot(cols - cam.center, rows - cam.center) / rpx
        self.vignette = np.clip(1.0 - vignetting * rho**2.2, 0.0, 1.0).astype(np.float32).reshape(-1)
        self.canvas = np.zeros((n, n), np.uint8)  # scratch for footprints (kept zero between uses)
        self.rpx = rpx

    def comps(self, idx: np.ndarray):
        """Retina points of pixels ``idx`` as (x, y, z) component arrays."""
        return self.Px[idx], self.Py[idx], self.Pz[idx]

    def footprint(self, draw) -> np.ndarray:
        """Flat pixel indices (inside the FOV) of what ``draw(canvas) -> bbox`` paints; clears it again."""
        bbox = draw(self.canvas)
        if bbox is None:
            return np.zeros(0, np.int64)
        c0, r0, c1, r1 = bbox
        c0, r0 = max(0, int(c0)), max(0, int(r0))
        c1, r1 = min(self.n, int(math.ceil(c1)) + 1), min(self.n, int(math.ceil(r1)) + 1)
        if c1 <= c0 or r1 <= r0:
            self.canvas[:] = 0
            return np.zeros(0, np.int64)
        sub = self.canvas[r0:r1, c0:c1]
        nz = cv2.findNonZero(sub)
        sub[:] = 0
        if nz is None:
            return np.zeros(0, np.int64)
        nz = nz.reshape(-1, 2)
        idx = (nz[:, 1].astype(np.int64) + r0) * self.n + (nz[:, 0] + c0)
        return idx[self.fov[idx]]


class LRU(OrderedDict):
    """A dict that keeps its ``cap`` most recently used entries."""

    def __init__(self, cap: int):
        super().__init__()
        self.cap = cap

    def get_or(self, key, make):
        if key in self:
            self.move_to_end(key)
            return self[key]
        v = make()
        self[key] = v
        while len(self) > self.cap:
            self.popitem(last=False)
        return v


#: a fundus photograph is read at most this large (px, its longer side): a 16 000² one would cost 6.8 GB as float32
MAX_PHOTO_PX = 4096
_REDUCED = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
            8: cv2.IMREAD_REDUCED_COLOR_8}


def _photo_size(p: Path) -> tuple[int, int] | None:
    """(width, height) from the file's header, without decoding it (None: unknown)."""
    try:
        from PIL import Image  # (Pillow comes with torchvision)

        with Image.open(p) as im:
            return im.size
    except Exception:
        return None


def load_photo(path: str) -> np.ndarray:
    """An RGB photograph as float32 in [0, 1] (``render.texture_path``), its longer side at most
    :data:`MAX_PHOTO_PX` (a larger one is decoded reduced and downscaled: the visible disk is drawn at the frame's
    size, a few hundred to a few thousand px)."""
    p = Path(str(path)).expanduser()
    if not p.is_file():
        raise RenderError(f"render.texture_path = {str(path)!r} is out of range: an existing image file")
    size = _photo_size(p)
    f = 1
    while size is not None and f < 8 and max(size) / f > MAX_PHOTO_PX:
        f *= 2
    img = cv2.imread(str(p), _REDUCED[f])
    if img is not None and max(img.shape[:2]) > MAX_PHOTO_PX:
        k = MAX_PHOTO_PX / max(img.shape[:2])
        img = cv2.resize(img, (max(1, round(img.shape[1] * k)), max(1, round(img.shape[0] * k))),
                         interpolation=cv2.INTER_AREA)
    if img is None or img.size == 0 or min(img.shape[:2]) < 16:
        raise RenderError(f"render.texture_path = {str(path)!r} is out of range: a readable image file "
                          "(PNG/JPEG/TIFF/BMP, at least 16×16 px)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
