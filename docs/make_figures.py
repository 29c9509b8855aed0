"""Regenerate the README pictures in docs/img/: rendered frames beside their label overlays.

    .venv/bin/python docs/make_figures.py [--size 448]

Four cases: floating / retinal target × cannula shadow visible / not visible, plus a contact sheet
of dataset frames and a 1024-px close-up. Frames come from the dataset sampler with fixed seeds, so
the pictures are reproducible. PNGs are palette-quantized to stay small (< 300 kB each).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from eyels.train.dataset import PoseSampling, sample_frame_scene  # noqa: E402
from eyels.render import RenderConfig, Renderer  # noqa: E402
from eyels.render.overlay import overlay  # noqa: E402
from eyels.scene import SceneConfig, episode_rng  # noqa: E402

CASES = [
    ("floating_shadow", "floating", True),
    ("retinal_shadow", "retinal", True),
    ("floating_no_shadow", "floating", False),
    ("retinal_no_shadow", "retinal", False),
]


def _quant(img: np.ndarray, colors: int = 256) -> np.ndarray:
    method = Image.Quantize.MEDIANCUT
    return np.asarray(Image.fromarray(img).quantize(colors=colors, method=method,
                                                    dither=Image.Dither.NONE).convert("RGB"))


def _save(img: np.ndarray, path: Path, colors: int = 256) -> int:
    Image.fromarray(img).quantize(colors=colors, method=Image.Quantize.MEDIANCUT,
                                  dither=Image.Dither.NONE).save(path, optimize=True)
    return path.stat().st_size


def _save_pair(left: np.ndarray, right: np.ndarray, path: Path) -> int:
    """Side by side as one palette PNG: each half gets its own share of the 256 colours, so the overlay's
    colours do not tint the frame (and the file stays small)."""
    gap = np.full((left.shape[0], 6, 3), 255, np.uint8)
    pair = np.hstack([_quant(left, 160), gap, _quant(right, 95)])
    cols, inv = np.unique(pair.reshape(-1, 3), axis=0, return_inverse=True)
    assert len(cols) <= 256
    im = Image.fromarray(inv.reshape(pair.shape[:2]).astype(np.uint8), mode="P")
    im.putpalette(cols.astype(np.uint8).reshape(-1).tolist())
    im.save(path, optimize=True)
    return path.stat().st_size


def find_frame(renderer, size: int, kind: str, shadow: bool, seed: int = 7, max_k: int = 400):
    cfg = SceneConfig(image_size=size, trocar_azimuth_jitter_deg=35.0, light_jitter_mm=0.6)
    for k in range(max_k):
        sc = sample_frame_scene(episode_rng(seed, k), cfg, PoseSampling())
        if sc.target.kind != kind:
            continue
        f = renderer.render(sc, episode_rng(seed, k))
        kp = f.keypoints
        ok = kp["cannula_tip"].visible and kp["target"].visible
        if shadow:
            ok = ok and kp["cannula_shadow_tip"].visible and (f.mask == 2).sum() > 800
            if kind == "floating":
                ok = ok and kp["target_shadow"].visible and (f.mask == 4).sum() > 30
        else:
            ok = ok and (f.mask == 2).sum() == 0
        if ok:
            return k, f
    raise RuntimeError(f"no {kind} frame with shadow={shadow} in {max_k} tries")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=448)
    ap.add_argument("--out", default=str(ROOT / "docs" / "img"))
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    r = Renderer(RenderConfig())
    for name, kind, shadow in CASES:
        k, f = find_frame(r, a.size, kind, shadow)
        n = _save_pair(f.image, overlay(f.image, f.mask, f.keypoints), out / f"{name}.png")
        print(f"{name}: frame {k}, {n / 1024:.0f} kB")
    # contact sheet: 3×2 dataset frames at 256 px
    cfg = SceneConfig(image_size=256, trocar_azimuth_jitter_deg=35.0, light_jitter_mm=0.6)
    tiles = [r.render(sample_frame_scene(episode_rng(1, k), cfg), episode_rng(1, k)).image for k in range(6)]
    sheet = np.vstack([np.hstack(tiles[:3]), np.hstack(tiles[3:])])
    print(f"dataset_sheet: {_save(sheet, out / 'dataset_sheet.png') / 1024:.0f} kB")
    # a 1024-px frame, centre crop
    k, f = find_frame(r, 1024, "floating", True, seed=3)
    kp = f.keypoints["cannula_tip"].xy
    c0 = int(np.clip(kp[0] - 256, 0, 512))
    r0 = int(np.clip(kp[1] - 256, 0, 512))
    crop = f.image[r0:r0 + 512, c0:c0 + 512]
    print(f"closeup_1024: {_save(crop, out / 'closeup_1024.png') / 1024:.0f} kB")


if __name__ == "__main__":
    main()
