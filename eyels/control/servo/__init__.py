"""``controller=servo``: uncalibrated visual servoing on the tip and its shadow, landing along the light ray.

Inputs per frame: the Observation's pixels (tip, shadow tip, hand marks), the robot's own joint readings and the task
spec (the target's kind, as the surgeon states it); never 3-D scene truth, the camera or the light position.

The idea (the paper's theorem, used uncalibrated): the shadow on the target's shadow puts the tip on the light ray
through the target; sliding along that ray until the tip's image meets the target puts the tip on the target. Along
the ray the tip's position (from the joints) is affine in its image distance to the target, so the ray's end — the
target — is extrapolated even where the shadow hides under the cannula (a retinal target's always does); a retinal
target's tip stops ``standoff_mm`` above that end. The servo is an estimator (:mod:`.estimator`, :mod:`.fit`), a law
per phase (:mod:`.law`) and a transition table (:mod:`.phases`); every motion then passes the shared safety shield
(:mod:`eyels.control.shield`), to which it reports a retinal target's floor: the fit's end plus ``min_clearance_mm``
and its uncertainty. docs/ARCHITECTURE.md has the diagram; docs/RESULTS.md the measurements behind each setting.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from eyels.contracts import Command, Observation, TaskSpec
from eyels.control.base import config_from_mapping, scale_px
from eyels.control.servo import law
from eyels.control.servo.config import ServoConfig
from eyels.control.servo.estimator import Estimate, ServoMemory, estimate
from eyels.control.servo.phases import TRANSITIONS, Phase, cert_check, next_phase
from eyels.control.shield import Certificate, Limits, Safety

LAWS = {Phase.PROBE: law.probe, Phase.ENABLE_SHADOW: law.search, Phase.SHADOW_LOST: law.search,
        Phase.PROBE_SHADOW: law.probe_shadow, Phase.SLIDE: law.slide, Phase.WIDEN: law.widen,
        Phase.ENDGAME: law.endgame, Phase.RETREAT: law.retreat, Phase.HOLD: law.hold, Phase.ARRIVE: law.arrive}


@dataclass(frozen=True)
class Plan:
    """One frame's estimate and the phase it puts the servo in."""

    est: Estimate
    phase: Phase


def keeps_stub(cfg: ServoConfig, obs: Observation, retinal: bool) -> bool:
    """Is a stub shadow tip a measurement here? A floating target's rim stub is (the slide must hold the shadow at
    the view's rim, and only a stub shows there); a retinal target's only a rim stub within ``retinal_stub_px`` of
    the target shadow and that far from the cannula tip (nearer, the cannula covers part of its cap)."""
    if not obs.shadow_stub or not retinal:  # (no shadow tip at all: nothing to drop)
        return True
    q = obs.shadow_quality
    if cfg.retinal_stub_px <= 0.0 or obs.tip is None or q.value != "rim":
        return False
    r = scale_px(cfg.retinal_stub_px, obs.size)
    sh, ts, tip = obs.shadow_tip, obs.target_shadow, obs.tip
    return ((sh[0] - ts[0]) ** 2 + (sh[1] - ts[1]) ** 2 <= r * r
            and (sh[0] - tip[0]) ** 2 + (sh[1] - tip[1]) ** 2 >= r * r)


def plan(cfg: ServoConfig, obs: Observation, mem: ServoMemory, cert: Certificate) -> tuple[ServoMemory,
                                                                                           Plan | Command]:
    """Estimate, check the fit against the certificate, and decide the phase (or a verdict)."""
    mem = replace(mem, frame=mem.frame + 1)
    if not obs.cannula_visible:
        n = mem.lost_frames + 1
        mem = replace(mem, lost_frames=n, prev=None, prev_dv=None)
        return mem, (Command(abort=f"cannula not visible for {n} frames", phase="lost") if n >= cfg.lost_patience
                     else Command(phase="hold"))
    if not keeps_stub(cfg, obs, mem.retinal):
        obs = replace(obs, shadow_tip=None, shadow_dir=None)  # a stub's tip is no depth measurement here
    mem, est = estimate(cfg, obs, mem)
    if isinstance(est, Command):
        return mem, est
    est, mem = cert_check(cfg, mem, est, cert, obs.size)
    phase, mem = next_phase(cfg, mem, est, cert, obs.size)
    return mem, phase if isinstance(phase, Command) else Plan(est, phase)


def safety(mem: ServoMemory, p: Plan | Command) -> Safety:
    """The retina's floor (a retinal target's: the light-ray fit's end; a floating one's: where the tip's gap to its
    shadow closes), governing alone where the shadow hides by design (the endgame, backing up the ray)."""
    if isinstance(p, Command):
        return Safety()
    return Safety(p.est.retina, p.phase in (Phase.ENDGAME, Phase.WIDEN))


def act(cfg: ServoConfig, obs: Observation, mem: ServoMemory, p: Plan | Command, lim: Limits
        ) -> tuple[Command, ServoMemory]:
    """The phase's law within the shield's limits (a verdict passes as it is)."""
    if isinstance(p, Command):
        return p, mem
    return LAWS[p.phase](cfg, obs, mem, p.est, lim)


def decide(cfg: ServoConfig, obs: Observation, mem: ServoMemory, cert: Certificate, limits_of
           ) -> tuple[Command, ServoMemory]:
    """One frame of the servo: plan (estimate, phase), the shield's limits for the plan's :func:`safety`
    (``limits_of(safety) -> Limits``), then the phase's law."""
    mem, p = plan(cfg, obs, mem, cert)
    return act(cfg, obs, mem, p, limits_of(safety(mem, p)))


class ServoController:
    """The servo built from config (``controller=servo``)."""

    name = "servo"
    uses_esp = False  # it does not steer by p_esp
    moves_light = True  # an uncalibrated light may be moved

    def __init__(self, cfg: ServoConfig | None = None):
        self.cfg = (cfg or ServoConfig()).validate()

    @classmethod
    def from_config(cls, mapping) -> "ServoController":
        return cls(config_from_mapping(ServoConfig, mapping))

    def init_memory(self, task: TaskSpec) -> ServoMemory:
        return ServoMemory(retinal=task.retinal)

    def plan(self, obs: Observation, mem: ServoMemory, cert: Certificate):
        return plan(self.cfg, obs, mem, cert)

    def safety(self, mem: ServoMemory, p) -> Safety:
        return safety(mem, p)

    def act(self, obs: Observation, mem: ServoMemory, p, lim: Limits):
        return act(self.cfg, obs, mem, p, lim)

    def commanded(self, mem: ServoMemory, cmd: Command) -> ServoMemory:
        """The step the shield let through: what the next frame's joints must show, and the Jacobians learn from."""
        return replace(mem, prev_dv=(cmd.d_r_mm, cmd.d_polar_deg, cmd.d_azimuth_deg) if mem.prev is not None else None)

    def needs_shadow(self, mem: ServoMemory, obs: Observation) -> bool:
        return False  # it certifies each descent without the shadow (the shield's dead reckoning), holds dropouts

    def waits_for_shadow(self, mem: ServoMemory) -> bool:
        return False

    def never_needs_shadow(self, task: TaskSpec) -> bool:
        return False


__all__ = ["LAWS", "Phase", "Plan", "ServoConfig", "ServoController", "ServoMemory", "TRANSITIONS", "act", "decide",
           "plan", "safety"]
