"""The paper's controller: §III-B steps and Algorithm 1, faithful, with the paper's defaults.

Phases, in order (each frame's command names its branch in ``Command.phase``):

1. ``align_h`` — horizontal alignment first, ΔH only, until aligned once (the paper's Fig. 8 does H
   first). Aligned means: while d(tip, target) > σ_close, the angle between v(trocar→tip) and
   v(trocar→target) ≤ σ_align^ang; below σ_close, the distance from the target to the cannula line
   ≤ σ_align^dis. Afterwards the alignment is *maintained every frame*: a ±ΔH correction rides along
   with whatever the other branches command.
2. ``enable_shadow`` — while no cannula shadow has ever been visible: ΔV down, with ΔR in when
   d(trocar→tip) < d(trocar→target) so the tip stays in view. With the paper's steps one ΔR (0.067 mm)
   cannot offset the image fall-back of one ΔV (0.5° at r ≈ 11 mm, polar ≈ 50° needs ≈ 0.12 mm), so
   the literal concurrent reading walks the tip out of the field of view (``enable_compensation:
   concurrent`` keeps it for measurement). The default ``hold_view`` withholds ΔV on frames where the
   tip's image has fallen back nearer the trocar than where the phase began: ΔR in alone catches up.
3. Algorithm 1 each frame: p_esp = l_cs ∩ l_lp→t; ``arrive`` (StartiOCT) when d(ts, esp), d(tip, t)
   and d(cs, ts) are all ≤ σ_app; ``safety`` (d(tip, cs) ≤ σ_app → ΔR out & ΔV up) has priority over
   every motion branch; ``insert`` when d(ts, esp) ≤ σ_app (ΔR in if d(trocar→tip) < d(trocar→target)
   else ΔR out); otherwise ``shadow_align`` (ΔV down if d(lp, ts) < d(lp, esp) else ΔV up).
4. ``hold`` — an invisible cannula, parallel lines (p_esp undefined) or (``on_shadow_lost: hold``) a
   shadow seen before but missing now: no blind motion; after ``lost_patience`` such frames in a row
   the controller aborts (outcome ``lost``, with the reason). ``on_shadow_lost: reenable`` instead
   maintains the enabling shadow (the paper's Fig. 3), or runs the safety action when the shadow was
   last seen within σ_merge of the cannula's image (it vanished under the cannula: tip and shadow
   overlap, which is what the safety check guards against) — for at most ``lost_patience`` frames in a
   row, then ``lost``.

Known trap kept on purpose (docs/ARCHITECTURE.md, Known traps): a 0.5° ΔH step moves the cannula line by more than σ_align^dis,
so the distance test dithers ±ΔH near the target. ``PaperMemory.h_flips`` counts the sign changes.

Hot path: plain floats and ``math`` only (≈ µs per call); pixel thresholds are scaled once per frame
size by :func:`eyels.control.base.scale_px`.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from functools import lru_cache

from eyels.control.base import check, config_from_mapping, scale_px
from eyels.control.base import fast_replace as replace
from eyels.contracts import Command, Observation, TaskSpec
from eyels.control.shield import Safety
from eyels.geometry import segment_points_distance

#: Image rows grow with −y (docs/ARCHITECTURE.md, Frames), so the frame is a mirrored top view: a positive azimuth step
#: (counter-clockwise seen from +z) turns the cannula's image clockwise. With the image cross product
#: c = v_a × v_b (col·row − row·col), the target lies on the positive-azimuth side when c < 0.
AZIMUTH_SIGN_FOR_NEGATIVE_IMAGE_CROSS = +1


@dataclass(frozen=True)
class PaperConfig:
    """Thresholds (px at 1024 px, deg) and steps (mm, deg) of the paper's controller (§IV-A defaults)."""

    sigma_align_ang: float = 3.0  # deg, angle-based horizontal alignment
    sigma_align_dis: float = 2.0  # px at 1024, distance-based horizontal alignment
    sigma_close: float = 100.0  # px at 1024, switch from angle- to distance-based alignment
    sigma_app: float = 15.0  # px at 1024, overlap test (arrival, safety, p_esp ≈ ts)
    delta_v_deg: float = 0.5  # ΔV
    delta_h_deg: float = 0.5  # ΔH
    delta_r_mm: float = 0.067  # ΔR
    lost_patience: int = 10  # frames of missing input in a row before giving up
    maintain_h: bool = True  # keep the horizontal alignment every frame after the first alignment
    #: enabling shadow: "hold_view" withholds ΔV on frames where the tip's image has fallen back nearer the
    #: trocar than at the phase start (ΔR in alone catches up); "concurrent" issues ΔV down every frame.
    enable_compensation: str = "hold_view"
    #: a shadow seen before but missing now: "hold" (no blind motion; ``lost`` after ``lost_patience`` frames)
    #: or "reenable" (the paper's Fig. 3: enabling shadow is "maintained during runtime" — rotate down again;
    #: but a shadow last seen within ``sigma_merge`` of the cannula's image (segment trocar–tip) vanished
    #: under the cannula, i.e. tip and shadow overlap, so the safety action runs instead)
    on_shadow_lost: str = "reenable"
    sigma_merge: float = 40.0  # px at 1024, see on_shadow_lost

    def validate(self) -> "PaperConfig":
        check(0.0 < self.sigma_align_ang < 90.0, "controller.sigma_align_ang", self.sigma_align_ang, "(0, 90) deg")
        for k in ("sigma_align_dis", "sigma_close", "sigma_app"):
            v = getattr(self, k)
            check(0.0 < v <= 1024.0, f"controller.{k}", v, "(0, 1024] px at 1024 px")
        for k in ("delta_v_deg", "delta_h_deg"):
            v = getattr(self, k)
            check(0.0 < v <= 10.0, f"controller.{k}", v, "(0, 10] deg")
        check(0.0 < self.delta_r_mm <= 2.0, "controller.delta_r_mm", self.delta_r_mm, "(0, 2] mm")
        check(1 <= self.lost_patience <= 10_000, "controller.lost_patience", self.lost_patience, "[1, 10000] frames")
        check(self.enable_compensation in ("hold_view", "concurrent"), "controller.enable_compensation",
              self.enable_compensation, "'hold_view' or 'concurrent'")
        check(self.on_shadow_lost in ("hold", "reenable"), "controller.on_shadow_lost", self.on_shadow_lost,
              "'hold' or 'reenable'")
        check(0.0 < self.sigma_merge <= 1024.0, "controller.sigma_merge", self.sigma_merge, "(0, 1024] px at 1024 px")
        return self


