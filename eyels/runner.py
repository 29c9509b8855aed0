"""The closed loop as a short runner over the environment: frame → perception → controller → env.step.

One episode (:func:`run_episode`)::

    obs, info = env.reset(seed=s, options={"episode": k})            # the marks, the task spec
    perception.reset(info["task"], marks)
    loop: observation = perception.observe(obs["frame"], obs["joints"], marks)
          command, memory = controller.decide(observation, memory)
          obs, ... = env.step(action(command))                         # until arrival, abort, contact, budget

The controller sees the perception's Observation only; the environment scores the episode from its truth. Many
episodes (:func:`run_episodes`) run in ``n_jobs`` processes, each rebuilding its components from a picklable
payload, so results do not depend on ``n_jobs``; finished chunks go to a resume store as they finish.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np
from hydra.utils import instantiate
from joblib import Parallel, delayed
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from eyels import geometry as g
from eyels.config_keys import check_ranges, known_fields, num
from eyels.contracts import Command, HandMarks, Observation
from eyels.control.registry import make_controller
from eyels.control.robust import resolve_smooth
from eyels.control.trocar import TrocarEstimateError, fit_trocar, probe_offsets, unique_lines
from eyels.metrics import by_rim_distance, summarize
from eyels.perception.noisy import noise_on, split_noise, wrap_from_config
from eyels.resume import EpisodeStore
from eyels.scene import BENCHMARK_SEED, BENCHMARK_SIZE, Scene, episode_rng, run_rng, sample_scene, scene_config_from
from eyels.sim.env import EyeEnv, env_config_from
from eyels.sim.robot import robot_config_from
from eyels.sim.scoring import tip_clearance_f
from eyels.workers import exit_with_parent

#: results.csv columns, in order (the metrics of docs/ARCHITECTURE.md first, then diagnostics)
RESULT_COLUMNS = (
    "episode", "kind", "outcome", "steps", "dz", "dxy", "d3", "clearance", "min_clearance", "min_shaft_clearance",
    "tip_x", "tip_y", "tip_z", "target_x", "target_y", "target_z",
    "reason", "final_phase", "probe_steps", "trocar_err_px", "h_flips", "safety_steps", "hold_steps",
    "align_h_steps", "enable_shadow_steps", "shadow_align_steps", "insert_steps", "clamped_steps",
    "d_tip_target_px", "d_shadow_px", "d_esp_ts_px",
    "light_moves", "light_steps", "gate_rejections",
)
TROCAR_MODES = ("given", "estimated")


@dataclass(frozen=True)
class TaskConfig:
    """Perception-config keys the runner takes (the episode's task, not the perception's)."""

    trocar: str = "given"  # given (hand-marked) | estimated (least squares from probing lines, paper §II-A)
    mark_error_px: float = num(0.0, 0.0, 50.0, "px")  # Gaussian error of every hand mark (px of the frame)
    probe_span_deg: float = num(1.0, 0.01, 10.0, "deg")  # trocar probing: azimuth ± this span


TASK_KEYS = tuple(f.name for f in fields(TaskConfig))


class ClosedLoopConfigError(ValueError):
    """An eval / closed-loop config value out of range."""


# --------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class EvalConfig:
    """The ``eval`` group: which episodes, how long, how parallel, which outputs."""

    num_targets: int = num(50, 1, 1_000_000, integer=True)
    seed: int = num(0, 0, 2**32 - 1, integer=True)
    max_steps: int = num(1500, 1, 1_000_000, integer=True)
    n_jobs: int = num(1, 1, 64, integer=True)
    benchmark: bool = False
    episode: int | None = None
    scenes_file: str | None = None
    chunk_size: int = num(16, 1, 10_000, integer=True)
    plots: bool = True
    gif: bool = True
    gif_episode: int | None = None
    gif_max_frames: int = num(60, 1, 2000, integer=True)
    gif_fps: float = num(8.0, 0.5, 60.0)
    gif_size: int = num(320, 64, 2048, "px", integer=True)
    progress: bool = True
    resume: bool = True

    def validate(self) -> "EvalConfig":
        def chk(cond, name, value, allowed):
            if not cond:
                raise ClosedLoopConfigError(f"eval.{name} = {value!r} is out of range: {allowed}")

        check_ranges(self, "eval", ClosedLoopConfigError)
        if self.benchmark:
            chk(self.seed == BENCHMARK_SEED, "seed", self.seed,
                f"{BENCHMARK_SEED} with eval.benchmark=true (the fixed benchmark set)")
            chk(self.num_targets <= BENCHMARK_SIZE, "num_targets", self.num_targets,
                f"≤ {BENCHMARK_SIZE} with eval.benchmark=true")
        if self.episode is not None and self.scenes_file is None:
            chk(0 <= self.episode < self.num_targets, "episode", self.episode, f"[0, num_targets={self.num_targets})")
        if self.gif_episode is not None:
            last = self.num_targets if self.episode is None else self.episode + 1
            chk(isinstance(self.gif_episode, int) and (self.episode or 0) <= self.gif_episode < last, "gif_episode",
                self.gif_episode, f"an episode of this run: [{self.episode or 0}, {last})")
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
class EpisodeOptions:
    """What :func:`run_episode` needs besides the environment, controller and perception."""

    max_steps: int = 1500
    trocar: str = "given"  # given (hand-marked) | estimated (least squares from probing lines, paper §II-A)
    probe_span_deg: float = 1.0  # trocar probing: azimuth ± this span, in ΔH = 0.5° steps
    record: bool = False

    def validate(self) -> "EpisodeOptions":
        if self.trocar not in TROCAR_MODES:
            raise ClosedLoopConfigError(f"perception.trocar = {self.trocar!r}: allowed {list(TROCAR_MODES)}")
        if not 0.0 < self.probe_span_deg <= 10.0:
            raise ClosedLoopConfigError(f"perception.probe_span_deg = {self.probe_span_deg}: allowed (0, 10] deg")
        return self


# --------------------------------------------------------------------------- one episode


@dataclass(frozen=True)
class StepRecord:
    """One frame of a recorded episode: the pose and tip (truth, for plots), what the controller saw and did."""

    step: int
    joints: tuple[float, float, float]
    tip: tuple[float, float, float]
    clearance: float
    obs: object
    command: Command
    esp: tuple[float, float] | None


@dataclass
class EpisodeResult:
    """An episode's outcome and metrics (docs/ARCHITECTURE.md, Metrics); ``trajectory`` only when recorded."""

    episode: int
    scene: Scene
    outcome: str
    reason: str
    steps: int
    metrics: dict
    tip: tuple[float, float, float]
    extra: dict
    trajectory: list[StepRecord] | None = None
    memory: object = None  # the controller's last memory (not written out)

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


