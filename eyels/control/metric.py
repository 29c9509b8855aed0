"""``controller=metric``: the paper's theorem used directly — triangulate, then servo in millimetres.

Calibrated inputs (config, never the scene): the light-probe position ``light_xyz`` (plus a deliberate
calibration error ``light_error_mm`` along ``light_error_dir`` for the sweep), the camera (intrinsics
built from the frame size ``obs.size`` with :meth:`eyels.geometry.Camera.fitting` and the config's
``camera_z_mm`` / ``fov_fill``, the scene defaults) and the eye radius.

Per episode (first frame): the trocar's 3-D point is its hand-marked pixel back-projected onto the
sphere's near side; the target is triangulated from its pixel and its shadow's pixel
(:func:`eyels.geometry.triangulate`) — a retinal target is where its pixel's ray meets the retina.
Per frame: the tip is triangulated from the tip and shadow-tip pixels while the shadow shows
(``tip_source: triangulate``); while it does not, the last triangulation is carried forward with the
joint readings (forward kinematics about the estimated trocar plus the last triangulation's offset).
The offset (triangulated tip − forward kinematics) is constant for a rigid robot and a right calibration,
so a triangulation whose offset jumps by more than ``offset_gate_mm`` from the estimate is a perception
outlier (a shadow tip misplaced by the segmenter) and is rejected, unless ``offset_reacquire`` rejected
ones in a row agree. The first triangulation is always taken: the gate checks consistency along the
approach, not the calibration (a light error biases every triangulation alike, and the sweep shows it);
``offset_arm`` > 1 checks only after that many were taken, so a bad first one does not shut out good ones.
``offset_freeze_px`` > 0 takes no new triangulation while the shadow tip lies that close to the target shadow
(once ``offset_arm`` were taken), ``offset_rim_px`` > 0 none while it lies that close to the view's rim: where the
shadows merge, or the rim cuts the shadow's cap, a segmenter's shadow tip is biased (``experiment=metric_learned``).
``max_ray_gap_mm`` > 0 takes none whose two rays (the camera's through the tip, the light's through the shadow) miss
each other by more: the shadow pixel is then not this tip's shadow (a segmenter's dark blob elsewhere; exact
keypoints give 0), and their midpoint is no tip (it can lie mm off).
``arrive_check_px`` > 0 refuses an arrival (outcome ``lost``, with the reason) while the measured tip's image lies
farther than that from the goal's projection: a tip estimate the camera contradicts is no landing.
Because the tip is always known from the joints, a floating target's approach never needs the shadow in a
given frame (:meth:`MetricController.needs_shadow`): the robust wrapper does not hold it while the shadow hides.
``tip_source: kinematics`` uses forward kinematics alone (no light needed for the tip); ``auto``
triangulates for floating targets, whose own position comes from the light too (so a light
calibration error cancels, and the tip is triangulated with the same light), and uses kinematics for
retinal ones, whose position needs no light (the standoff then depends neither on the light calibration
nor on the shadow tip's pixel, which is least reliable where the shadow meets the tip). The step
dv = goal − tip (bounded) becomes joint steps through the analytic RCM Jacobian at the joint readings.
Retinal goals sit ``standoff_mm`` above the target along +z. The retina guard uses the known sphere.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, replace

import numpy as np

from eyels import geometry as g
from eyels.control import rcm
from eyels.control.base import ControlConfigError, check, config_from_mapping, scale_px
from eyels.contracts import Command, Observation, TaskSpec
from eyels.control.shield import Safety
from eyels.perception.observation import without_stub_shadow

TIP_SOURCES = ("triangulate", "kinematics", "auto")
TROCAR_SOURCES = ("mark", "tip")


@dataclass(frozen=True)
class MetricConfig:
    """``controller=metric`` settings: mm, px at 1024 px, frames."""

    light_xyz: tuple = (1.0, 5.5, -1.0)  # the calibrated light-probe position (mm)
    light_error_mm: float = 0.0  # calibration error added to light_xyz ...
    light_error_dir: tuple = (1.0, 0.0, 0.0)  # ... along this direction (normalised)
    camera_z_mm: float = 100.0  # camera intrinsics: Camera.fitting(obs.size, camera_z_mm, fov_fill)
    fov_fill: float = 0.95
    eye_radius_mm: float = g.EYE_RADIUS_MM
    tip_source: str = "auto"  # triangulate | kinematics | auto (retinal: kinematics, floating: triangulate)
    trocar_source: str = "tip"  # mark: the trocar's hand mark | tip: refitted each frame from the tip image and joints
    trocar_window: int = 15  # tip: the trocar is the median of the last this many frames' fits
    trocar_gate_px: float = 64.0  # tip: a fit whose image lies farther than this from the mark: not taken (px at 1024)
    standoff_mm: float = 0.10
    max_step_mm: float = 0.5
    descent_frac: float = 0.5  # descend at most this fraction of the estimated clearance margin per frame
    min_clearance_mm: float = 0.05
    tol_mm: float = 0.004  # arrival: |goal − tip estimate|
    offset_gain: float = 1.0  # weight of a new triangulation in the kinematics-offset estimate
    offset_window: int = 5  # ... which is the median of the last this many accepted triangulations' offsets
    offset_gate_mm: float = 0.15  # an offset jumping more than this from the estimate: rejected (0: off)
    offset_reacquire: int = 3  # ... unless this many rejected ones in a row agree within the gate
    offset_rim_px: float = 40.0  # shadow tip closer than this to the view's rim (px at 1024): no triangulation (0: off)
    offset_arm: int = 3  # the gate (and offset_freeze_px) act only after this many triangulations were taken
    offset_freeze_px: float = 60.0  # shadow tip closer than this to the target shadow (px at 1024): no new triangulation (0: off)
    max_ray_gap_mm: float = 0.5  # a triangulation whose camera and light rays miss each other by more: not taken (0: off)
    arrive_check_px: float = 40.0  # arrival refused (lost) with the tip's image farther than this from the goal's (px at 1024; 0: off)
    min_sin: float = 0.02  # triangulation conditioning threshold (sine of the ray angle)
    lost_patience: int = 5

    def validate(self) -> "MetricConfig":
        for k in ("light_xyz", "light_error_dir"):
            v = getattr(self, k)
            check(len(v) == 3 and all(math.isfinite(float(x)) for x in v), f"controller.{k}", v,
                  "three finite numbers (mm)")
        check(float(np.linalg.norm(self.light_xyz)) < self.eye_radius_mm, "controller.light_xyz", self.light_xyz,
              "inside the eye")
        check(0.0 <= self.light_error_mm <= 5.0, "controller.light_error_mm", self.light_error_mm, "[0, 5] mm")
        check(float(np.linalg.norm(self.light_error_dir)) > 0, "controller.light_error_dir", self.light_error_dir,
              "a non-zero vector")
        check(self.camera_z_mm > self.eye_radius_mm, "controller.camera_z_mm", self.camera_z_mm, "> eye radius")
        check(0.1 <= self.fov_fill <= 1.5, "controller.fov_fill", self.fov_fill, "[0.1, 1.5]")
        check(1.0 <= self.eye_radius_mm <= 30.0, "controller.eye_radius_mm", self.eye_radius_mm, "[1, 30] mm")
        check(self.tip_source in TIP_SOURCES, "controller.tip_source", self.tip_source, f"one of {TIP_SOURCES}")
        check(self.trocar_source in TROCAR_SOURCES, "controller.trocar_source", self.trocar_source,
              f"one of {TROCAR_SOURCES}")
        check(isinstance(self.trocar_window, int) and 1 <= self.trocar_window <= 1000, "controller.trocar_window",
              self.trocar_window, "an integer in [1, 1000] frames")
        check(0.0 < self.trocar_gate_px <= 1024.0, "controller.trocar_gate_px", self.trocar_gate_px,
              "(0, 1024] px at 1024")
        check(0.0 <= self.standoff_mm <= 2.0, "controller.standoff_mm", self.standoff_mm, "[0, 2] mm")
        check(0.01 <= self.max_step_mm <= 2.0, "controller.max_step_mm", self.max_step_mm, "[0.01, 2] mm")
        check(0.05 <= self.descent_frac <= 0.95, "controller.descent_frac", self.descent_frac, "[0.05, 0.95]")
        check(0.0 <= self.min_clearance_mm <= max(self.standoff_mm, 0.0), "controller.min_clearance_mm",
              self.min_clearance_mm, "[0, standoff_mm]")
        check(0.0 < self.tol_mm <= 0.5, "controller.tol_mm", self.tol_mm, "(0, 0.5] mm")
        check(0.0 < self.offset_gain <= 1.0, "controller.offset_gain", self.offset_gain, "(0, 1]")
        check(isinstance(self.offset_window, int) and 1 <= self.offset_window <= 100, "controller.offset_window",
              self.offset_window, "an integer in [1, 100] frames")
        check(0.0 <= self.offset_gate_mm <= 5.0, "controller.offset_gate_mm", self.offset_gate_mm, "[0, 5] mm (0: off)")
        check(isinstance(self.offset_reacquire, int) and 1 <= self.offset_reacquire <= 100,
              "controller.offset_reacquire", self.offset_reacquire, "an integer in [1, 100] frames")
        check(0.0 <= self.offset_rim_px <= 512.0, "controller.offset_rim_px", self.offset_rim_px,
              "[0, 512] px at 1024 (0: off)")
        check(isinstance(self.offset_arm, int) and 1 <= self.offset_arm <= 100, "controller.offset_arm",
              self.offset_arm, "an integer in [1, 100] triangulations")
        check(0.0 <= self.offset_freeze_px <= 1024.0, "controller.offset_freeze_px", self.offset_freeze_px,
              "[0, 1024] px at 1024 (0: off)")
        check(0.0 <= self.max_ray_gap_mm <= 10.0, "controller.max_ray_gap_mm", self.max_ray_gap_mm,
              "[0, 10] mm (0: off)")
        check(0.0 <= self.arrive_check_px <= 1024.0, "controller.arrive_check_px", self.arrive_check_px,
              "[0, 1024] px at 1024 (0: off)")
        check(0.0 < self.min_sin < 1.0, "controller.min_sin", self.min_sin, "(0, 1)")
        check(1 <= self.lost_patience <= 10_000, "controller.lost_patience", self.lost_patience, "[1, 10000] frames")
        return self

    @property
    def light(self) -> np.ndarray:
        d = np.asarray(self.light_error_dir, dtype=float)
        return np.asarray(self.light_xyz, dtype=float) + self.light_error_mm * d / np.linalg.norm(d)


class MetricPhase(str, enum.Enum):
    """The metric controller's phases: a step from a fresh triangulation (or the joints), one dead-reckoned from the
    last offset, one the sphere's guard cut; then a verdict."""

    START = "start"
    SERVO = "servo"
    DEAD_RECKON = "dead_reckon"
    GUARD = "guard"
    ARRIVE = "arrive"
    LOST = "lost"


