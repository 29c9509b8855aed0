"""``EyeLS/Landing-v0``: the simulated eye as a Gymnasium environment — the boundary no 3-D truth crosses.

One episode: a random scene (paper Table II targets) or a given one; the cannula pivots about its trocar and
the light probe about its own. Each step moves the instruments and returns what a microscope and the robots
give: the frame, both instruments' joint readings and the surgeon's hand marks.

Observation (``gymnasium.spaces.Dict``):

- ``frame``: the microscope frame, uint8 H×W×3 (absent with ``EnvConfig.frames=False``, for oracle runs);
- ``joints``: the cannula's joint readings (r mm, azimuth °, polar °) about its trocar;
- ``light_joints``: the light probe's joint readings (r mm, azimuth °, polar °) about its trocar;
- ``marks``: the hand marks, px (col, row): ``target``, ``target_shadow``, ``light_tip``, ``trocar``. Taken at reset
  (with ``mark_error_px`` of Gaussian error) and taken again when the light probe moves.

Action: a bounded ``Box`` (d_r_mm, d_azimuth_deg, d_polar_deg) of the cannula; with ``EnvConfig.light_probe=True`` a
``Box`` of six, the last three (d_r_mm, d_azimuth_deg, d_polar_deg) commanding the light probe, a second instrument
with its own joints. Actions outside the box are clipped (``info["clipped"]``).

Reward: the step's progress towards the goal (mm of 3-D tip–goal distance gained; the goal is the target, or
``standoff_mm`` above a retinal one), minus ``contact_penalty`` at a contact, plus ``success_bonus`` at success.
``terminated`` on contact (tip clearance ≤ 0) or success (the tip within ``success_radius_mm`` of the goal; 0: only
a declared arrival, :meth:`EyeEnv.declare`); ``truncated`` once ``max_steps`` steps are spent. At the end ``info``
carries ``outcome``, ``reason`` and ``episode`` (the metrics of docs/ARCHITECTURE.md, for scoring; never for a controller).

``info`` at reset carries the :class:`~eyels.contracts.TaskSpec`: the target's kind as the surgeon states it, and the
view. :meth:`EyeEnv.truth` is the privileged door to the 3-D scene, for the oracle perception and for scoring only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from eyels import geometry as g
from eyels.contracts import HandMarks, TargetKind, TaskSpec, View
from eyels.render import Renderer, RenderConfig, render_config_from
from eyels.scene import (BENCHMARK_SEED, LightProbe, Scene, SceneConfig, episode_rng, run_rng, sample_scene,
                         scene_config_from)
from eyels.sim.disturb import (FRAME_FAULTS, DisturbConfig, EpisodeDisturbance, corrupt, disturb_config_from, draw,
                               eye_shift_mm, shift_image)
from eyels.sim.light_probe import aim_point, light_joints, moved_light
from eyels.sim.marks import hand_marks
from eyels.sim.robot import RobotConfig, SimRobot, robot_config_from
from eyels.sim.scoring import final_metrics, shaft_clearance_f, tip_clearance_f

OUTCOMES = ("success", "stuck", "contact", "lost")
#: the hand marks of an observation
MARKS = ("target", "target_shadow", "light_tip", "trocar", "light_trocar")
#: per-step action bounds: (d_r_mm, d_azimuth_deg, d_polar_deg), for either instrument
ACTION_BOUND = np.array([2.0, 15.0, 15.0])


class EnvConfigError(ValueError):
    """An environment setting out of range."""


@dataclass(frozen=True)
class EnvConfig:
    """The environment's settings. mm, degrees, px of the actual frame."""

    scene: SceneConfig = field(default_factory=SceneConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    disturb: DisturbConfig = field(default_factory=DisturbConfig)  # eye motion, light drift, corrupted frames
    max_steps: int | None = 1500  # truncation after this many steps (None: never; the closed loop keeps its own)
    mark_error_px: float = 0.0  # Gaussian error of every hand mark (px of the frame; a retinal target is one mark)
    light_margin_mm: float = 1.0  # the light probe's tip stays this far inside the eye (a step beyond is refused)
    frames: bool = True  # render the frame into the observation (False: oracle runs skip the renderer)
    light_probe: bool = False  # six action entries: the last three command the light probe's joints
    success_radius_mm: float = 0.05  # success: the tip this close to the goal (0: only a declared arrival)
    standoff_mm: float = 0.10  # a retinal target's goal lies this far above it
    contact_penalty: float = 10.0
    success_bonus: float = 1.0

    def validate(self) -> "EnvConfig":
        def chk(cond, name, value, allowed):
            if not cond:
                raise EnvConfigError(f"env.{name} = {value!r} is out of range: {allowed}")

        chk(self.max_steps is None or (isinstance(self.max_steps, int) and 1 <= self.max_steps <= 10**6),
            "max_steps", self.max_steps, "an integer in [1, 1e6], or None")
        chk(math.isfinite(self.mark_error_px) and 0.0 <= self.mark_error_px <= 50.0, "mark_error_px",
            self.mark_error_px, "[0, 50] px")
        chk(math.isfinite(self.success_radius_mm) and 0.0 <= self.success_radius_mm <= 24.0, "success_radius_mm",
            self.success_radius_mm, "[0, 24] mm")
        chk(math.isfinite(self.standoff_mm) and 0.0 <= self.standoff_mm <= 2.0, "standoff_mm", self.standoff_mm,
            "[0, 2] mm")
        for k in ("contact_penalty", "success_bonus"):
            v = getattr(self, k)
            chk(math.isfinite(v) and 0.0 <= v <= 1e6, k, v, "[0, 1e6]")
        return self


def env_config_from(scene=None, render=None, robot=None, disturb=None, **kw) -> EnvConfig:
    """:class:`EnvConfig` from mappings (e.g. Hydra's ``cfg.scene``, ``cfg.render``, ``cfg.robot``, ``cfg.disturb``)
    and settings."""
    return EnvConfig(scene=scene if isinstance(scene, SceneConfig) else scene_config_from(scene or {}),
                     render=render_config_from(render), robot=robot if isinstance(robot, RobotConfig)
                     else robot_config_from(robot), disturb=disturb_config_from(disturb), **kw).validate()


def _pose_tuple(p: g.Pose) -> tuple[float, float, float]:
    return p.r_mm, p.azimuth_deg, p.polar_deg


def _joint_box() -> spaces.Box:
    """Joint readings (r mm, azimuth deg, polar deg): r within the eye's diameter, two turns of azimuth."""
    return spaces.Box(np.array([0.0, -720.0, -90.0]), np.array([30.0, 720.0, 90.0]), dtype=np.float64)


def _px_box(n: int) -> spaces.Box:
    """A hand mark (col, row) px of an ``n``-px frame; marks may lie outside the frame."""
    return spaces.Box(-4.0 * n, 5.0 * n, (2,), np.float64)


class EyeEnv(gym.Env):
    """The simulated eye, microscope and two RCM instruments (see the module doc)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 8}

    def __init__(self, config: EnvConfig | None = None, render_mode: str | None = None, **settings):
        cfg = config if config is not None else EnvConfig()
        if settings:  # gymnasium.make("EyeLS/Landing-v0", light_probe=True, scene={"image_size": 256}, ...)
            sub = {k: settings.pop(k) for k in ("scene", "render", "robot", "disturb") if k in settings}
            parts = env_config_from(sub.get("scene", cfg.scene), sub.get("render", cfg.render),
                                    sub.get("robot", cfg.robot), sub.get("disturb", cfg.disturb))
            cfg = replace(cfg, scene=parts.scene, render=parts.render, robot=parts.robot, disturb=parts.disturb,
                          **settings)
        self.cfg = cfg.validate()
        if render_mode not in (None, "rgb_array"):
            raise EnvConfigError(f"render_mode = {render_mode!r}: allowed None or 'rgb_array'")
        self.render_mode = render_mode
        self.cfg.scene.validate()
        n = int(self.cfg.scene.image_size)
        obs = {"joints": _joint_box(), "light_joints": _joint_box(),
               "marks": spaces.Dict({k: _px_box(n) for k in MARKS})}
        if self.cfg.frames:
            obs["frame"] = spaces.Box(0, 255, (n, n, 3), np.uint8)
        self.observation_space = spaces.Dict(obs)
        bound = np.tile(ACTION_BOUND, 2 if self.cfg.light_probe else 1)
        self.action_space = spaces.Box(-bound, bound, dtype=np.float64)
        self._bound = bound.tolist()
        self._renderer: Renderer | None = None
        self._base_seed = 0
        self._episode = -1
        self._scene: Scene | None = None
        self._frame = None
        self._last_image = None
        self._dist = EpisodeDisturbance()
        self._drng = None
        self._done = True

    # ------------------------------------------------------------------ episode
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start episode ``options["episode"]`` (default: the next one) of ``seed`` (default: the last one).

        ``options["scene"]`` (a :class:`~eyels.scene.Scene` or its dict) replaces the random scene;
        ``options["benchmark"]`` draws from the 1926-target benchmark set (seed 1926). The run's noise (robot,
        frames, marks) comes from ``run_rng(seed, episode)``, so an episode reruns alone.
        """
        super().reset(seed=seed)
        opts = dict(options or {})
        unknown = sorted(set(opts) - {"scene", "episode", "benchmark"})
        if unknown:
            raise EnvConfigError(f"reset options {unknown}: allowed 'scene', 'episode', 'benchmark'")
        if seed is not None:
            self._base_seed = int(seed)
            self._episode = -1
        k = int(opts["episode"]) if opts.get("episode") is not None else self._episode + 1
        if k < 0:
            raise EnvConfigError(f"reset: options['episode'] = {k}: must be ≥ 0")
        self._episode = k
        base = BENCHMARK_SEED if opts.get("benchmark") else self._base_seed
        scene = opts.get("scene")
        if scene is None:
            scene = sample_scene(episode_rng(base, k), self.cfg.scene)
        elif isinstance(scene, dict):
            scene = Scene.from_dict(scene)
        elif isinstance(scene, Scene):
            scene = scene.validated()
        else:
            raise EnvConfigError(f"reset: options['scene'] must be a Scene or its dict, got {type(scene).__name__}")
        if scene.camera.size != self.cfg.scene.image_size and self.cfg.frames:
            raise EnvConfigError(f"reset: the scene's frame is {scene.camera.size} px but the env's observation space "
                                 f"is {self.cfg.scene.image_size} px (scene.image_size)")
        self._rng = run_rng(base, k)
        self._scene = scene
        if self.cfg.disturb.active:  # (its own stream: the run's noise is the same with it on or off)
            self._drng = np.random.default_rng([int(base), int(k), 0xD157])
            self._dist = draw(self.cfg.disturb, self._drng)
        self._last_image = None
        self._robot = SimRobot.from_config(self.cfg.robot, scene.rcm, scene.pose, self._rng)
        self._steps = 0
        self._set_marks()
        t = scene.target.xyz
        self._goal = (t[0], t[1], t[2] + (self.cfg.standoff_mm if scene.target.kind == "retinal" else 0.0))
        self._steps = 0
        self._min_cl = math.inf
        self._min_shaft = math.inf
        self._done = False
        self._outcome = self._reason = None
        self._light_steps = 0
        self._d_goal = self._goal_distance()
        cam = scene.camera
        view = View(int(cam.size), (float(cam.center), float(cam.center)),
                    float(g.fov_radius_px(cam, scene.visible_radius, scene.eye_radius)))
        self._task = TaskSpec(TargetKind(scene.target.kind), view,
                              tuple(float(a - b) for a, b in zip(scene.light.trocar, scene.rcm)))
        info = {"task": self._task, "episode_index": k, "seed": base}
        if self._contact():
            self._finish("contact", "tip touches the retina at the start")
            info.update(self._end_info())
        return self._observe(), info

    def step(self, action):
        if self._scene is None:
            raise gym.error.ResetNeeded("EyeEnv.step before reset")
        if self._done:
            raise gym.error.ResetNeeded(f"EyeEnv.step after the episode ended ({self._outcome}): call reset")
        a = np.asarray(action, dtype=np.float64).reshape(-1).tolist()
        if len(a) != self.action_space.shape[0]:
            raise ValueError(f"EyeEnv.step: action of {len(a)} entries; expected {self.action_space.shape[0]}")
        if not all(math.isfinite(v) for v in a):
            raise ValueError(f"EyeEnv.step: a non-finite action {a}")
        b = self._bound
        clipped = [min(max(v, -h), h) for v, h in zip(a, b)]
        info = {"clipped": clipped != a}
        dr, daz, dpol = clipped[:3]
        self._robot.move_joints(dr, dpol, daz)
        if self.cfg.light_probe and any(v != 0.0 for v in clipped[3:]):
            info["light_refused"] = not self.move_light(*clipped[3:])
        self._steps += 1
        if self.cfg.disturb.active:
            self._disturb_light()
        d_goal = self._goal_distance()
        reward = self._d_goal - d_goal
        self._d_goal = d_goal
        terminated = truncated = False
        if self._contact():
            self._finish("contact", "tip clearance ≤ 0")
            reward -= self.cfg.contact_penalty
            terminated = True
        elif 0.0 < self.cfg.success_radius_mm and d_goal <= self.cfg.success_radius_mm:
            self._finish("success", f"tip within {self.cfg.success_radius_mm} mm of the goal")
            reward += self.cfg.success_bonus
            terminated = True
        elif self.cfg.max_steps is not None and self._steps >= self.cfg.max_steps:
            self._finish("stuck", f"step budget of {self.cfg.max_steps} spent")
            truncated = True
        if self._done:
            info.update(self._end_info())
        return self._observe(), float(reward), terminated, truncated, info

    def declare(self, outcome: str, reason: str = "") -> dict:
        """End the episode on a controller's verdict (``success``: arrival declared; ``lost``: gave up; ``stuck``:
        the caller's step budget spent); returns the end ``info`` (outcome, reason, metrics)."""
        if outcome not in ("success", "lost", "stuck"):
            raise ValueError(f"EyeEnv.declare: outcome {outcome!r}; allowed 'success', 'lost', 'stuck'")
        if self._scene is None:
            raise gym.error.ResetNeeded("EyeEnv.declare before reset")
        if not self._done:
            self._finish(outcome, reason)
        return self._end_info()

    @property
    def done(self) -> bool:
        """Has the episode ended (then :meth:`end_info` tells how)?"""
        return self._done

    def end_info(self) -> dict:
        """The ended episode's ``info``: outcome, reason and ``episode`` (the metrics of docs/ARCHITECTURE.md, for scoring)."""
        if not self._done:
            raise RuntimeError("EyeEnv.end_info: the episode has not ended")
        return self._end_info()

    def refresh(self) -> dict:
        """A new frame of the same instant (nothing moves; the sensor's noise is drawn again)."""
        return self._observe()

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._frame is None:
            self._frame = self._render_frame()
        return self._frame.image

    # ------------------------------------------------------------------ the light probe
    def move_light(self, d_r_mm: float = 0.0, d_azimuth_deg: float = 0.0, d_polar_deg: float = 0.0) -> bool:
        """Step the light probe's joints about its trocar, its beam re-aimed at the same retina point, and take the
        marks again. A step that would bring its tip within ``light_margin_mm`` of the eye wall is refused (False):
        the light stays."""
        self._light_steps += 1
        new = self._stepped_light(d_r_mm, d_azimuth_deg, d_polar_deg)
        if new is None:
            return False
        self.set_light(new)
        return True

    def _stepped_light(self, d_r_mm: float, d_azimuth_deg: float, d_polar_deg: float) -> LightProbe | None:
        """The light probe after a joint step (its beam re-aimed at the same retina point); None if the step would
        bring its tip within ``light_margin_mm`` of the eye wall."""
        sc = self._scene
        pose = g.step_pose(light_joints(sc.light), d_r_mm, d_polar_deg, d_azimuth_deg)
        new = moved_light(sc.light, pose, aim_point(sc.light, sc.eye_radius))
        if float(np.linalg.norm(new.position)) > sc.eye_radius - self.cfg.light_margin_mm or pose.r_mm <= 0.0:
            return None
        return new

    def _disturb_light(self) -> None:
        """The light probe's unseen drift this step, and its one move by an assistant (readings and marks follow)."""
        d, ep = self.cfg.disturb, self._dist
        if d.light_drift_deg > 0.0:
            new = self._stepped_light(0.0, d.light_drift_deg * ep.light_dir[0], d.light_drift_deg * ep.light_dir[1])
            if new is not None:
                self._scene = replace(self._scene, light=new).validated()  # (marks and readings stale: unseen)
        if d.light_jump_deg > 0.0 and self._steps == ep.jump_step:  # (not the controller's move: not counted)
            a, p = d.light_jump_deg * ep.light_dir[0], d.light_jump_deg * ep.light_dir[1]
            new = self._stepped_light(0.0, a, p) or self._stepped_light(0.0, -a, -p)
            if new is not None:
                self.set_light(new)

    @property
    def eye_shift_px(self) -> tuple[float, float]:
        """The image shift (px, col and row) of the eye's motion now; (0, 0) without eye motion."""
        d = self.cfg.disturb
        if self._scene is None or (d.eye_amp_mm <= 0.0 and d.eye_jump_mm <= 0.0):
            return (0.0, 0.0)
        x, y = eye_shift_mm(d, self._dist, self._steps)
        cam = self._scene.camera
        k = float(cam.focal_px) / float(cam.z_mm)
        return (k * x, -k * y)

    def set_light(self, light: LightProbe) -> None:
        """Place the light probe (privileged: the light-placement oracle) and take the marks again."""
        self._scene = replace(self._scene, light=light).validated()
        self._set_marks()

    # ------------------------------------------------------------------ privileged
    def truth(self) -> Scene:
        """The scene at the cannula's current pose (privileged: the oracle perception and scoring only)."""
        here = object.__new__(Scene)  # (a dataclass copy without re-running __init__: once per frame for the oracle)
        here.__dict__.update(self._scene.__dict__)
        here.__dict__["pose"] = self._robot.pose
        return here

    def truth_labels(self) -> np.ndarray:
        """The current frame's exact label mask (privileged: the ``masks=truth`` ablation)."""
        if self._frame is None:
            self._frame = self._render_frame()
        return self._frame.mask

    @property
    def marks(self) -> HandMarks:
        return self._marks

    @property
    def task(self) -> TaskSpec:
        return self._task

    # ------------------------------------------------------------------ internals
    def _render_frame(self):
        if self._renderer is None:
            self._renderer = Renderer(self.cfg.render)
        frame = self._renderer.render(self.truth(), self._rng)
        dx, dy = self.eye_shift_px
        if dx or dy:
            frame = replace(frame, image=shift_image(frame.image, dx, dy), mask=shift_image(frame.mask, dx, dy, True))
        return frame

    def _observe(self) -> dict:
        self._frame = None
        m = self._marks
        obs = {"joints": np.array(self._robot.joints(), dtype=np.float64),
               "light_joints": self._light_joints.copy(),
               "marks": {k: getattr(m, k).copy() for k in MARKS}}
        if self.cfg.frames:
            self._frame = self._render_frame()
            img = self._frame.image.copy()
            if self.cfg.disturb.frame_fault_prob > 0.0 and self._drng.random() < self.cfg.disturb.frame_fault_prob:
                img = corrupt(img, FRAME_FAULTS[int(self._drng.integers(len(FRAME_FAULTS)))], self._last_image)
            self._last_image = self._frame.image
            obs["frame"] = img
        return obs

    def _set_marks(self) -> None:
        self._marks = hand_marks(self._scene, self._rng if self.cfg.mark_error_px > 0 else None,
                                 self.cfg.mark_error_px)
        dx, dy = self.eye_shift_px
        if dx or dy:  # marked on the frame as it is now: where the eye's motion has put the points
            m = self._marks
            self._marks = HandMarks(*(None if getattr(m, k) is None else getattr(m, k) + np.array([dx, dy])
                                      for k in MARKS))
        self._light_joints = np.array(_pose_tuple(light_joints(self._scene.light)), dtype=np.float64)

    def _goal_distance(self) -> float:
        t, q = self._robot.tip(), self._goal
        return math.sqrt((t[0] - q[0]) ** 2 + (t[1] - q[1]) ** 2 + (t[2] - q[2]) ** 2)

    def _contact(self) -> bool:
        tip = self._robot.tip()
        R = self._scene.eye_radius
        cl = tip_clearance_f(tip[0], tip[1], tip[2], R)
        self._min_cl = min(self._min_cl, cl)
        self._min_shaft = min(self._min_shaft, shaft_clearance_f(self._scene.rcm, tip, R))
        return cl <= 0.0

    def _finish(self, outcome: str, reason: str) -> None:
        self._done = True
        self._outcome, self._reason = outcome, reason

    def _end_info(self) -> dict:
        tip = self._robot.tip()
        m = final_metrics(tip, self._scene.target.xyz, self._scene.eye_radius)
        m["min_clearance"], m["min_shaft_clearance"] = self._min_cl, self._min_shaft
        return {"outcome": self._outcome, "reason": self._reason,
                "episode": {"steps": self._steps, "metrics": m, "tip": tip, "target": tuple(self._scene.target.xyz),
                            "kind": self._scene.target.kind, "clamped_steps": self._robot.clamped_steps,
                            "light_steps": self._light_steps}}