def env_marks(obs: dict, trocar=None) -> HandMarks:
    """The hand marks of an environment observation (``trocar``: an estimate that replaces the marked one)."""
    m = obs["marks"]
    return HandMarks(m["target"], m["target_shadow"], m["light_tip"], m["trocar"] if trocar is None else trocar,
                     m.get("light_trocar"))


def action_of(cmd: Command, light_probe: bool = True) -> np.ndarray:
    """The environment action of a command: (d_r_mm, d_azimuth_deg, d_polar_deg[, the light probe's three])."""
    a = [cmd.d_r_mm, cmd.d_azimuth_deg, cmd.d_polar_deg]
    if light_probe:
        a += list(cmd.light) if cmd.light is not None else [0.0, 0.0, 0.0]
    return np.array(a, dtype=np.float64)


class _Eyes:
    """The runner's view through perception: each environment observation → an Observation."""

    def __init__(self, env: EyeEnv, perception, labels: bool):
        self.env, self.perception, self.labels = env, perception, labels
        self.trocar = None  # an estimated trocar (px), replacing the marked one

    def __call__(self, obs_env: dict) -> Observation:
        joints = tuple(float(q) for q in obs_env["joints"])
        kw = {"labels": self.env.truth_labels()} if self.labels else {}
        obs = self.perception.observe(obs_env.get("frame"), joints, env_marks(obs_env, self.trocar), **kw)
        return replace(obs, light_joints=tuple(float(q) for q in obs_env["light_joints"]))