class PaperPhase(str, enum.Enum):
    """Algorithm 1's phases (the memory's; each command's ``phase`` names its branch: also ``safety``, ``insert``)."""

    ALIGN_H = "align_h"
    ENABLE_SHADOW = "enable_shadow"
    SHADOW_ALIGN = "shadow_align"


#: phase → the phases the next frame may be in: Algorithm 1 goes one way (align_h skips enabling a shadow in view)
TRANSITIONS: dict[PaperPhase, frozenset[PaperPhase]] = {
    PaperPhase.ALIGN_H: frozenset(PaperPhase),
    PaperPhase.ENABLE_SHADOW: frozenset({PaperPhase.ENABLE_SHADOW, PaperPhase.SHADOW_ALIGN}),
    PaperPhase.SHADOW_ALIGN: frozenset({PaperPhase.SHADOW_ALIGN}),
}


@dataclass(frozen=True)
class PaperMemory:
    """The controller's state between frames.

    ``phase``: ``align_h`` → ``enable_shadow`` → ``shadow_align`` (Algorithm 1). ``esp`` is the last
    p_esp (px) for overlays; ``h_sign`` the last ΔH sign, ``h_flips`` how often it reversed (dithering),
    ``safety_steps`` how many frames the safety branch fired.
    """

    phase: PaperPhase = PaperPhase.ALIGN_H
    shadow_seen: bool = False
    enable_ref_px: float | None = None  # d(trocar→tip) when enabling shadow began
    last_shadow_gap_px: float | None = None  # shadow tip to the cannula's image segment, when last seen
    lost_frames: int = 0
    esp: tuple[float, float] | None = None
    h_sign: int = 0
    h_flips: int = 0
    safety_steps: int = 0


@dataclass(frozen=True)
class _Px:
    """Thresholds of one frame size, in pixels of that frame."""

    align_dis: float
    close: float
    app: float
    merge: float
    cos_align_ang: float


@lru_cache(maxsize=64)
def _thresholds(cfg: PaperConfig, size: int) -> _Px:
    return _Px(align_dis=scale_px(cfg.sigma_align_dis, size), close=scale_px(cfg.sigma_close, size),
               app=scale_px(cfg.sigma_app, size), merge=scale_px(cfg.sigma_merge, size),
               cos_align_ang=math.cos(math.radians(cfg.sigma_align_ang)))


def _xy(p) -> tuple[float, float]:
    return float(p[0]), float(p[1])