_MOVING = frozenset({MetricPhase.SERVO, MetricPhase.DEAD_RECKON, MetricPhase.GUARD})
#: phase → the phases the next frame may be in (a verdict is final)
TRANSITIONS: dict[MetricPhase, frozenset[MetricPhase]] = {
    **{p: _MOVING | {MetricPhase.ARRIVE, MetricPhase.LOST} for p in (MetricPhase.START, *_MOVING)},
    MetricPhase.ARRIVE: frozenset({MetricPhase.ARRIVE}),
    MetricPhase.LOST: frozenset({MetricPhase.LOST}),
}


@dataclass(frozen=True)
class MetricMemory:
    """Per-episode constants (trocar, target, goal in mm, world frame) and the tip-offset estimate."""

    camera: g.Camera | None = None
    trocar: tuple | None = None
    trocar_mark: tuple | None = None  # the trocar's hand mark (px), the gate of the tip-image fits
    trocar_fits: tuple = ()  # the last ``trocar_window`` trocar fits (mm) from the tip's image and the joints
    target: tuple | None = None
    retinal: bool = False
    offset: tuple = (0.0, 0.0, 0.0)  # triangulated tip − forward kinematics (mm)
    triangulated: int = 0  # frames with a usable triangulation so far
    rejected: tuple = ()  # the offsets (mm) of the triangulations rejected by the gate since the last accepted one
    accepted: tuple = ()  # the offsets (mm) of the last ``offset_window`` accepted triangulations
    lost_frames: int = 0
    phase: MetricPhase = MetricPhase.START
    last_tip: tuple | None = field(default=None, compare=False)  # the tip estimate (mm) for overlays/tests