def _seen(eyes: _Eyes, obs_env: dict) -> tuple[Observation | None, str | None]:
    """(the Observation, None), or (None, why) when the perception raised on this frame."""
    try:
        return eyes(obs_env), None
    except Exception as e:  # any failure of a perception (a real one may raise anything): the episode is lost
        return None, f"perception failed: {type(e).__name__}: {e}"


def _probe_trocar(env: EyeEnv, eyes: _Eyes, obs_env: dict, span_deg: float):
    """Turn the cannula ±``span_deg`` in azimuth (ΔH = 0.5° steps), collect its image lines and fit the trocar.

    Returns (estimate px or None, steps, the last environment observation, why it failed or None)."""
    pts, dirs = [], []
    steps = probe_offsets(span_deg, 0.5)
    for i in range(len(steps) + 1):
        if i < len(steps):  # (the last step returns to the start azimuth, already sampled)
            o = eyes(obs_env)
            if o.cannula_visible:
                pts.append((float(o.tip[0]), float(o.tip[1])))
                dirs.append((float(o.tip_dir[0]), float(o.tip_dir[1])))
        if i == len(steps):
            break
        obs_env, _, terminated, _, _ = env.step(action_of(Command(d_azimuth_deg=steps[i], phase="probe")))
        if terminated:
            return None, i + 1, obs_env, None
    try:
        P, D = unique_lines(pts, dirs)
        return fit_trocar(P, D), len(steps), obs_env, None
    except TrocarEstimateError as e:
        return None, len(steps), obs_env, f"trocar estimate failed: {e}"