def intersect(a: tuple[float, float], da: tuple[float, float], b: tuple[float, float],
              db: tuple[float, float], min_sin: float = 1e-6) -> tuple[float, float] | None:
    """Intersection of the image lines a + s·da and b + u·db; None when (nearly) parallel."""
    cross = da[0] * db[1] - da[1] * db[0]
    if abs(cross) <= min_sin * math.hypot(*da) * math.hypot(*db):
        return None
    wx, wy = b[0] - a[0], b[1] - a[1]
    s = (wx * db[1] - wy * db[0]) / cross
    return a[0] + s * da[0], a[1] + s * da[1]


def horizontal_correction(tip, tip_dir, target, trocar, th: _Px) -> int:
    """ΔH sign that brings the cannula's image line onto the target: −1, 0 (aligned) or +1.

    Angle test (σ_align^ang) while d(tip, target) > σ_close, line-distance test (σ_align^dis) below.
    """
    if math.hypot(tip[0] - target[0], tip[1] - target[1]) > th.close:
        ax, ay = tip[0] - trocar[0], tip[1] - trocar[1]
        bx, by = target[0] - trocar[0], target[1] - trocar[1]
        na, nb = math.hypot(ax, ay), math.hypot(bx, by)
        if na == 0.0 or nb == 0.0:
            return 0
        if (ax * bx + ay * by) / (na * nb) >= th.cos_align_ang:
            return 0
        cross = ax * by - ay * bx
    else:
        dx, dy = tip_dir
        vx, vy = target[0] - tip[0], target[1] - tip[1]
        cross = dx * vy - dy * vx  # side of the target w.r.t. the cannula line (same sign as above)
        if abs(cross) / math.hypot(dx, dy) <= th.align_dis:
            return 0
    return AZIMUTH_SIGN_FOR_NEGATIVE_IMAGE_CROSS if cross < 0 else -AZIMUTH_SIGN_FOR_NEGATIVE_IMAGE_CROSS


def _dist(a, b) -> float:
    return math.hypot(a[0] - b[0], a[1] - b[1])


def decide(cfg: PaperConfig, obs: Observation, mem: PaperMemory) -> tuple[Command, PaperMemory]:
    """One frame of the paper's controller: the pure function behind :class:`PaperController`."""
    th = _thresholds(cfg, obs.size)
    if not obs.cannula_visible:
        return _hold(cfg, mem, "cannula not visible")
    tip, tip_dir = _xy(obs.tip), _xy(obs.tip_dir)
    t, trocar = _xy(obs.target), _xy(obs.trocar)
    h = horizontal_correction(tip, tip_dir, t, trocar, th)

    # 1. first horizontal alignment: ΔH only, until aligned once
    if mem.phase == PaperPhase.ALIGN_H:
        if h != 0:
            return Command(d_azimuth_deg=h * cfg.delta_h_deg, phase="align_h"), _track_h(mem, h, 0)
        mem = replace(mem, phase=PaperPhase.SHADOW_ALIGN if mem.shadow_seen or obs.shadow_visible
                      else PaperPhase.ENABLE_SHADOW)
    if not cfg.maintain_h:
        h = 0
    dh = h * cfg.delta_h_deg

    d_rcm_tip, d_rcm_t = _dist(trocar, tip), _dist(trocar, t)
    if not obs.shadow_visible:
        if mem.shadow_seen:
            if cfg.on_shadow_lost == "hold":
                return _hold(cfg, mem, "cannula shadow lost")
            if mem.last_shadow_gap_px is not None and mem.last_shadow_gap_px <= th.merge:
                # vanished under the cannula: back away (the safety action) for at most lost_patience frames
                n = mem.lost_frames + 1
                if n >= cfg.lost_patience:
                    return (Command(abort=f"cannula shadow lost under the cannula for {n} frames", phase="lost"),
                            replace(mem, lost_frames=n))
                return (Command(d_r_mm=-cfg.delta_r_mm, d_polar_deg=-cfg.delta_v_deg, d_azimuth_deg=dh,
                                phase="safety"), _track_h(replace(mem, lost_frames=n), h, 1))
        # 2. enabling shadow: rotate down, insert while the tip falls short of the target
        ref = mem.enable_ref_px if mem.enable_ref_px is not None else d_rcm_tip
        dr = cfg.delta_r_mm if d_rcm_tip < d_rcm_t else 0.0
        dv = cfg.delta_v_deg
        if cfg.enable_compensation == "hold_view" and dr > 0.0 and d_rcm_tip < ref:
            dv = 0.0  # the tip's image fell back: let the insertion catch up first
        return (Command(d_r_mm=dr, d_polar_deg=dv, d_azimuth_deg=dh, phase="enable_shadow"),
                _track_h(replace(mem, phase=PaperPhase.ENABLE_SHADOW, lost_frames=0, enable_ref_px=ref), h, 0))

    # 3. Algorithm 1
    cs, cs_dir = _xy(obs.shadow_tip), _xy(obs.shadow_dir)
    ts, lp = _xy(obs.target_shadow), _xy(obs.light_tip)
    esp = intersect(cs, cs_dir, lp, (t[0] - lp[0], t[1] - lp[1]))
    if esp is None:
        return _hold(cfg, replace(mem, phase=PaperPhase.SHADOW_ALIGN, shadow_seen=True, esp=None),
                     "p_esp undefined (shadow line parallel to l_lp->t)")
    d_c_cs = _dist(tip, cs)
    gap = float(segment_points_distance(trocar, tip, cs))  # px
    mem = replace(mem, phase=PaperPhase.SHADOW_ALIGN, shadow_seen=True, esp=esp, lost_frames=0, last_shadow_gap_px=gap,
                  enable_ref_px=None)
    d_ts_esp = _dist(ts, esp)
    if d_ts_esp <= th.app and _dist(tip, t) <= th.app and _dist(cs, ts) <= th.app:
        return Command(arrive=True, phase="arrive"), mem
    if d_c_cs <= th.app:  # safety check: highest priority over every motion branch
        return (Command(d_r_mm=-cfg.delta_r_mm, d_polar_deg=-cfg.delta_v_deg, d_azimuth_deg=dh, phase="safety"),
                _track_h(mem, h, 1))
    if d_ts_esp <= th.app:  # axial insertion / fall-back
        dr = cfg.delta_r_mm if d_rcm_tip < d_rcm_t else -cfg.delta_r_mm
        return Command(d_r_mm=dr, d_azimuth_deg=dh, phase="insert"), _track_h(mem, h, 0)
    dv = cfg.delta_v_deg if _dist(lp, ts) < _dist(lp, esp) else -cfg.delta_v_deg
    return Command(d_polar_deg=dv, d_azimuth_deg=dh, phase="shadow_align"), _track_h(mem, h, 0)