def near_sphere_point(camera: g.Camera, px, radius: float) -> np.ndarray:
    """The sphere point seen at pixel ``px`` on the sphere's near (camera-facing) side (mm); NaN if missed."""
    o, d = g.back_project(camera, np.asarray(px, dtype=float))
    t, _ = g.ray_sphere(o, d, radius)
    return o + float(t) * d


def episode_constants(cfg: MetricConfig, obs: Observation, retinal: bool) -> MetricMemory:
    """Camera, trocar and target (mm) from the hand marks and the calibration (``retinal``: the task's kind)."""
    cam = g.Camera.fitting(int(obs.size), cfg.camera_z_mm, cfg.fov_fill, radius=cfg.eye_radius_mm)
    trocar = near_sphere_point(cam, obs.trocar, cfg.eye_radius_mm)
    if retinal:
        target = g.pixel_to_retina(cam, np.asarray(obs.target, dtype=float), cfg.eye_radius_mm)
    else:
        target = g.triangulate(cam, obs.target, obs.target_shadow, cfg.light, cfg.eye_radius_mm, cfg.min_sin).point
    if not (np.all(np.isfinite(trocar)) and np.all(np.isfinite(target))):
        raise ControlConfigError("metric: the trocar or target pixel does not back-project into the eye "
                                 f"(trocar {trocar}, target {target}); check the camera config")
    return MetricMemory(camera=cam, trocar=tuple(trocar), trocar_mark=tuple(float(x) for x in obs.trocar),
                        target=tuple(target), retinal=retinal)