def run_episode(env: EyeEnv, controller, perception, options: EpisodeOptions | None = None, *, episode: int = 0,
                seed: int = 0, scene: Scene | None = None, benchmark: bool = False) -> EpisodeResult:
    """Run one episode to an outcome: success (arrival declared), stuck (``max_steps`` moves spent), contact
    (tip clearance ≤ 0 at any step: the episode stops there), lost (the controller gave up).

    Episode ``episode`` of ``seed`` (its scene, or ``scene``; its run noise from ``run_rng(seed, episode)``)."""
    opt = (options or EpisodeOptions()).validate()
    env = env.unwrapped
    if getattr(perception, "privileged", False):
        perception.bind(env)
    obs_env, info = env.reset(seed=seed, options={"scene": scene, "episode": episode, "benchmark": benchmark})
    seed = info["seed"]
    task = info["task"]
    truth0 = env.truth()
    perc_rng = run_rng(seed, episode)
    perception.reset(task, env.marks, perc_rng)
    eyes = _Eyes(env, perception, labels=getattr(perception, "masks", "net") == "truth")
    extra = {"probe_steps": 0, "trocar_err_px": "", "h_flips": 0, "safety_steps": 0, "clamped_steps": 0,
             **{c: 0 for c in _PHASE_COLUMNS.values()}}
    outcome = info.get("outcome") or ""
    reason = info.get("reason") or ""
    steps = 0
    traj: list[StepRecord] | None = [] if opt.record else None
    if not outcome and opt.trocar == "estimated":
        est, n_probe, obs_env, why = _probe_trocar(env, eyes, obs_env, opt.probe_span_deg)
        extra["probe_steps"] = n_probe
        if env.done:
            outcome, reason = "contact", "tip touched the retina while probing the trocar"
        elif est is None:
            outcome, reason = "lost", why
        else:
            eyes.trocar = est
            true = g.project(truth0.camera, np.asarray(truth0.rcm))
            extra["trocar_err_px"] = float(math.hypot(est[0] - true[0], est[1] - true[1]))
    mem = cmd = obs = None
    if not outcome:
        obs, why = _seen(eyes, obs_env)
        if why:
            outcome, reason = "lost", why
    if not outcome:
        mem = controller.init_memory(task)
        counts = dict.fromkeys(_PHASE_COLUMNS, 0)
        k = light_frames = 0
        light_budget = opt.max_steps  # light-only frames (the light probe's walks) besides the cannula's budget
        while True:
            cmd, mem = controller.decide(obs, mem)
            if traj is not None:
                here = env.truth()
                tip = tuple(float(v) for v in here.tip)
                traj.append(StepRecord(k, tuple(float(q) for q in obs_env["joints"]), tip,
                                       tip_clearance_f(*tip, here.eye_radius), obs, cmd, getattr(mem, "esp", None)))
            if cmd.arrive:
                outcome, steps = "success", k
                break
            if cmd.abort:
                outcome, reason, steps = "lost", cmd.abort, k
                break
            light_only = cmd.light is not None and not cmd.is_motion
            if not light_only and k == opt.max_steps:
                outcome, reason, steps = "stuck", f"step budget of {opt.max_steps} spent", k
                break
            if light_only and light_frames == light_budget:
                outcome, reason, steps = "stuck", f"light-probe budget of {light_budget} frames spent", k
                break
            if cmd.phase in counts:
                counts[cmd.phase] += 1
            marks_before = obs_env["marks"]["light_tip"]
            obs_env, _, terminated, _, info = env.step(action_of(cmd, env.cfg.light_probe))
            if terminated and info["outcome"] == "contact":
                outcome, reason, steps = "contact", f"tip clearance ≤ 0 after step {k + 1} ({cmd.label()})", k + 1
                break
            if light_only:
                light_frames += 1
            else:
                k += 1
            if not np.array_equal(marks_before, obs_env["marks"]["light_tip"]):
                perception.reset(task, env.marks, perc_rng)  # the light moved: the marks were taken again
            obs, why = _seen(eyes, obs_env)
            if why:  # a perception that fails ends the episode where it is: no motion on a frame not seen
                outcome, reason, steps = "lost", why, k
                break
        for ph, col in _PHASE_COLUMNS.items():
            extra[col] = counts[ph]
        extra["final_phase"] = cmd.phase
        extra["h_flips"] = getattr(mem, "h_flips", "")
        extra["safety_steps"] = getattr(mem, "safety_steps", "")
        for col, attr in (("light_moves", "light_moves"), ("light_steps", "light_steps"),
                          ("gate_rejections", "rejections")):
            extra[col] = getattr(mem, attr, "")
    end = (env.end_info() if env.done else env.declare(outcome, reason))["episode"]
    extra["clamped_steps"] = end["clamped_steps"]
    extra.update(_image_gaps(obs, mem))
    scene_now = replace(env.truth(), pose=truth0.pose)  # (the light may have moved)
    return EpisodeResult(episode, scene_now, outcome, reason, steps, end["metrics"], end["tip"], extra, traj, mem)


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


# --------------------------------------------------------------------------- building from config


def _plain(node) -> dict:
    return OmegaConf.to_container(node, resolve=True) if isinstance(node, DictConfig) else dict(node or {})


def split_task(perception_cfg: Mapping) -> tuple[dict, dict]:
    """(the perception's own config, the runner's task options :data:`TASK_KEYS`) from a perception config."""
    d = dict(perception_cfg or {})
    return d, {k: d.pop(k) for k in TASK_KEYS if k in d}


