"""Closed loop: scene → perception → controller → robot, episode after episode; metrics and reports.

``python -m eyels.closed_loop`` (Hydra, ``configs/closed_loop.yaml``) runs ``eval.num_targets``
episodes — or the 1926-target benchmark set with ``eval=benchmark`` — and writes to ``out_dir``
(default: Hydra's run folder) ``results.csv``, ``summary.json``, ``episodes.jsonl``, ``table.md``,
``fig7_altitude.png``, ``fig8_depth.png`` and ``episode.gif``.

Episode k's scene is drawn from ``episode_rng(eval.seed, k)`` (the benchmark's logic), and its run
noise from an independent stream of the same seed, so results do not depend on ``eval.n_jobs``;
``eval.episode=K`` reruns one episode alone, ``eval.scenes_file=<episodes.jsonl>`` reruns from the
recorded scene dicts (``Scene.from_dict``).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from eyels import geometry as g
from eyels.control import make_controller
from eyels.control.base import fast_replace
from eyels.control.command import Command
from eyels.control.trocar import TrocarEstimateError, probe_trocar
from eyels.metrics import by_rim_distance, final_metrics, shaft_clearance_f, summarize, tip_clearance_f
from eyels.robot import RobotConfig, SimRobot, robot_config_from
from eyels.scene import BENCHMARK_SEED, BENCHMARK_SIZE, Scene, episode_rng, sample_scene, scene_config_from
from eyels.config_keys import known_fields

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"

#: results.csv columns, in order (issue 3 item 4 first, then diagnostics)
RESULT_COLUMNS = (
    "episode", "kind", "outcome", "steps", "dz", "dxy", "d3", "clearance", "min_clearance", "min_shaft_clearance",
    "tip_x", "tip_y", "tip_z", "target_x", "target_y", "target_z",
    "reason", "final_phase", "probe_steps", "trocar_err_px", "h_flips", "safety_steps", "hold_steps",
    "align_h_steps", "enable_shadow_steps", "shadow_align_steps", "insert_steps", "clamped_steps",
    "d_tip_target_px", "d_shadow_px", "d_esp_ts_px",
    "light_moves", "light_steps", "gate_rejections",  # controller.robust (eyels.control.robust)
)


class ClosedLoopConfigError(ValueError):
    """An eval / closed-loop config value out of range."""


# --------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class EvalConfig:
    """The ``eval`` group: which episodes, how long, how parallel, which outputs."""

    num_targets: int = 50
    seed: int = 0
    max_steps: int = 1500
    n_jobs: int = 1
    benchmark: bool = False
    episode: int | None = None
    scenes_file: str | None = None
    chunk_size: int = 16
    plots: bool = True
    gif: bool = True
    gif_episode: int | None = None
    gif_max_frames: int = 60
    gif_fps: float = 8.0
    gif_size: int = 320
    progress: bool = True
    resume: bool = True

    def validate(self) -> "EvalConfig":
        def chk(cond, name, value, allowed):
            if not cond:
                raise ClosedLoopConfigError(f"eval.{name} = {value!r} is out of range: {allowed}")

        chk(1 <= self.num_targets <= 1_000_000, "num_targets", self.num_targets, "[1, 1e6]")
        chk(1 <= self.max_steps <= 1_000_000, "max_steps", self.max_steps, "[1, 1e6]")
        chk(1 <= self.n_jobs <= 64, "n_jobs", self.n_jobs, "[1, 64]")
        chk(1 <= self.chunk_size <= 10_000, "chunk_size", self.chunk_size, "[1, 10000]")
        chk(1 <= self.gif_max_frames <= 2000, "gif_max_frames", self.gif_max_frames, "[1, 2000]")
        chk(0.5 <= self.gif_fps <= 60, "gif_fps", self.gif_fps, "[0.5, 60]")
        chk(64 <= self.gif_size <= 2048, "gif_size", self.gif_size, "[64, 2048] px")
        if self.benchmark:
            chk(self.seed == BENCHMARK_SEED, "seed", self.seed,
                f"{BENCHMARK_SEED} with eval.benchmark=true (the fixed benchmark set)")
            chk(self.num_targets <= BENCHMARK_SIZE, "num_targets", self.num_targets,
                f"≤ {BENCHMARK_SIZE} with eval.benchmark=true")
        if self.episode is not None and self.scenes_file is None:
            chk(0 <= self.episode < self.num_targets, "episode", self.episode, f"[0, num_targets={self.num_targets})")
        if self.scenes_file is not None:
            chk(Path(self.scenes_file).is_file(), "scenes_file", self.scenes_file, "an existing episodes.jsonl")
        return self


def eval_config_from(mapping: Mapping | None) -> EvalConfig:
    """:class:`EvalConfig` from a mapping (e.g. Hydra's ``cfg.eval``); unknown keys fail by name."""
    d, known = known_fields(EvalConfig, mapping, "eval", ClosedLoopConfigError)
    out = {}
    for k, v in d.items():
        default = known[k].default
        if v is None:
            out[k] = None
        elif isinstance(default, bool):
            if not isinstance(v, bool):
                raise ClosedLoopConfigError(f"eval.{k} = {v!r}: expected true/false")
            out[k] = v
        elif isinstance(default, int) or k in ("episode", "gif_episode"):
            if isinstance(v, bool) or float(v) != int(v):
                raise ClosedLoopConfigError(f"eval.{k} = {v!r}: expected an integer")
            out[k] = int(v)
        elif isinstance(default, float):
            out[k] = float(v)
        else:
            out[k] = str(v)
    return EvalConfig(**out).validate()


@dataclass(frozen=True)
class EpisodeConfig:
    """What :func:`run_episode` needs besides the scene, controller and perception."""

    max_steps: int = 1500
    robot: RobotConfig = field(default_factory=RobotConfig)
    record: bool = False

    @staticmethod
    def from_cfg(cfg) -> "EpisodeConfig":
        """From the closed-loop config (``eval.max_steps``, ``robot``) or a flat mapping."""
        if isinstance(cfg, EpisodeConfig):
            return cfg
        if cfg is None:
            return EpisodeConfig()
        ev = cfg.get("eval") if "eval" in cfg else None
        max_steps = int(ev["max_steps"]) if ev is not None and "max_steps" in ev else int(cfg.get("max_steps", 1500))
        rob = cfg.get("robot")
        robot = rob if isinstance(rob, RobotConfig) else robot_config_from(rob)
        return EpisodeConfig(max_steps=max_steps, robot=robot, record=bool(cfg.get("record", False)))


# --------------------------------------------------------------------------- one episode


@dataclass(frozen=True)
class StepRecord:
    """One frame of a recorded episode: the pose and tip (truth), what the controller saw and did."""

    step: int
    joints: tuple[float, float, float]
    tip: tuple[float, float, float]
    clearance: float
    obs: object
    command: Command
    esp: tuple[float, float] | None


@dataclass
class EpisodeResult:
    """An episode's outcome and metrics (DESIGN §3); ``trajectory`` only when recorded."""

    episode: int
    scene: Scene
    outcome: str
    reason: str
    steps: int
    metrics: dict
    tip: tuple[float, float, float]
    extra: dict
    trajectory: list[StepRecord] | None = None

    @property
    def kind(self) -> str:
        return self.scene.target.kind

    def row(self) -> dict:
        """The results.csv row."""
        t = self.scene.target.xyz
        r = {"episode": self.episode, "kind": self.kind, "outcome": self.outcome, "steps": self.steps,
             **self.metrics, "tip_x": self.tip[0], "tip_y": self.tip[1], "tip_z": self.tip[2],
             "target_x": t[0], "target_y": t[1], "target_z": t[2], "reason": self.reason, **self.extra}
        return {k: r.get(k, "") for k in RESULT_COLUMNS}


_PHASE_COLUMNS = {"hold": "hold_steps", "align_h": "align_h_steps", "enable_shadow": "enable_shadow_steps",
                  "shadow_align": "shadow_align_steps", "insert": "insert_steps"}


def run_episode(scene: Scene, controller, perception, cfg=None, rng: np.random.Generator | None = None,
                episode: int = 0) -> EpisodeResult:
    """Run one episode to an outcome: success, stuck (``max_steps`` moves spent), contact, lost.

    ``cfg`` is an :class:`EpisodeConfig` or the closed-loop config; ``rng`` drives perception and
    robot noise. Contact = tip clearance ≤ 0 at any step: the episode stops there.
    """
    cfg = EpisodeConfig.from_cfg(cfg)
    rng = rng if rng is not None else np.random.default_rng(0)
    R = scene.eye_radius
    rcm = tuple(float(v) for v in scene.rcm)
    robot = SimRobot.from_config(cfg.robot, rcm, scene.pose, rng)
    perception.reset(scene, rng)
    min_cl = math.inf
    min_shaft = math.inf

    def observe():
        obs = perception.observe(fast_replace(scene, pose=robot.pose), rng)
        # the robot's own joint readings (never scene truth); controllers may use them (servo, metric)
        return obs if obs.joints is not None else fast_replace(obs, joints=robot.joints())

    def contact_check() -> bool:
        nonlocal min_cl, min_shaft
        tip = robot.tip()
        cl = tip_clearance_f(tip[0], tip[1], tip[2], R)
        min_cl = min(min_cl, cl)
        min_shaft = min(min_shaft, shaft_clearance_f(rcm, tip, R))
        return cl <= 0.0

    extra = {"probe_steps": 0, "trocar_err_px": "", "h_flips": 0, "safety_steps": 0, "clamped_steps": 0,
             **{c: 0 for c in _PHASE_COLUMNS.values()}}
    outcome, reason, steps = "", "", 0
    traj: list[StepRecord] | None = [] if cfg.record else None
    if contact_check():
        outcome, reason = "contact", "tip touches the retina at the start"
    if not outcome and getattr(perception, "trocar", "given") == "estimated":
        try:
            est, n_probe, _ = probe_trocar(robot, observe, getattr(perception, "probe_span_deg", 1.0))
        except TrocarEstimateError as e:
            outcome, reason, n_probe = "lost", f"trocar estimate failed: {e}", 0
        else:
            perception.set_trocar(est)
            true = g.project(scene.camera, np.asarray(rcm))
            extra["trocar_err_px"] = float(math.hypot(est[0] - true[0], est[1] - true[1]))
        extra["probe_steps"] = n_probe
        if not outcome and contact_check():
            outcome, reason = "contact", "tip touched the retina while probing the trocar"

    mem = None
    obs = None
    if not outcome:
        obs = observe()
        mem = controller.init_memory(obs)
        counts = dict.fromkeys(_PHASE_COLUMNS, 0)
        for k in range(cfg.max_steps + 1):
            cmd, mem = controller.decide(obs, mem)
            if traj is not None:
                traj.append(StepRecord(k, robot.joints(), robot.tip(), tip_clearance_f(*robot.tip(), R), obs, cmd,
                                       getattr(mem, "esp", None)))
            if cmd.arrive:
                outcome, steps = "success", k
                break
            if cmd.abort:
                # a controller may recover instead (light_control=auto moves the light probe: eyels.control.robust)
                rec = controller.recover(cmd, mem, scene, robot, perception, rng) if hasattr(controller, "recover") else None
                if rec is not None:
                    scene, mem = rec
                    obs = observe()
                    continue
                outcome, reason, steps = "lost", cmd.abort, k
                break
            if k == cfg.max_steps:
                outcome, reason, steps = "stuck", f"step budget of {cfg.max_steps} spent", k
                break
            if cmd.phase in counts:
                counts[cmd.phase] += 1
            robot.move(cmd)
            if contact_check():
                outcome, reason, steps = "contact", f"tip clearance ≤ 0 after step {k + 1} ({cmd.label()})", k + 1
                break
            obs = observe()
        for ph, col in _PHASE_COLUMNS.items():
            extra[col] = counts[ph]
        extra["final_phase"] = cmd.phase
        extra["h_flips"] = getattr(mem, "h_flips", "")
        extra["safety_steps"] = getattr(mem, "safety_steps", "")
        for col, attr in (("light_moves", "light_moves"), ("light_steps", "light_steps"),
                          ("gate_rejections", "rejections")):
            extra[col] = getattr(mem, attr, "")
    extra["clamped_steps"] = robot.clamped_steps
    tip = robot.tip()
    m = final_metrics(tip, scene.target.xyz, R)
    m["min_clearance"], m["min_shaft_clearance"] = min_cl, min_shaft
    extra.update(_image_gaps(obs, mem))
    return EpisodeResult(episode, scene, outcome, reason, steps, m, tip, extra, traj)


def _image_gaps(obs, mem) -> dict:
    """Last frame's image distances (px): tip–target, shadow tip–target shadow, p_esp–target shadow."""
    out = {"d_tip_target_px": "", "d_shadow_px": "", "d_esp_ts_px": ""}
    if obs is None:
        return out
    if obs.tip is not None:
        out["d_tip_target_px"] = float(math.hypot(*(np.asarray(obs.tip) - obs.target)))
    if obs.shadow_tip is not None:
        out["d_shadow_px"] = float(math.hypot(*(np.asarray(obs.shadow_tip) - obs.target_shadow)))
    esp = getattr(mem, "esp", None)
    if esp is not None:
        out["d_esp_ts_px"] = float(math.hypot(esp[0] - obs.target_shadow[0], esp[1] - obs.target_shadow[1]))
    return out


# --------------------------------------------------------------------------- many episodes


def build_perception(perception_cfg, render_cfg):
    """``hydra.utils.instantiate(cfg.perception, render_cfg=<plain dict of cfg.render>)``."""
    from hydra.utils import instantiate
    from omegaconf import DictConfig, OmegaConf

    if isinstance(perception_cfg, DictConfig):
        perception_cfg = OmegaConf.to_container(perception_cfg, resolve=True)
    if isinstance(render_cfg, DictConfig):
        render_cfg = OmegaConf.to_container(render_cfg, resolve=True)
    # perception.noise_px / drop_prob / ... (configs/noise/): wrap in NoisyPerception when non-zero
    from eyels.perception.noisy import split_noise, wrap_from_config

    perception_cfg, noise = split_noise(perception_cfg or {})
    return wrap_from_config(instantiate(perception_cfg, render_cfg=dict(render_cfg or {}), _convert_="all"), noise)


def run_rng(seed: int, k: int) -> np.random.Generator:
    """Episode k's run-noise stream (perception, robot), independent of its scene stream."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(k), 1]))


def _scene_for(payload: dict, k: int) -> tuple[Scene, int]:
    rec = payload.get("scenes", {}).get(k)
    if rec is not None:
        return Scene.from_dict(rec["scene"]), int(rec.get("seed", payload["seed"]))
    return sample_scene(episode_rng(payload["seed"], k), scene_config_from(payload["scene"])), payload["seed"]


def _run_chunk(payload: dict, indices: list[int]) -> list[tuple[dict, dict]]:
    """Worker: run episodes ``indices``; returns (results row, scene dict) pairs."""
    controller = make_controller(payload["controller"])
    perception = build_perception(payload["perception"], payload["render"])
    ep_cfg = EpisodeConfig(payload["max_steps"], robot_config_from(payload["robot"]))
    out = []
    for k in indices:
        scene, seed = _scene_for(payload, k)
        res = run_episode(scene, controller, perception, ep_cfg, run_rng(seed, k), episode=k)
        out.append((res.row(), {"episode": k, "seed": seed, "scene": scene.to_dict()}))
    return out


def rerun_episode(payload: dict, k: int, record: bool = True) -> EpisodeResult:
    """Rerun episode ``k`` of a run (same scene, same noise) in this process, optionally recorded."""
    controller = make_controller(payload["controller"])
    perception = build_perception(payload["perception"], payload["render"])
    scene, seed = _scene_for(payload, k)
    ep_cfg = EpisodeConfig(payload["max_steps"], robot_config_from(payload["robot"]), record=record)
    return run_episode(scene, controller, perception, ep_cfg, run_rng(seed, k), episode=k)


def run_episodes(payload: dict, indices: list[int], n_jobs: int = 1, chunk_size: int = 16,
                 progress: bool = True, store=None, done: Mapping | None = None) -> tuple[list[dict], list[dict]]:
    """Run the given episodes over ``n_jobs`` processes; rows and scene records sorted by episode.

    ``done``: episode → (row, scene record) already finished (``EpisodeStore.load()``): taken as they are, not
    run again. ``store`` (an :class:`eyels.resume.EpisodeStore`): every finished chunk is written there at
    once, so a killed run resumes where it stopped.
    """
    from tqdm import tqdm

    done = done or {}
    pairs: list[tuple[dict, dict]] = [done[k] for k in indices if k in done]
    if pairs:
        where = f" in {store.root}" if store is not None else ""
        print(f"[closed_loop] resuming: {len(pairs)} of {len(indices)} episodes found{where}")
    indices = [k for k in indices if k not in done]
    chunks = [indices[i:i + chunk_size] for i in range(0, len(indices), chunk_size)]

    def finished(res: list[tuple[dict, dict]]) -> None:
        if store is not None:
            store.save(res)
        pairs.extend(res)
        bar.update(len(res))

    bar = tqdm(total=len(indices), desc="episodes", unit="ep", disable=not progress, mininterval=1.0)
    if n_jobs == 1 or len(chunks) == 1:
        for c in chunks:
            finished(_run_chunk(payload, c))
    elif chunks:
        from joblib import Parallel, delayed

        par = Parallel(n_jobs=n_jobs, backend="loky", return_as="generator_unordered")
        for res in par(delayed(_run_chunk)(payload, c) for c in chunks):
            finished(res)
    bar.close()
    pairs.sort(key=lambda p: p[0]["episode"])
    return [p[0] for p in pairs], [p[1] for p in pairs]


def _plain(node):
    from omegaconf import DictConfig, OmegaConf

    return OmegaConf.to_container(node, resolve=True) if isinstance(node, DictConfig) else dict(node or {})


def make_payload(cfg) -> tuple[dict, EvalConfig]:
    """The picklable description of a run that every worker rebuilds its components from."""
    ev = eval_config_from(_plain(cfg["eval"]))
    render = _plain(cfg.get("render")) if cfg.get("render") is not None else {}
    payload = {
        "seed": ev.seed, "max_steps": ev.max_steps,
        "scene": _plain(cfg["scene"]), "controller": _plain(cfg["controller"]),
        "perception": _plain(cfg["perception"]), "render": render, "robot": _plain(cfg.get("robot")),
    }
    # controller.robust.enabled: auto → on unless the perception is the oracle (eyels.control.robust)
    from eyels.control.robust import resolve_auto

    payload["controller"] = resolve_auto(payload["controller"], payload["perception"])
    # fail early, in this process, on a bad component config
    scene_config_from(payload["scene"])
    make_controller(payload["controller"])
    build_perception(payload["perception"], payload["render"])
    robot_config_from(payload["robot"])
    if ev.scenes_file:
        recs = {}
        with open(ev.scenes_file) as f:
            for i, line in enumerate(f):
                if line.strip():
                    try:
                        rec = json.loads(line)
                        Scene.from_dict(rec["scene"])
                    except (ValueError, KeyError, TypeError) as e:
                        raise ClosedLoopConfigError(f"eval.scenes_file {ev.scenes_file}: line {i + 1} is not a "
                                                    f"valid episode record ({e})") from None
                    recs[int(rec["episode"])] = rec
        payload["scenes"] = recs
    return payload, ev


def episode_indices(ev: EvalConfig, payload: dict) -> list[int]:
    if ev.scenes_file:
        idx = sorted(payload["scenes"])
        if ev.episode is not None:
            if ev.episode not in payload["scenes"]:
                raise ClosedLoopConfigError(f"eval.episode = {ev.episode}: not in {ev.scenes_file} "
                                            f"(episodes {idx[0]}..{idx[-1]})")
            return [ev.episode]
        return idx
    return [ev.episode] if ev.episode is not None else list(range(ev.num_targets))


def run(cfg, out_dir: str | Path | None = None) -> dict:
    """Run the closed-loop evaluation described by ``cfg`` and write its outputs to ``out_dir``.

    Returns the summary (what ``summary.json`` holds). ``out_dir=None`` writes nothing.
    """
    from eyels import report

    payload, ev = make_payload(cfg)
    indices = episode_indices(ev, payload)
    store = None
    if out_dir is not None and ev.resume:
        from eyels.resume import EpisodeStore

        store = EpisodeStore(out_dir, payload)
    done = store.load() if store is not None else {}
    resumed = set(done) & set(indices)
    t0 = time.perf_counter()
    rows, scenes = run_episodes(payload, indices, ev.n_jobs, ev.chunk_size, ev.progress, store, done)
    wall = time.perf_counter() - t0
    total_steps = sum(int(r["steps"]) + int(r["probe_steps"]) for r in rows)
    # the speed is that of the episodes run now, not of those read back from the resume store
    new_steps = sum(int(r["steps"]) + int(r["probe_steps"]) for r in rows if r["episode"] not in resumed)
    summary = summarize(rows)
    summary["by_rim_mm"] = by_rim_distance(rows, scenes)
    summary.update({
        "wall_s": wall, "steps_per_s": new_steps / wall if wall > 0 and new_steps else None,
        "total_steps": total_steps, "resumed_episodes": len(resumed),
        "n_jobs": ev.n_jobs, "seed": ev.seed, "benchmark": ev.benchmark, "max_steps": ev.max_steps,
        "controller": payload["controller"], "perception": payload["perception"], "robot": payload["robot"],
        "scene": payload["scene"],
    })
    if out_dir is not None:
        out = Path(out_dir)
        report.write_outputs(out, rows, scenes, summary)
        if ev.plots or ev.gif:
            from eyels import plots

            plots.write_plots(out, rows, payload, ev)
    return summary


def benchmark(n_targets: int = BENCHMARK_SIZE, n_jobs: int = 2) -> dict:
    """Time the oracle benchmark run with the paper's controller (no files written).

    Returns ``wall_s`` (episodes only), ``steps_per_s``, ``total_steps``, ``n_targets``, ``n_jobs``
    and the outcome counts.
    """
    cfg = compose_config(["eval=benchmark", "perception=oracle", "controller=paper",
                          f"eval.num_targets={int(n_targets)}", f"eval.n_jobs={int(n_jobs)}",
                          "eval.progress=false"])
    s = run(cfg, None)
    return {"wall_s": s["wall_s"], "steps_per_s": s["steps_per_s"], "total_steps": s["total_steps"],
            "n_targets": int(n_targets), "n_jobs": int(n_jobs),
            "outcomes": {o: s["all"][o] for o in ("success", "stuck", "contact", "lost")}}


def compose_config(overrides: list[str] | tuple[str, ...] = ()):
    """The closed-loop config composed with Hydra's compose API (for tests, notebooks, benchmarks)."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    if GlobalHydra.instance().is_initialized():
        return compose(config_name="closed_loop", overrides=list(overrides))
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(config_name="closed_loop", overrides=list(overrides))


def _hydra_main():
    import hydra
    from hydra.core.hydra_config import HydraConfig

    @hydra.main(version_base="1.3", config_path=str(CONFIG_DIR), config_name="closed_loop")
    def main(cfg) -> float | None:
        out_dir = cfg.get("out_dir") or HydraConfig.get().runtime.output_dir
        s = run(cfg, out_dir)
        a = s["all"]
        print(f"[closed_loop] {a['n']} episodes: success {a['success']}, stuck {a['stuck']}, "
              f"contact {a['contact']}, lost {a['lost']}; wall {s['wall_s']:.1f} s; outputs in {out_dir}")
        return a["success"] / a["n"]

    main()


if __name__ == "__main__":
    _hydra_main()