def trocar_from_tip(camera: g.Camera, tip_px, joints, radius: float) -> np.ndarray:
    """The trocar (mm) that puts the forward-kinematics tip on the camera ray through ``tip_px``: the near-side point
    of the sphere on that ray shifted back by the tip's offset from the trocar. NaN if the ray misses."""
    o, d = g.back_project(camera, np.asarray(tip_px, dtype=float))
    o = o - rcm.tip_offset(tuple(joints))
    t, _ = g.ray_sphere(o, d, radius)
    return o + float(t) * d


def refine_trocar(cfg: MetricConfig, obs: Observation, mem: MetricMemory) -> MetricMemory:
    """The trocar refitted from this frame's tip image (``trocar_source: tip``): a hand mark a pixel off moves the
    trocar's depth by mm where the sphere is steep (near the view's rim), and the retinal floor with it; the measured
    tip pixel and the joints locate it on the sphere each frame. A fit whose image strays more than
    ``trocar_gate_px`` from the mark (a misplaced tip) is not taken; the trocar is the median of the last fits."""
    if cfg.trocar_source != "tip" or not obs.cannula_visible or obs.tip is None:
        return mem
    T = trocar_from_tip(mem.camera, obs.tip, obs.joints, cfg.eye_radius_mm)
    if not np.all(np.isfinite(T)):
        return mem
    if float(np.linalg.norm(g.project(mem.camera, T) - np.asarray(mem.trocar_mark))) > \
            scale_px(cfg.trocar_gate_px, obs.size):
        return mem
    fits = (mem.trocar_fits + (tuple(T),))[-cfg.trocar_window:]
    return replace(mem, trocar_fits=fits, trocar=tuple(np.median(np.asarray(fits), axis=0)))


def uses_kinematics(cfg: MetricConfig, retinal: bool) -> bool:
    """Is the tip forward kinematics alone this episode (``kinematics``, or ``auto`` on a ``retinal`` target)?"""
    return cfg.tip_source == "kinematics" or (cfg.tip_source == "auto" and bool(retinal))


def offsets_agree(offsets, gate_mm: float, n: int) -> bool:
    """Are there ``n`` offsets (mm), all within ``gate_mm`` of their median? (The gate's re-acquisition.)"""
    if len(offsets) < n:
        return False
    a = np.asarray(offsets, dtype=float)
    return bool(np.all(np.linalg.norm(a - np.median(a, axis=0), axis=1) <= gate_mm))


def skips_triangulation(cfg: MetricConfig, obs: Observation, mem: MetricMemory) -> bool:
    """Is the offset held (no new triangulation) this frame? While the shadow tip lies within ``offset_rim_px`` of the
    view's rim (the rim cuts the shadow's cap), and, once ``offset_arm`` triangulations were taken, within
    ``offset_freeze_px`` of the target shadow (the two shadows merge): a segmenter's shadow tip is biased there, and
    the triangulated depth with it (docs/RESULTS.md, "Metric, 500 targets"). Both distances in px at 1024."""
    if cfg.offset_rim_px > 0.0:
        c = mem.camera.center
        r = float(np.hypot(obs.shadow_tip[0] - c, obs.shadow_tip[1] - c))
        if g.fov_radius_px(mem.camera, radius=cfg.eye_radius_mm) - r < scale_px(cfg.offset_rim_px, obs.size):
            return True
    if cfg.offset_freeze_px <= 0.0 or mem.triangulated < cfg.offset_arm or obs.target_shadow is None:
        return False
    d = float(np.linalg.norm(np.asarray(obs.shadow_tip, dtype=float) - np.asarray(obs.target_shadow, dtype=float)))
    return d < scale_px(cfg.offset_freeze_px, obs.size)