def build_perception(perception_cfg):
    """``hydra.utils.instantiate(cfg.perception)`` without the runner's task keys, wrapped in
    :class:`~eyels.perception.noisy.NoisyPerception` when a noise key (configs/noise/) is non-zero."""
    perception_cfg, _ = split_task(_plain(perception_cfg))
    perception_cfg, noise = split_noise(perception_cfg)
    return wrap_from_config(instantiate(perception_cfg, _convert_="all"), noise)


def build_env(payload: dict) -> EyeEnv:
    """The environment of a run: frames rendered unless the perception is the (privileged) oracle."""
    _, task = split_task(payload["perception"])
    oracle = str(payload["perception"].get("_target_", "")).endswith("OraclePerception")
    return EyeEnv(env_config_from(payload["scene"], payload.get("render"), payload.get("robot"),
                                  payload.get("disturb"), max_steps=None,
                                  mark_error_px=float(task.get("mark_error_px", 0.0)), frames=not oracle,
                                  light_probe=True, success_radius_mm=0.0))


def episode_options(payload: dict, record: bool = False) -> EpisodeOptions:
    _, task = split_task(payload["perception"])
    return EpisodeOptions(int(payload["max_steps"]), str(task.get("trocar", "given")),
                          float(task.get("probe_span_deg", 1.0)), record).validate()


def _scene_for(payload: dict, k: int) -> tuple[Scene, int]:
    rec = payload.get("scenes", {}).get(k)
    if rec is not None:
        return Scene.from_dict(rec["scene"]), int(rec.get("seed", payload["seed"]))
    return sample_scene(episode_rng(payload["seed"], k), scene_config_from(payload["scene"])), payload["seed"]


class _Worker:
    """One process's environment, controller and perception, rebuilt from the payload."""

    def __init__(self, payload: dict):
        self.payload = payload
        self.env = build_env(payload)
        self.controller = make_controller(payload["controller"])
        self.perception = build_perception(payload["perception"])

    def run(self, k: int, record: bool = False) -> EpisodeResult:
        scene, seed = _scene_for(self.payload, k)
        return run_episode(self.env, self.controller, self.perception, episode_options(self.payload, record),
                           episode=k, seed=seed, scene=scene)


def _run_chunk(payload: dict, indices: list[int]) -> list[tuple[dict, dict]]:
    """Worker: run episodes ``indices``; returns (results row, scene record) pairs."""
    w = _Worker(payload)
    out = []
    for k in indices:
        scene, seed = _scene_for(payload, k)
        out.append((w.run(k).row(), {"episode": k, "seed": seed, "scene": scene.to_dict()}))
    return out


def _run_chunk_in_worker(payload: dict, indices: list[int]) -> list[tuple[dict, dict]]:
    exit_with_parent()
    return _run_chunk(payload, indices)


def rerun_episode(payload: dict, k: int, record: bool = True) -> EpisodeResult:
    """Rerun episode ``k`` of a run (same scene, same noise) in this process, optionally recorded."""
    return _Worker(payload).run(k, record)


def run_episodes(payload: dict, indices: list[int], n_jobs: int = 1, chunk_size: int = 16,
                 progress: bool = True, store=None, done: Mapping | None = None) -> tuple[list[dict], list[dict]]:
    """Run the given episodes over ``n_jobs`` processes; rows and scene records sorted by episode.

    ``done``: episode → (row, scene record) already finished (``EpisodeStore.load()``): taken as they are, not
    run again. ``store`` (an :class:`eyels.resume.EpisodeStore`): every finished chunk is written there at
    once, so a killed run resumes where it stopped.
    """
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
        par = Parallel(n_jobs=n_jobs, backend="loky", return_as="generator_unordered")
        for res in par(delayed(_run_chunk_in_worker)(payload, c) for c in chunks):
            finished(res)
    bar.close()
    pairs.sort(key=lambda p: p[0]["episode"])
    return [p[0] for p in pairs], [p[1] for p in pairs]


