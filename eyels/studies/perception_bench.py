"""Speed of the segmenter and of one learned closed-loop step (for ``make bench``; not a test)."""

from __future__ import annotations

import time

import numpy as np

from eyels.perception.learned import LearnedPerception, resolve_checkpoint
from eyels.perception.segmenter import Segmenter, measure_fps, preprocess
from eyels.scene import SceneConfig, episode_rng, sample_scene
from eyels.render import Renderer, RenderConfig
from eyels.closed_loop import compose_config
from eyels.control.registry import make_controller
from eyels.runner import EpisodeOptions, run_episode
from eyels.sim.env import EyeEnv, env_config_from

DEFAULT_CHECKPOINT = "checkpoints/segmenter.pt"


def _frame(seed: int = 0) -> np.ndarray:
    scene = sample_scene(episode_rng(seed, 0), SceneConfig())
    return Renderer(RenderConfig()).render(scene, np.random.default_rng(seed)).image


def measure_inference(backend: str = "torch", threads: int = 2, n_frames: int = 200,
                      checkpoint: str = DEFAULT_CHECKPOINT, refine: dict | None = None) -> dict:
    """Frames/s of the net alone at its input size (batch 1), and of a whole 512-px frame → class map
    (refined per ``refine``, ``eyels.perception.refine``)."""
    seg = Segmenter(resolve_checkpoint(checkpoint), backend=backend, threads=threads, refine=refine)
    image = _frame()
    fps = measure_fps(seg, n=n_frames, warmup=10, x=preprocess(image, seg.input_size))
    t0 = time.perf_counter()
    for _ in range(max(n_frames // 4, 10)):
        seg.predict(image)
    full_s = (time.perf_counter() - t0) / max(n_frames // 4, 10)
    return {"backend": backend, "threads": threads, "input_size": seg.input_size, "frames": n_frames,
            "fps": fps, "frame_to_labels_fps": 1.0 / full_s}


def measure_learned_loop(n_steps: int = 300, threads: int = 2, controller: str = "paper",
                         checkpoint: str = DEFAULT_CHECKPOINT, refine: dict | None = None) -> dict:
    """Steps/s of the learned loop (render + segment [+ refine] + extract + decide + robot step) at 512 px."""
    cfg = compose_config([f"controller={controller}"])
    ctrl = make_controller(dict(cfg.controller))
    perception = LearnedPerception(checkpoint=checkpoint, threads=threads, refine=refine)
    env = EyeEnv(env_config_from(dict(cfg.scene), dict(cfg.render), dict(cfg.robot), max_steps=None,
                                 light_probe=True, success_radius_mm=0.0))
    steps, k = 0, 0
    t0 = time.perf_counter()
    while steps < n_steps:
        res = run_episode(env, ctrl, perception, EpisodeOptions(max_steps=n_steps), episode=k, seed=0)
        steps += max(res.steps, 1)
        k += 1
    wall = time.perf_counter() - t0
    tm = perception.timings
    n = max(tm["frames"], 1)
    other = wall - tm["segment"] - tm["features"]
    breakdown = (f"per frame: segment {1e3 * tm['segment'] / n:.1f} ms, features {1e3 * tm['features'] / n:.1f} ms, "
                 f"render + control + robot {1e3 * other / n:.1f} ms; {k} episodes")
    return {"steps": steps, "seconds": wall, "steps_per_s": tm["frames"] / wall, "breakdown": breakdown}