def tip_estimate(cfg: MetricConfig, obs: Observation, mem: MetricMemory) -> tuple[np.ndarray, MetricMemory, bool]:
    """The tip (mm, world): triangulated when the shadow shows and its offset passes the gate, else
    kinematics + the last offset. The flag: a fresh triangulation was used."""
    fk = np.asarray(mem.trocar) + rcm.tip_offset(tuple(obs.joints))
    if uses_kinematics(cfg, mem.retinal):
        return fk, mem, False
    if obs.cannula_visible and obs.shadow_visible and not skips_triangulation(cfg, obs, mem):
        tri = g.triangulate(mem.camera, obs.tip, obs.shadow_tip, cfg.light, cfg.eye_radius_mm, cfg.min_sin)
        if tri.well_conditioned and (cfg.max_ray_gap_mm <= 0.0 or tri.gap_mm <= cfg.max_ray_gap_mm):
            new = tri.point - fk
            jump = float(np.linalg.norm(new - np.asarray(mem.offset)))
            if cfg.offset_gate_mm > 0.0 and mem.triangulated >= cfg.offset_arm and jump > cfg.offset_gate_mm:
                rej = mem.rejected + (tuple(new),)
                if not offsets_agree(rej[-cfg.offset_reacquire:], cfg.offset_gate_mm, cfg.offset_reacquire):
                    return fk + np.asarray(mem.offset), replace(mem, rejected=rej[-cfg.offset_reacquire:]), False
                mem = replace(mem, accepted=tuple(rej[-cfg.offset_reacquire:-1]))  # the new track, not the old
            acc = (mem.accepted + (tuple(new),))[-cfg.offset_window:]
            old = np.asarray(mem.offset)
            off = old + cfg.offset_gain * (np.median(np.asarray(acc), axis=0) - old)
            mem = replace(mem, offset=tuple(off), triangulated=mem.triangulated + 1, rejected=(), accepted=acc)
            return fk + off, mem, True
    return fk + np.asarray(mem.offset), mem, False


def arrival_image_error_px(obs: Observation, camera: g.Camera, goal) -> float:
    """Image distance (px of the frame) from the measured tip to the goal's projection: ≈ 0 when the tip estimate
    that says "arrived" is right (``arrive_check_px``)."""
    q = g.project(camera, np.asarray(goal, dtype=float))
    return float(np.hypot(obs.tip[0] - q[0], obs.tip[1] - q[1]))


def plan(cfg: MetricConfig, obs: Observation, mem: MetricMemory):
    """The episode's constants (first frame) and the tip's estimate (mm, world): (memory, (tip, fresh) or a verdict)."""
    obs = without_stub_shadow(obs)  # a stub's shadow tip is no depth measurement
    if obs.joints is None:
        return mem, Command(abort="metric needs the robot's joint readings (obs.joints is None)", phase="lost")
    if mem.camera is None:
        mem = replace(episode_constants(cfg, obs, mem.retinal), lost_frames=mem.lost_frames)
    if not obs.cannula_visible:
        n = mem.lost_frames + 1
        mem = replace(mem, lost_frames=n)
        if n >= cfg.lost_patience:
            return mem, Command(abort=f"cannula not visible for {n} frames", phase="lost")
        return mem, Command(phase="hold")
    mem = refine_trocar(cfg, obs, replace(mem, lost_frames=0))
    P, mem, fresh = tip_estimate(cfg, obs, mem)
    return replace(mem, last_tip=tuple(P)), (P, fresh)


def safety(cfg: MetricConfig, mem: MetricMemory, p) -> Safety:
    """The calibrated sphere below the estimated tip, ``min_clearance_mm`` above (mm, trocar frame): it bounds every
    descent, with or without a shadow in view."""
    if isinstance(p, Command):
        return Safety()
    P = p[0]
    return Safety(float(g.retina_z(P[0], P[1], cfg.eye_radius_mm)) + cfg.min_clearance_mm - mem.trocar[2], True)