#: the closed loop's config groups and settings at the top level (``hydra`` is Hydra's own)
ROOT_KEYS = frozenset({"out_dir", "scene", "render", "robot", "disturb", "controller", "perception", "eval", "hydra"})


def make_payload(cfg) -> tuple[dict, EvalConfig]:
    """The picklable description of a run that every worker rebuilds its components from."""
    if set(cfg) - ROOT_KEYS:
        raise ClosedLoopConfigError(f"unknown top-level config key(s) {sorted(set(cfg) - ROOT_KEYS)}; allowed: "
                                    f"{sorted(ROOT_KEYS)} (a setting belongs to its group, e.g. eval.seed=3)")
    ev = eval_config_from(_plain(cfg["eval"]))
    payload = {
        "seed": ev.seed, "max_steps": ev.max_steps, "scene": _plain(cfg["scene"]),
        "controller": _plain(cfg["controller"]), "perception": _plain(cfg["perception"]),
        "render": _plain(cfg.get("render")), "robot": _plain(cfg.get("robot")), "disturb": _plain(cfg.get("disturb")),
    }
    # controller.robust.temporal.smooth: auto → the keypoint filter unless the perception's keypoints are exact
    p = payload["perception"]
    exact = str(p.get("_target_", "")).endswith("OraclePerception") and not noise_on(p)
    payload["controller"] = resolve_smooth(payload["controller"], exact)
    # fail early, in this process, on a bad component config
    scene_config_from(payload["scene"])
    make_controller(payload["controller"])
    build_perception(payload["perception"])
    robot_config_from(payload["robot"])
    build_env(payload)
    episode_options(payload)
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


@dataclass
class RunResult:
    """What :func:`run_config` returns: the summary (summary.json), the rows and scene records, the payload."""

    summary: dict
    rows: list[dict]
    scenes: list[dict]
    payload: dict
    eval: EvalConfig = field(default_factory=EvalConfig)


def run_config(cfg, out_dir: str | Path | None = None, prepared: tuple[dict, EvalConfig] | None = None) -> RunResult:
    """Run the episodes described by ``cfg`` (resuming from ``out_dir``'s store); nothing else is written.
    ``prepared``: ``make_payload(cfg)`` when the caller already built (and so checked) it."""
    payload, ev = prepared if prepared is not None else make_payload(cfg)
    indices = episode_indices(ev, payload)
    store = EpisodeStore(out_dir, payload) if out_dir is not None and ev.resume else None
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
        "scene": payload["scene"], "render": payload.get("render"), "disturb": payload.get("disturb"),
    })
    return RunResult(summary, rows, scenes, payload, ev)


__all__ = ["ClosedLoopConfigError", "EpisodeOptions", "EpisodeResult", "EvalConfig", "RESULT_COLUMNS", "RunResult",
           "StepRecord", "action_of", "build_env", "build_perception", "env_marks", "eval_config_from",
           "make_payload", "rerun_episode", "run_config", "run_episode", "run_episodes", "run_scene"]


def run_scene(scene: Scene, controller, perception, *, max_steps: int = 1500, seed: int = 0, episode: int = 0,
              robot: Mapping | None = None, render: Mapping | None = None, mark_error_px: float = 0.0,
              trocar: str = "given", probe_span_deg: float = 1.0, record: bool = False) -> EpisodeResult:
    """One episode of ``scene`` in an environment built for it (frames rendered unless the perception is
    privileged): for tests, notebooks and studies."""
    frames = not getattr(perception, "privileged", False)
    env = EyeEnv(env_config_from(replace(scene_config_from({}), image_size=int(scene.camera.size)), render, robot,
                                 max_steps=None, mark_error_px=mark_error_px, frames=frames, light_probe=True,
                                 success_radius_mm=0.0))
    return run_episode(env, controller, perception, EpisodeOptions(max_steps, trocar, probe_span_deg, record),
                       episode=episode, seed=seed, scene=scene)
