"""Training / evaluation data for the segmenter: rendered frames (cached), augmentation, batches.

Frames come from the renderer (``source="render"``: seeded scenes from ``eyels.scene.sample_scene``
rendered by ``eyels.render.Renderer``) or, for fast unit tests, from ``source="synthetic"``: flat
coloured capsules and discs drawn with cv2 (no renderer needed). A frame set is cached as one
``.npz`` under ``cache_dir`` keyed by everything that determines it, so a second run (or a resumed
one) does not render again. Keypoints are stored as (N, 6, 3) = (col, row, visible) in
``KEYPOINT_ORDER``.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from eyels.io import write_with
from eyels.resume import content_digest
from eyels.train.loop_frames import runs_key
from eyels import geometry as g
from eyels.render import Renderer, render_config_from
from eyels.scene import episode_rng, sample_scene, scene_config_from
from eyels.train.loop_frames import loop_scenes

KEYPOINT_ORDER = ("cannula_tip", "cannula_shadow_tip", "target", "target_shadow", "light_tip", "trocar")
CACHE_VERSION = 1


@dataclass
class FrameSet:
    """``images`` (N, H, W, 3) uint8 RGB, ``masks`` (N, H, W) uint8, ``keypoints`` (N, 6, 3) float32,
    ``fov`` (N, 3) (col, row, radius px) of the field-of-view circle."""

    images: np.ndarray
    masks: np.ndarray
    keypoints: np.ndarray
    fov: np.ndarray

    def __len__(self) -> int:
        return len(self.images)


def _key(d: dict) -> str:
    return hashlib.sha1(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


def frame_set(source: str, seed: int, num_frames: int, scene_cfg: dict | None = None,
              render_cfg: dict | None = None, cache_dir: str | Path | None = None, size: int = 512,
              progress: bool = True, frames_per_texture: int = 20, ray_fraction: float = 0.0,
              loop_fraction: float = 0.0, loop_runs=None, rim_fraction: float = 0.0) -> FrameSet:
    """``num_frames`` frames from ``source`` ('render' | 'synthetic') with ``seed``; cached if ``cache_dir``.

    Rendered frames share a fundus texture in runs of ``frames_per_texture`` (a new texture costs
    ~0.3 s, a frame with a cached one ~12 ms); every run of a different seed has its own textures.
    The last ``loop_fraction`` of the rendered frames are scenes recorded from oracle closed-loop
    approaches (``eyels.train.loop_frames``; ``loop_runs`` None: its default runs), each with its
    own texture. ``rim_fraction`` of the other (random-pose) frames put the cannula's shadow tip on the
    field-of-view rim (:func:`sample_rim_pose`).
    """
    for name, v in (("ray_fraction", ray_fraction), ("loop_fraction", loop_fraction), ("rim_fraction", rim_fraction)):
        if not 0.0 <= float(v) <= 1.0:
            raise ValueError(f"data.{name} = {v!r}; allowed: [0, 1]")
    if not (isinstance(frames_per_texture, int) and frames_per_texture >= 1):
        raise ValueError(f"data.frames_per_texture = {frames_per_texture!r}; allowed: an integer ≥ 1")
    if source not in ("render", "synthetic"):
        raise ValueError(f"data.source = {source!r}; allowed: 'render', 'synthetic'")
    if not (isinstance(num_frames, int) and num_frames >= 1):
        raise ValueError(f"data.num_frames = {num_frames!r}; allowed: an integer ≥ 1")
    spec = {"v": CACHE_VERSION, "source": source, "seed": int(seed), "n": int(num_frames),
            "scene": dict(scene_cfg or {}), "render": dict(render_cfg or {}), "size": int(size),
            "fpt": int(frames_per_texture), "ray": float(ray_fraction)}
    if loop_fraction > 0.0:  # (0: the key of the frame sets made before this option)
        spec["loop"] = float(loop_fraction)
        if loop_runs is not None:  # (None: the key of the frame sets made before this option)

            spec["loop_runs"] = runs_key(loop_runs)
    if rim_fraction > 0.0:  # (0: the key of the frame sets made before this option)
        spec["rim"] = float(rim_fraction)
    tex = (render_cfg or {}).get("texture_path")
    if tex:  # the photograph's bytes, not its name
        spec["texture"] = content_digest(tex)
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / f"{source}-s{seed}-n{num_frames}-{_key(spec)}.npz"
        if path.is_file():
            try:
                with np.load(path) as z:
                    return FrameSet(z["images"], z["masks"], z["keypoints"], z["fov"])
            except Exception:  # a broken cache file is regenerated
                pass
    fs = _render_frames(spec, progress) if source == "render" else synthetic_frames(seed, num_frames, size)
    if path is not None:
        write_with(path, lambda tmp: np.savez(tmp, images=fs.images, masks=fs.masks, keypoints=fs.keypoints,
                                              fov=fs.fov))
    return fs


def _render_frames(spec: dict, progress: bool) -> FrameSet:

    scene_dict = spec["scene"] or {"image_size": spec["size"]}
    scfg = scene_config_from(scene_dict)
    renderer = Renderer(render_config_from(spec["render"] or None))
    n = spec["n"]
    imgs = masks = None
    kps = np.zeros((n, len(KEYPOINT_ORDER), 3), np.float32)
    fov = np.zeros((n, 3), np.float32)
    n_loop = int(round(n * spec.get("loop", 0.0)))
    loop = []
    if n_loop:

        runs = None if "loop_runs" not in spec else [ov for ov, _ in spec["loop_runs"]]
        loop = loop_scenes(spec["seed"], n_loop, scene_dict, progress=progress, runs=runs)
    for k in tqdm(range(n), desc=f"render seed {spec['seed']}", disable=not progress, leave=False):
        rng = episode_rng(spec["seed"], k)
        if k >= n - n_loop:
            scene = loop[k - (n - n_loop)]
        else:
            tex = int(np.random.default_rng([spec["seed"], k // spec["fpt"], 5]).integers(0, 2**31 - 1))
            scene = sample_pose_variety(rng, sample_scene(rng, scfg, texture_seed=tex), spec["ray"])
            if spec.get("rim", 0.0) > 0.0 and np.random.default_rng([spec["seed"], k, 13]).uniform() < spec["rim"]:
                scene = sample_rim_pose(np.random.default_rng([spec["seed"], k, 17]), scene)
        fr = renderer.render(scene, rng)
        if imgs is None:
            H, W = fr.mask.shape
            imgs = np.zeros((n, H, W, 3), np.uint8)
            masks = np.zeros((n, H, W), np.uint8)
        imgs[k] = fr.image
        masks[k] = fr.mask
        for j, name in enumerate(KEYPOINT_ORDER):
            kp = fr.keypoints[name]
            kps[k, j] = (kp.xy[0], kp.xy[1], float(kp.visible))
        fov[k] = (scene.camera.center, scene.camera.center, g.fov_radius_px(scene.camera))
    return FrameSet(imgs, masks, kps, fov)


def sample_pose_variety(rng: np.random.Generator, scene, ray_fraction: float = 0.0):
    """Move the cannula to a random pose along an approach: the closed loop visits every stage from the
    start pose (shadow outside the view) to the tip just above the target, so training frames must too.

    The tip is put at a random blend between the start tip and a point above the target (plus noise),
    or (``ray_fraction`` of the frames) near the light ray through the target, where the servo's final
    approach runs: there the cannula's shadow tip meets the target's shadow, the hardest place to
    segment and the one the closed loop needs most. At least 0.15 mm above the retina.
    """

    start = scene.tip
    tgt = np.asarray(scene.target.xyz, float)
    if ray_fraction > 0.0 and rng.uniform() < ray_fraction:  # (0: no draw, the frames of version 1)
        to_light = np.asarray(scene.light.position, float) - tgt
        tip = tgt + to_light / np.linalg.norm(to_light) * rng.uniform(0.0, 1.0) ** 1.5 * 3.0 + rng.normal(0.0, 0.12, 3)
    else:
        above = tgt + np.array([0.0, 0.0, rng.uniform(0.0, 2.5)])
        w = rng.uniform(0.0, 1.0) ** 0.7
        tip = (1 - w) * start + w * above + rng.normal(0.0, 0.4, 3)
    r = np.hypot(tip[0], tip[1])
    if r > 5.8:
        tip[:2] *= 5.8 / r
    zmin = float(g.retina_z(tip[0], tip[1])) + 0.15
    tip[2] = max(tip[2], zmin)
    return scene.with_pose(g.pose_from_tip(np.asarray(scene.rcm), tip))


def sample_rim_pose(rng: np.random.Generator, scene, inside_px: float = 24.0, outside_px: float = 12.0,
                    tip_margin_px: float = 16.0, tries: int = 400):
    """A pose whose cannula shadow tip lies on the field-of-view rim (from ``inside_px`` inside it to
    ``outside_px`` beyond, px at 512) with the cannula tip in view (``tip_margin_px`` inside the rim):
    the shadow's cap cut by the rim, which the paper's controller meets at the view's edge and which random
    poses seldom give. Tips are drawn as :func:`sample_pose_variety` does; after ``tries`` draws without
    one, the last draw (any pose) is returned."""

    cam = scene.camera
    s = cam.size / 512.0
    fov_r = g.fov_radius_px(cam, scene.visible_radius, scene.eye_radius)
    L = np.asarray(scene.light.position, float)
    c = np.array([cam.center, cam.center])
    out = scene
    for _ in range(tries):
        out = sample_pose_variety(rng, scene)
        tip = out.tip
        if np.linalg.norm(g.project(cam, tip) - c) > fov_r - tip_margin_px * s:
            continue
        S = g.shadow_point(L, tip, scene.eye_radius)
        rho = float(np.linalg.norm(g.project(cam, S) - c))
        if fov_r - inside_px * s <= rho <= fov_r + outside_px * s:
            return out
    return out


def synthetic_frames(seed: int, n: int, size: int = 128) -> FrameSet:
    """Flat-coloured toy frames (no renderer): a capsule (cannula), a darker capsule (shadow), a disc
    (target) and an ellipse (target shadow) on a noisy orange disc. For tests of the training code."""
    rng = np.random.default_rng(seed)
    imgs = np.zeros((n, size, size, 3), np.uint8)
    masks = np.zeros((n, size, size), np.uint8)
    kps = np.zeros((n, len(KEYPOINT_ORDER), 3), np.float32)
    c = (size - 1) / 2
    for k in range(n):
        m = np.zeros((size, size), np.uint8)
        troc = np.array([-0.1 * size, c + rng.uniform(-0.2, 0.2) * size])
        hw = max(2, int(round(size * rng.uniform(0.02, 0.035))))
        tip = rng.uniform(0.35, 0.75, 2) * size
        stip = tip + rng.uniform(-0.15, 0.15, 2) * size
        tg = rng.uniform(0.3, 0.7, 2) * size
        tgs = tg + rng.uniform(-0.1, 0.1, 2) * size
        cv2.ellipse(m, tuple(int(v) for v in tgs), (max(2, size // 30), max(2, size // 45)), rng.uniform(0, 180),
                    0, 360, 4, -1)
        cv2.circle(m, tuple(int(v) for v in tg), max(2, size // 40), 3, -1)
        cv2.line(m, tuple(int(v) for v in troc), tuple(int(v) for v in stip), 2, 2 * hw + 1)
        cv2.line(m, tuple(int(v) for v in troc), tuple(int(v) for v in tip), 1, 2 * hw + 1)
        base = np.array([200, 90, 40], float) * rng.uniform(0.8, 1.2)
        img = np.broadcast_to(base, (size, size, 3)).copy()
        img[m == 1] = (170, 170, 175)
        img[m == 2] = base * 0.35
        img[m == 3] = (235, 215, 170)
        img[m == 4] = base * 0.7
        img += rng.normal(0, 6, img.shape)
        imgs[k] = np.clip(img, 0, 255).astype(np.uint8)
        masks[k] = m
        kps[k, 0] = (*tip, 1)
        kps[k, 1] = (*stip, 1)
        kps[k, 2] = (*tg, 1)
        kps[k, 3] = (*tgs, 1)
        kps[k, 5] = (*troc, 0)
    fov = np.tile(np.array([[c, c, size]], np.float32), (n, 1))
    return FrameSet(imgs, masks, kps, fov)


def build_augment(cfg: dict | None, size: int):
    """albumentations 2.0.8 pipeline (photometric, noise, blur, small affine; strict=True). None = no aug.

    No RandomShadow (it paints unlabeled shadows) and no elastic / grid distortion (they bend the
    straight cannula) (docs/ARCHITECTURE.md, Known traps).
    """
    if not cfg or not cfg.get("enabled", True):
        return None
    os.environ.setdefault("NO_ALBUMENTATIONS_UPDATE", "1")
    import albumentations as A

    p = float(cfg.get("p", 0.8))
    aff = float(cfg.get("affine", 1.0))
    return A.Compose([
        A.Affine(scale=(1 - 0.08 * aff, 1 + 0.08 * aff), translate_percent=(-0.04 * aff, 0.04 * aff),
                 rotate=(-12 * aff, 12 * aff), interpolation=cv2.INTER_LINEAR, mask_interpolation=cv2.INTER_NEAREST,
                 border_mode=cv2.BORDER_CONSTANT, fill=0, fill_mask=0, p=0.5 * p),
        A.HorizontalFlip(p=0.5 if cfg.get("flip", True) else 0.0),
        A.VerticalFlip(p=0.5 if cfg.get("flip", True) else 0.0),
        A.RandomBrightnessContrast(brightness_limit=0.25, contrast_limit=0.25, p=p),
        A.HueSaturationValue(hue_shift_limit=8, sat_shift_limit=20, val_shift_limit=10, p=0.5 * p),
        A.RandomGamma(gamma_limit=(80, 125), p=0.4 * p),
        A.OneOf([A.GaussianBlur(blur_limit=(3, 5), sigma_limit=(0.3, 1.2)),
                 A.MotionBlur(blur_limit=(3, 5))], p=0.4 * p),
        A.GaussNoise(std_range=(0.01, 0.04), p=0.5 * p),
    ], strict=True)