def decide(cfg: MetricConfig, obs: Observation, mem: MetricMemory, p=None) -> tuple[Command, MetricMemory]:
    """One frame of the metric controller: the step to the goal (``p``: this frame's :func:`plan`, else planned
    now)."""
    if p is None:
        mem, p = plan(cfg, obs, mem)
    if isinstance(p, Command):
        return p, mem
    P, fresh = p
    goal = np.asarray(mem.target) + (np.array([0.0, 0.0, cfg.standoff_mm]) if mem.retinal else 0.0)
    dv = goal - P
    n = float(np.linalg.norm(dv))
    if n <= cfg.tol_mm:
        if cfg.arrive_check_px > 0.0:
            off = arrival_image_error_px(obs, mem.camera, goal)
            if off > scale_px(cfg.arrive_check_px, obs.size):
                return Command(abort=f"arrival refused: the tip's image is {off:.1f} px from the goal's (the tip "
                                     "estimate disagrees with the camera)", phase="lost"), \
                    replace(mem, phase=MetricPhase.LOST)
        return Command(arrive=True, phase="arrive"), replace(mem, phase=MetricPhase.ARRIVE)
    if n > cfg.max_step_mm:
        dv = dv * (cfg.max_step_mm / n)
    # retina guard on the known sphere: never descend more than a fraction of the estimated margin
    clear = float(P[2] - g.retina_z(P[0], P[1], cfg.eye_radius_mm))
    margin = clear - cfg.min_clearance_mm
    phase = MetricPhase.SERVO if fresh or uses_kinematics(cfg, mem.retinal) else MetricPhase.DEAD_RECKON
    if dv[2] < -cfg.descent_frac * max(margin, 0.0):
        dv = dv * (cfg.descent_frac * max(margin, 0.0) / -dv[2])
        phase = MetricPhase.GUARD
    J = rcm.rcm_jacobian(tuple(obs.joints))
    dr, daz, dpol = np.linalg.solve(J, dv)
    return Command(d_r_mm=float(dr), d_polar_deg=float(dpol), d_azimuth_deg=float(daz), phase=phase.value), \
        replace(mem, phase=phase)


class MetricController:
    """The metric controller built from config (``controller=metric``)."""

    name = "metric"
    uses_esp = False
    moves_light = False  # calibrated to the light's position: never moved

    def __init__(self, cfg: MetricConfig | None = None):
        self.cfg = (cfg or MetricConfig()).validate()

    @classmethod
    def from_config(cls, mapping) -> "MetricController":
        d = dict(mapping or {})
        for k in ("light_xyz", "light_error_dir"):
            if k in d:
                try:
                    d[k] = tuple(float(x) for x in d[k])
                except (TypeError, ValueError):
                    raise ControlConfigError(f"controller.{k} = {d[k]!r}: three numbers (mm)") from None
        vec = {k: d.pop(k) for k in ("light_xyz", "light_error_dir") if k in d}
        cfg = config_from_mapping(MetricConfig, d)
        return cls(replace(cfg, **vec))

    def init_memory(self, task: TaskSpec) -> MetricMemory:
        return MetricMemory(retinal=task.retinal)

    def plan(self, obs: Observation, memory: MetricMemory, cert):
        return plan(self.cfg, obs, memory)

    def safety(self, memory: MetricMemory, p) -> Safety:
        return safety(self.cfg, memory, p)

    def act(self, obs: Observation, memory: MetricMemory, p, lim) -> tuple[Command, MetricMemory]:
        return decide(self.cfg, obs, memory, p)

    def commanded(self, memory: MetricMemory, cmd: Command) -> MetricMemory:
        return memory  # (it keeps no record of its own commands)

    def needs_shadow(self, memory: MetricMemory, obs: Observation) -> bool:
        """Only once a retinal target's tip was triangulated: a floating target's tip is dead-reckoned from the joints
        while the shadow hides, but a retinal one's last triangulation is too uncertain to descend on."""
        return bool(memory.retinal) and memory.triangulated > 0 and not uses_kinematics(self.cfg, memory.retinal)

    def waits_for_shadow(self, memory: MetricMemory) -> bool:
        return False

    def never_needs_shadow(self, task: TaskSpec) -> bool:
        """Does this episode's tip come from the joints alone (``kinematics``, or ``auto`` on a retinal target)?"""
        return uses_kinematics(self.cfg, task.retinal)
