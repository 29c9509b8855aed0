"""Segmenter training scenes taken from closed-loop approaches: the poses the controllers visit.

Random poses (``seg_data.sample_pose_variety``) rarely put the tip where the closed loop spends its
hardest frames: at the view's rim with a thin shadow crescent under the cannula while the paper's
controller enables the shadow, on the light ray with the shadow tip meeting the target shadow, or
0.10 mm above the retina in the servo's endgame, and never with the light probe moved. So a share of
the training frames (``data.loop_fraction``) are scenes recorded while oracle-perception episodes
run — the paper's controller, and the servo with the light moved — on scenes of their own seed
stream (never the benchmark's). Each episode gives a few frames: some from anywhere along its
approach, some from its last steps.

``data.loop_runs`` replaces the recorded runs. A run with ``perception=learned`` records the poses
the *learned* loop visits — where a segmenter's own errors take it (the shadow tip hidden at the
target's shadow, a cycle of holds) — with the renderer's exact labels: one DAgger round. Its frames
then depend on that checkpoint, whose digest is part of the frame cache's key.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from omegaconf import OmegaConf
from tqdm import tqdm

from eyels.closed_loop import compose_config
from eyels.control.registry import make_controller
from eyels.perception.learned import resolve_checkpoint
from eyels.resume import checkpoint_digest
from eyels.runner import build_env, build_perception, episode_options, make_payload, run_episode
from eyels.scene import sample_scene, scene_config_from

#: the closed-loop configs whose approaches are recorded (compose overrides), taken in turn per episode
LOOP_RUNS: tuple[tuple[str, ...], ...] = (
    ("perception=oracle", "controller=paper"),
    ("perception=oracle", "controller=servo", "light_control=auto"),
)


def _runs(runs: Sequence[Sequence[str]] | None) -> tuple[tuple[str, ...], ...]:
    """``runs`` (None: ``LOOP_RUNS``) as a tuple of override tuples, checked."""
    if runs is None:
        return LOOP_RUNS
    out = []
    for r in runs:
        if isinstance(r, str) or not all(isinstance(o, str) for o in r):
            raise ValueError(f"data.loop_runs entry {r!r}: each run is a list of closed-loop overrides, "
                             "e.g. [perception=oracle, controller=paper]")
        out.append(tuple(r))
    if not out:
        raise ValueError("data.loop_runs is empty; give at least one run (or null for the default runs)")
    return tuple(out)


def runs_key(runs: Sequence[Sequence[str]] | None) -> list:
    """What identifies the recorded runs' frames: their overrides, and the sha1 of the segmenter
    checkpoint of every run with learned perception (its frames follow that net's errors)."""
    key = []
    for ov in _runs(runs):
        per = OmegaConf.to_container(compose_config(list(ov)).perception, resolve=True)
        digest = checkpoint_digest(per)
        if digest is None and per.get("checkpoint") and per.get("masks", "net") == "net":
            raise FileNotFoundError(f"data.loop_runs {list(ov)}: segmenter checkpoint "
                                    f"{str(resolve_checkpoint(per['checkpoint']))!r} not found; "
                                    "train one first or drop the learned run")
        key.append([list(ov), None if digest is None else digest[:16]])
    return key


class _Recorder:
    """Wraps a perception and keeps the environment's scene at every frame it observes (the robot's pose, the
    light): training data, read from the simulator's truth."""

    def __init__(self, inner, env):
        self.inner, self.env = inner, env
        self.scenes: list = []

    def __getattr__(self, name):  # reset, privileged, bind, ...: the inner perception's
        if name in ("inner", "env"):
            raise AttributeError(name)
        return getattr(self.inner, name)

    def observe(self, frame, joints, marks, **kw):
        self.scenes.append(self.env.truth())
        return self.inner.observe(frame, joints, marks, **kw)


def _payloads(scene_cfg: dict | None, max_steps: int, runs=None) -> list[dict]:
    out = []
    for ov in _runs(runs):
        payload, _ = make_payload(compose_config(list(ov)))
        if scene_cfg:
            payload["scene"] = {**payload["scene"], **scene_cfg}
        payload["max_steps"] = int(max_steps)
        out.append(payload)
    return out


def pick_steps(n_steps: int, per_episode: int, tail: int, rng: np.random.Generator) -> list[int]:
    """``per_episode`` distinct step indices of an ``n_steps`` approach: half from anywhere, half from
    its last ``tail`` steps (fewer when the approach is shorter)."""
    if n_steps <= 0 or per_episode <= 0:
        return []
    k = min(per_episode, n_steps)
    n_tail = k // 2
    tail_lo = max(0, n_steps - tail)
    picked = set(rng.choice(np.arange(tail_lo, n_steps), size=min(n_tail, n_steps - tail_lo), replace=False).tolist())
    rest = [i for i in range(n_steps) if i not in picked]
    picked |= set(rng.choice(rest, size=min(k - len(picked), len(rest)), replace=False).tolist())
    return sorted(picked)


def loop_scenes(seed: int, n_frames: int, scene_cfg: dict | None = None, per_episode: int = 6, tail: int = 10,
                max_steps: int = 600, progress: bool = True, runs: Sequence[Sequence[str]] | None = None) -> list:
    """``n_frames`` scenes recorded from closed-loop episodes of ``runs`` (None: ``LOOP_RUNS``) in turn.

    Episode e's scene comes from ``SeedSequence([seed, e, 11])``, a stream no benchmark or dataset uses, and its
    run noise from ``run_rng(seed, e)``, so the same seed gives the same scenes. ``max_steps`` caps an episode
    (stuck ones otherwise repeat the same cycle for 1500 frames).
    """
    if n_frames <= 0:
        return []
    payloads = _payloads(scene_cfg, max_steps, runs)
    parts = []
    for p in payloads:
        env = build_env(p)
        parts.append((env, make_controller(p["controller"]), _Recorder(build_perception(p["perception"]), env),
                      episode_options(p), scene_config_from(p["scene"])))
    out: list = []
    e = 0
    bar = tqdm(total=n_frames, desc="loop scenes", disable=not progress, leave=False)
    while len(out) < n_frames:
        env, controller, rec, options, scfg = parts[e % len(parts)]
        ss = np.random.SeedSequence([int(seed), e, 11])
        scene_rng, _, pick_rng = (np.random.default_rng(s) for s in ss.spawn(3))
        rec.scenes = []
        run_episode(env, controller, rec, options, episode=e, seed=int(seed), scene=sample_scene(scene_rng, scfg))
        for i in pick_steps(len(rec.scenes), per_episode, tail, pick_rng)[: n_frames - len(out)]:
            out.append(rec.scenes[i])
            bar.update(1)
        e += 1
        if e > 50 * n_frames:  # every episode ended before its first frame: nothing to record
            raise RuntimeError("loop_scenes: the closed-loop episodes record no frames")
    bar.close()
    return out
