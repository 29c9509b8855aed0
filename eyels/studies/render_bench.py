"""Render benchmark: frames/s with labels on one core, for a closed-loop-like sequence.

One eye (fixed texture and light) and varied cannula poses and targets, as in an episode or a
dataset; the static layers are warmed up first (one frame), then ``n_frames`` are timed.

    python -m eyels.studies.render_bench --size 512 --frames 200
"""

from __future__ import annotations

import argparse
import json
import time

import cv2
import numpy as np

from eyels.render.config import RenderConfig
from eyels.render.renderer import Renderer
from eyels.scene import SceneConfig, episode_rng
from eyels.train.dataset import PoseSampling, sample_frame_scene


def bench_scenes(size: int, n: int, seed: int = 0) -> list:
    """``n`` scenes of one eye (texture seed fixed) with dataset-like poses and Table II targets."""

    cfg = SceneConfig(image_size=int(size))
    poses = PoseSampling()
    return [sample_frame_scene(episode_rng(seed, k), cfg, poses, texture_seed=seed) for k in range(n)]


def measure(size: int, n_frames: int, seed: int = 0, cfg: RenderConfig | None = None) -> dict:
    """Render ``n_frames`` frames (with labels and keypoints) at ``size`` px on one thread.

    Returns {"size", "frames", "seconds", "fps"} (wall clock) plus "cpu_seconds" and "cpu_fps"
    (this process's CPU time: the fair figure on a busy machine).
    """
    prev = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        scenes = bench_scenes(size, n_frames, seed)
        r = Renderer(cfg or RenderConfig())
        r.render(scenes[0], np.random.default_rng(seed))  # warm the static caches
        rngs = [episode_rng(seed + 1, k) for k in range(n_frames)]
        t0, c0 = time.perf_counter(), time.process_time()
        for sc, rng in zip(scenes, rngs):
            r.render(sc, rng)
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    finally:
        cv2.setNumThreads(prev)
    return {"size": int(size), "frames": int(n_frames), "seconds": float(dt), "fps": float(n_frames / dt),
            "cpu_seconds": float(cpu), "cpu_fps": float(n_frames / max(cpu, 1e-9))}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, nargs="+", default=[512, 1024])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    for s in a.size:
        print(json.dumps(measure(s, a.frames, a.seed)))


if __name__ == "__main__":
    main()