def _track_h(mem: PaperMemory, h: int, safety: int) -> PaperMemory:
    if h == 0 and safety == 0:
        return mem
    flips = mem.h_flips + (1 if h != 0 and mem.h_sign != 0 and h != mem.h_sign else 0)
    return replace(mem, h_sign=h if h != 0 else mem.h_sign, h_flips=flips, safety_steps=mem.safety_steps + safety)


def _hold(cfg: PaperConfig, mem: PaperMemory, reason: str) -> tuple[Command, PaperMemory]:
    n = mem.lost_frames + 1
    mem = replace(mem, lost_frames=n)
    if n >= cfg.lost_patience:
        return Command(abort=f"{reason} for {n} frames", phase="lost"), mem
    return Command(phase="hold"), mem


class PaperController:
    """The paper's controller built from config (``controller=paper``): its own thresholds and steps, no estimate of
    the retina (the shared shield's certificate guards it)."""

    name = "paper"
    uses_esp = True  # it steers by p_esp = l_cs ∩ l_lp→t
    moves_light = True

    def __init__(self, cfg: PaperConfig | None = None):
        self.cfg = (cfg or PaperConfig()).validate()

    @classmethod
    def from_config(cls, mapping) -> "PaperController":
        return cls(config_from_mapping(PaperConfig, mapping))

    def init_memory(self, task: TaskSpec) -> PaperMemory:
        return PaperMemory()

    def plan(self, obs: Observation, memory: PaperMemory, cert) -> tuple[PaperMemory, None]:
        return memory, None

    def safety(self, memory: PaperMemory, plan) -> Safety:
        return Safety()

    def act(self, obs: Observation, memory: PaperMemory, plan, lim) -> tuple[Command, PaperMemory]:
        return decide(self.cfg, obs, memory)

    def commanded(self, memory: PaperMemory, cmd: Command) -> PaperMemory:
        return memory  # (it keeps no record of its own commands)

    def needs_shadow(self, memory: PaperMemory, obs: Observation) -> bool:
        """Once a shadow was seen — unless it was last seen within σ_merge of the cannula's image (it vanished under
        the cannula: the paper's own safety retreat handles that)."""
        if not memory.shadow_seen:
            return False
        gap = memory.last_shadow_gap_px
        return gap is None or gap > scale_px(self.cfg.sigma_merge, obs.size)

    def waits_for_shadow(self, memory: PaperMemory) -> bool:
        """Before its first shadow it descends blindly until one shows (the enabling shadow)."""
        return not memory.shadow_seen

    def never_needs_shadow(self, task: TaskSpec) -> bool:
        return False
