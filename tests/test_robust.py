"""The shared agent (RobustController) around every core: holds (never a blind motion), lost with a reason, the
keypoint gate, the degenerate-light detector and light control's requests, the safety shield applied to the core's
command, wiring."""

import math
from dataclasses import dataclass, replace

import numpy as np
import pytest

from eyels.closed_loop import compose_config
from eyels.contracts import Command, Observation, ShadowQuality, TargetKind, TaskSpec, View
from eyels.control import rcm
from eyels.control.base import ControlConfigError
from eyels.control.light import LightControlConfig
from eyels.control.metric import MetricConfig, MetricController
from eyels.control.paper import PaperController
from eyels.control.registry import REGISTRY, make_controller
from eyels.control.robust import (DegenerateConfig, RobustConfig, RobustController, degenerate_reason,
                                  resolve_smooth, robust_config_from, target_degenerate)
from eyels.control.servo import ServoController
from eyels.control.shield import Safety, ShieldConfig
from eyels.perception.temporal import TemporalConfig
from eyels.runner import make_payload

SIZE = 512
TROCAR = np.array([-240.0, 255.5])
VIEW = View(SIZE, (255.5, 255.5), 0.95 * SIZE / 2.0)
FLOATING = TaskSpec(TargetKind.FLOATING, VIEW)
RETINAL = TaskSpec(TargetKind.RETINAL, VIEW)
JOINTS = (10.0, 0.0, 40.0)


def obs(tip=(150.0, 255.5), shadow=(200.0, 300.0), light=(300.0, 20.0), target=(300.0, 260.0), joints=JOINTS,
        gap=None, quality=None):
    """A normal frame: the light tip far off the cannula's image line (trocar → tip is horizontal)."""
    return Observation(size=SIZE, tip=None if tip is None else np.array(tip, float),
                       tip_dir=None if tip is None else np.array([1.0, 0.0]),
                       shadow_tip=None if shadow is None else np.array(shadow, float),
                       shadow_dir=None if shadow is None else np.array([0.6, 0.8]),
                       target=np.array(target, float), target_shadow=np.array(target, float) + [10.0, 20.0],
                       light_tip=np.array(light, float), trocar=TROCAR, joints=joints, shadow_gap_px=gap,
                       shadow_quality=quality)


#: the image direction from the light tip through the cannula tip of :func:`obs` (a shadow lies along it)
U = (np.array([150.0, 255.5]) - [300.0, 20.0]) / np.hypot(150.0, 235.5)


@dataclass(frozen=True)
class Mem:
    calls: int = 0
    shadow_seen: bool = False
    esp: tuple | None = (1.0, 2.0)
    saw_shadow: tuple = ()  # obs.shadow_visible of each frame the core acted on
    commanded: Command | None = None


class Stub:
    """A core: always commands ``cmd`` (ΔH by default: no descent); reports ``floor`` (trocar frame, mm) to the
    shield; needs the shadow once seen (``need``), waits for it (``waits``)."""

    name = "stub"
    uses_esp = False
    moves_light = True

    def __init__(self, need: bool = True, cmd: Command = Command(d_azimuth_deg=0.5, phase="move"),
                 floor: float = -math.inf, waits: bool = False, moves_light: bool = True):
        self.need, self.cmd, self.floor, self.waits, self.moves_light = need, cmd, floor, waits, moves_light

    def init_memory(self, task):
        return Mem()

    def plan(self, o, m, cert):
        return m, cert

    def safety(self, m, plan):
        return Safety(self.floor)

    def act(self, o, m, plan, lim):
        return self.cmd, replace(m, calls=m.calls + 1, shadow_seen=m.shadow_seen or o.shadow_visible,
                                 saw_shadow=m.saw_shadow + (o.shadow_visible,))

    def needs_shadow(self, m, o):
        return self.need and m.shadow_seen

    def waits_for_shadow(self, m):
        return self.waits

    def never_needs_shadow(self, task):
        return False

    def commanded(self, m, cmd):
        return replace(m, commanded=cmd)


def wrapped(need=True, core=None, task=FLOATING, **kw):
    kw.setdefault("temporal", TemporalConfig(smooth=False))
    ctl = RobustController(core or Stub(need), RobustConfig(**kw))
    return ctl, ctl.init_memory(task)


def _after(cmd: Command, joints=JOINTS) -> np.ndarray:
    """The cannula tip's offset (mm, trocar frame) after ``cmd`` from ``joints``."""
    return rcm.tip_offset((joints[0] + cmd.d_r_mm, joints[1] + cmd.d_azimuth_deg, joints[2] + cmd.d_polar_deg))


# --------------------------------------------------------------------------- holds


def test_missing_needed_shadow_holds_then_lost():
    ctl, m = wrapped(hold_patience=4)
    cmd, m = ctl.decide(obs(), m)
    assert cmd.is_motion and m.inner.calls == 1
    cmds = []
    for _ in range(4):
        cmd, m = ctl.decide(obs(shadow=None), m)
        cmds.append(cmd)
    assert [c.is_motion for c in cmds] == [False] * 4 and m.inner.calls == 1  # held: the core never saw them
    assert cmds[-1].abort and "cannula shadow missing for 4 frames" in cmds[-1].abort and cmds[-1].phase == "lost"
    assert all(c.abort is None and c.phase == "hold" for c in cmds[:-1])


def test_shadow_not_needed_passes_through_and_hold_resets():
    ctl, m = wrapped(need=False, hold_patience=3)
    _, m = ctl.decide(obs(), m)
    cmd, m = ctl.decide(obs(shadow=None), m)
    assert cmd.is_motion and m.inner.calls == 2
    ctl, m = wrapped(hold_patience=3)
    _, m = ctl.decide(obs(), m)
    for k in range(5):  # missing, missing, back, missing, missing: never 3 in a row
        cmd, m = ctl.decide(obs(shadow=None if k != 2 else (200.0, 300.0)), m)
        assert cmd.abort is None
    assert m.inner.calls == 2


def test_missing_cannula_holds_then_lost_and_gate_rejection_holds():
    ctl, m = wrapped(hold_patience=2)
    _, m = ctl.decide(obs(), m)
    cmd, m = ctl.decide(obs(tip=(400.0, 255.5)), m)  # a 250 px jump after ΔH 0.5°: rejected → hold
    assert not cmd.is_motion and cmd.abort is None and m.rejections == 1 and m.inner.calls == 1
    cmd, m = ctl.decide(obs(tip=None), m)
    assert cmd.abort and "cannula not visible for 2 frames" in cmd.abort
    # the gate off: the jump is the core's
    ctl, m = wrapped(hold_patience=2, temporal=None)
    _, m = ctl.decide(obs(), m)
    cmd, m = ctl.decide(obs(tip=(400.0, 255.5)), m)
    assert cmd.phase == "move" and m.rejections == 0


def test_shadow_last_seen_at_the_rim_is_left_to_the_core():
    ctl, m = wrapped(hold_patience=2)
    _, m = ctl.decide(obs(shadow=(255.5, 255.5 + 240.0)), m)  # 3 px inside the field-of-view rim
    cmd, m = ctl.decide(obs(shadow=None), m)
    assert cmd.is_motion and m.inner.calls == 2


# --------------------------------------------------------------------------- the shield


def test_the_shield_clips_a_core_command_below_its_reported_floor():
    """A core's ΔV 2° down (0.27 mm) from a floor it reports 0.1 mm below the tip: the shield cuts the descent to
    half the margin (phase guard), keeps the lateral part, and tells the core what it let through."""
    z0 = float(rcm.tip_offset(JOINTS)[2])
    down = Command(d_polar_deg=2.0, phase="move")
    assert _after(down)[2] < z0 - 0.25
    far = tuple(np.array([150.0, 255.5]) + 120.0 * U)  # a shadow 120 px along the light line: 2 mm certified
    ctl, m = wrapped(need=False, core=Stub(need=False, cmd=down, floor=z0 - 0.1))
    cmd, m = ctl.decide(obs(shadow=far), m)
    assert cmd.phase == "guard" and not cmd.abort
    after = _after(cmd)
    assert after[2] >= z0 - 0.1 and after[2] == pytest.approx(z0 - 0.5 * 0.1, abs=1e-6)
    np.testing.assert_allclose(after[:2], _after(down)[:2], atol=1e-9)  # the lateral part kept
    assert m.inner.commanded == cmd  # the core learns what was commanded
    # no floor: the certificate (2 mm) allows the step, unchanged (and the core is not told anything)
    ctl, m = wrapped(need=False, core=Stub(need=False, cmd=down))
    cmd, m = ctl.decide(obs(shadow=far), m)
    assert cmd == down and m.inner.commanded is None
    # a floor above the tip (it is too low): no descent, the tip lifted to the floor, the lateral part kept
    ctl, m = wrapped(need=False, core=Stub(need=False, cmd=down, floor=z0 + 0.2))
    cmd, _ = ctl.decide(obs(shadow=far), m)
    assert cmd.phase == "guard" and _after(cmd)[2] == pytest.approx(z0 + 0.2, abs=1e-6)
    np.testing.assert_allclose(_after(cmd)[:2], _after(down)[:2], atol=1e-9)
    # the shared agent off (the cores as published): no shield
    off = RobustController(Stub(need=False, cmd=down, floor=z0 - 0.1), RobustConfig(enabled=False))
    cmd, m = off.decide(obs(shadow=far), off.init_memory(FLOATING))
    assert cmd == down and m.inner.commanded is None
    # the shield's own step bound
    big = Command(d_r_mm=1.5, phase="move")
    ctl, m = wrapped(need=False, core=Stub(need=False, cmd=big))
    cmd, _ = ctl.decide(obs(shadow=far), m)
    assert cmd.phase == "guard" and float(np.linalg.norm(_after(cmd) - rcm.tip_offset(JOINTS))) == pytest.approx(
        ShieldConfig().max_step_mm, abs=1e-6)


def test_the_shield_certificate_bounds_a_descent_with_the_shadow_near_the_tip():
    """The shadow 10.6 px from the tip along the light line (at 512 px): the tip is certified 0.18 mm high (k_max
    120 px/mm at 1024), a descent of half that at most, whatever floor the core reports."""
    z0 = float(rcm.tip_offset(JOINTS)[2])
    down = Command(d_polar_deg=2.0, phase="move")
    ctl, m = wrapped(need=False, core=Stub(need=False, cmd=down))
    cmd, _ = ctl.decide(obs(), m)
    gap = float((np.array([200.0, 300.0]) - [150.0, 255.5]) @ U)
    assert cmd.phase == "guard" and _after(cmd)[2] == pytest.approx(z0 - 0.5 * gap / 60.0, abs=1e-6)


def test_the_shield_backs_out_when_shadow_pixels_touch_an_unmeasured_tip():
    down = Command(d_polar_deg=0.5, phase="move")
    ctl, m = wrapped(need=False, core=Stub(need=False, cmd=down))
    cmd, m = ctl.decide(obs(shadow=None, gap=8.0), m)  # 8 px at 512 < 20: the core's ΔV down becomes ΔR out
    assert cmd.phase == "shield_retreat" and cmd.d_r_mm == pytest.approx(-ShieldConfig().retreat_mm)
    assert cmd.d_polar_deg == 0.0 and m.inner.commanded == cmd
    ctl, m = wrapped(need=False, core=Stub(need=False, cmd=down))
    cmd, _ = ctl.decide(obs(shadow=None, gap=30.0), m)  # farther: the core's command passes
    assert cmd == down
    ctl, m = wrapped(need=False, core=Stub(need=False, cmd=down))
    cmd, _ = ctl.decide(obs(shadow=None), m)  # no pixel information (oracle): the rim certificate, passes
    assert cmd == down
    ctl, m = wrapped(need=False)  # a level move (ΔH) is no descent: it passes
    cmd, _ = ctl.decide(obs(shadow=None, gap=8.0), m)
    assert cmd.phase == "move"


# --------------------------------------------------------------------------- the degenerate-light detector


def test_degenerate_detector_on_constructed_observations():
    cfg = DegenerateConfig()
    # normal: light tip far off the cannula's line
    assert target_degenerate(obs(), cfg, esp=True) is None
    assert degenerate_reason(obs(shadow=None), cfg, need=True, esp=True) is None
    # degenerate: the light tip on the cannula's image line ahead of the target / tip (shadow falls back under it)
    bad = obs(shadow=None, light=(450.0, 258.0), target=(300.0, 256.0))
    why = target_degenerate(bad, cfg, esp=False)
    assert why and why.startswith("degenerate light") and "under the cannula" in why
    why = degenerate_reason(bad, cfg, need=True, esp=False)
    assert why and "hides under the cannula" in why
    assert degenerate_reason(bad, cfg, need=False, esp=False) is None  # not needed now: not judged
    assert degenerate_reason(bad, cfg, need=False, esp=False, waiting=True)  # ... unless the core waits for it
    # light behind the trocar: p_esp ill-defined (esp users only)
    behind = obs(light=(-300.0, 255.0), target=(300.0, 254.0))
    assert target_degenerate(behind, cfg, esp=True) and target_degenerate(behind, cfg, esp=False) is None
    esp_bad = obs(shadow=(200.0, 300.0), light=(300.0, 20.0), target=(300.0, 260.0))
    esp_bad = replace(esp_bad, shadow_dir=np.array([0.0, 1.0]))  # parallel to l_lp→t (vertical)
    assert "p_esp ill-defined" in degenerate_reason(esp_bad, cfg, need=True, esp=True)
    assert degenerate_reason(esp_bad, cfg, need=True, esp=False) is None


DEG = dict(light=(450.0, 258.0), target=(300.0, 256.0))  # degenerate at the target (the first-frame check)


def test_a_degenerate_light_at_the_first_frame_walks_the_light_or_stops():
    off = LightControlConfig(mode="off")
    ctl, m = wrapped(light_control=off)
    cmd, m = ctl.decide(obs(**DEG), m)
    assert cmd.abort and cmd.abort.startswith("degenerate light") and cmd.phase == "lost" and m.inner.calls == 0
    # light control (the default): the light probe's first step, the cannula still; the core not asked
    ctl, m = wrapped()
    cmd, m = ctl.decide(obs(**DEG), m)
    assert cmd.phase == "light_walk" and cmd.light is not None and not cmd.is_motion and not cmd.abort
    assert m.walk is not None and m.pending.startswith("degenerate light") and m.inner.calls == 0
    # a light that may not be moved (a calibrated one), or no moves left: lost
    for kw in ({"core": Stub(moves_light=False)}, {"light_control": LightControlConfig(max_moves=0)}):
        ctl, m = wrapped(**kw)
        cmd, _ = ctl.decide(obs(**DEG), m)
        assert cmd.abort and cmd.abort.startswith("degenerate light") and cmd.light is None


MID = dict(light=(450.0, 258.0), target=(300.0, 400.0))  # fine at the target, degenerate from the tip


def _mid_approach(**kw):
    """A shadow seen, then missing while the light tip lies on the cannula's line from the tip: after
    ``degenerate.patience`` (3) frames the light is degenerate mid-approach. (commands, memory)."""
    ctl, m = wrapped(**kw)
    cmds = []
    cmd, m = ctl.decide(obs(**MID), m)
    cmds.append(cmd)
    for _ in range(14):
        cmd, m = ctl.decide(obs(shadow=None, **MID), m)
        cmds.append(cmd)
    return cmds, m


def test_a_degenerate_light_mid_approach_backs_the_cannula_out_first():
    cmds, m = _mid_approach()
    assert cmds[0].phase == "move" and [c.phase for c in cmds[1:3]] == ["hold", "hold"]
    lc = LightControlConfig()
    n = round(lc.retract_mm / lc.retract_step_mm)
    retract = cmds[3:3 + n]
    assert [c.phase for c in retract] == ["light_retract"] * n
    assert all(c.d_r_mm == -lc.retract_step_mm and c.light is None and c.d_polar_deg == 0.0 for c in retract)
    # light control off: lost after the patience, no retraction
    cmds, _ = _mid_approach(light_control=LightControlConfig(mode="off"))
    assert cmds[3].abort and "hides under the cannula" in cmds[3].abort
    # the tip by the view's rim: no retraction (the restarted core must still see it), the walk at once
    ctl, m = wrapped()
    rim = dict(MID, tip=(255.5 - 238.0, 255.5))  # 5 px inside the rim (< rim_margin_px, 8 at 512)
    _, m = ctl.decide(obs(**rim), m)
    for _ in range(3):
        cmd, m = ctl.decide(obs(shadow=None, **rim), m)
    assert cmd.phase == "light_walk" and cmd.light is not None


def test_after_backing_out_the_light_probe_walks():
    """After the last retraction step the pending request walks the light (not the detector again, which would back
    the cannula out once more): light steps only, the cannula still, the core not asked."""
    cmds, m = _mid_approach()
    n = round(LightControlConfig().retract_mm / LightControlConfig().retract_step_mm)
    walk = cmds[3 + n:]
    assert walk and all(c.phase == "light_walk" and c.light is not None and not c.is_motion for c in walk)
    assert m.walk is not None and m.pending.startswith("degenerate light") and m.inner.calls == 1


def test_a_cores_own_degenerate_verdict_is_handled_alike():
    """A core that gives up naming a degenerate light (servo) gets light control as the detector's verdicts do."""
    verdict = Command(abort="degenerate light: the core says so", phase="lost")
    ctl, m = wrapped(need=False, core=Stub(need=False, cmd=verdict))
    cmd, m = ctl.decide(obs(), m)
    assert cmd.phase == "light_retract" and m.pending == verdict.abort  # mid-approach: back out first
    ctl, m = wrapped(need=False, core=Stub(need=False, cmd=verdict), light_control=LightControlConfig(mode="off"))
    cmd, _ = ctl.decide(obs(), m)
    assert cmd == verdict
    other = Command(abort="something else", phase="lost")
    ctl, m = wrapped(need=False, core=Stub(need=False, cmd=other))
    assert ctl.decide(obs(), m)[0] == other


def test_first_frame_degenerate_check_spares_a_core_that_never_needs_the_shadow():
    frame = obs(**DEG)
    frame = replace(frame, target_shadow=frame.target.copy())
    cfg = RobustConfig(temporal=TemporalConfig(smooth=False))
    for source, spared in (("auto", True), ("kinematics", True), ("triangulate", False)):
        ctl = RobustController(MetricController(MetricConfig(tip_source=source)), cfg)
        cmd, _ = ctl.decide(frame, ctl.init_memory(RETINAL))
        assert (cmd.abort is None or not cmd.abort.startswith("degenerate light")) is spared, (source, cmd)
    ctl = RobustController(MetricController(MetricConfig(tip_source="auto")), cfg)  # auto triangulates a floating one
    cmd, _ = ctl.decide(frame, ctl.init_memory(FLOATING))  # (the task's kind decides, not the marks)
    assert cmd.abort and cmd.abort.startswith("degenerate light")


def test_a_shadow_beside_the_cannula_while_waiting_for_it_is_a_degenerate_light():
    """Benchmark 321 (paper × learned): the light line 15° off the cannula's, shadow pixels beside the cannula
    20–34 px (at 512) from the tip and no shadow tip while the paper descended blindly to enable it: contact."""
    on = DegenerateConfig(beside_px=80.0)

    def frame(gap, light=(450.0, 335.5)):  # light 80 px off the horizontal cannula line, 300 px ahead: sine 0.26
        return obs(shadow=None, light=light, gap=gap)

    assert degenerate_reason(frame(12.0), DegenerateConfig(beside_px=0.0), need=True, esp=True, waiting=True) is None
    why = degenerate_reason(frame(12.0), on, need=True, esp=True, waiting=True)
    assert why and why.startswith("degenerate light") and "beside the cannula 12.0 px" in why
    assert degenerate_reason(frame(12.0), on, need=True, esp=True, waiting=False) is None  # mid-approach: the shield's
    assert degenerate_reason(frame(50.0), on, need=True, esp=True, waiting=True) is None  # 100 px at 1024 > 80
    assert degenerate_reason(frame(None), on, need=True, esp=True, waiting=True) is None  # no shadow pixels
    assert degenerate_reason(frame(12.0, light=(450.0, 455.5)), on, need=True, esp=True, waiting=True) is None  # 0.62
    with pytest.raises(ControlConfigError, match="beside_px"):
        robust_config_from({"degenerate": {"beside_px": -1.0}})

    ctl, m = wrapped(need=False, core=Stub(need=False, waits=True), degenerate=on,
                     light_control=LightControlConfig(mode="off"))
    cmds = []
    for _ in range(3):
        cmd, m = ctl.decide(frame(12.0), m)
        cmds.append(cmd)
    assert [c.abort is None for c in cmds] == [True, True, False] and "beside the cannula" in cmds[-1].abort


# --------------------------------------------------------------------------- keypoints


def test_a_far_stub_after_the_shadow_was_near_the_tip_is_no_shadow():
    """Benchmark 269 / 290 (paper × learned): a 12 px tip–shadow gap, then a stub tip 57–63 px away that
    shadow_align followed into the retina. A stub that far right after a near shadow is dropped (the core sees no
    shadow); a shadow tip from its cap's full fit is believed."""
    ctl, m = wrapped(need=False, temporal=None)
    stub, full = ShadowQuality.RIM, ShadowQuality.FULL
    near, far = (156.0, 265.0), (170.0, 310.0)  # 11 px and 58 px from the tip (150, 255.5), at 512 px
    _, m = ctl.decide(obs(shadow=far, quality=stub), m)  # no near shadow before it: a far stub is a shadow
    assert m.inner.saw_shadow == (True,) and not m.shadow_near
    _, m = ctl.decide(obs(shadow=near, quality=full), m)  # near the tip
    assert m.shadow_near
    _, m = ctl.decide(obs(shadow=far, quality=stub), m)  # dropped
    assert m.inner.saw_shadow[-1] is False
    _, m = ctl.decide(obs(shadow=near, quality=full), m)
    _, m = ctl.decide(obs(shadow=far, quality=full), m)  # a shadow with its cap measured: believed
    assert m.inner.saw_shadow[-1] is True
    # shadow pixels near the tip (no shadow tip) count as a near shadow too
    ctl, m = wrapped(need=False, temporal=None)
    _, m = ctl.decide(obs(shadow=None, gap=10.0), m)
    _, m = ctl.decide(obs(shadow=far, quality=stub), m)
    assert m.inner.saw_shadow[-1] is False
    # a stub within far_stub_px after a near shadow is kept; the rule off keeps every stub
    for kw, sh in (({}, (158.0, 270.0)), ({"far_stub_px": 0.0}, far)):
        ctl, m = wrapped(need=False, temporal=None, **kw)
        _, m = ctl.decide(obs(shadow=near, quality=full), m)
        _, m = ctl.decide(obs(shadow=sh, quality=stub), m)
        assert m.inner.saw_shadow[-1] is True
    with pytest.raises(ControlConfigError, match="far_stub_px"):
        robust_config_from({"far_stub_px": -1.0})


def test_the_agent_tells_the_filter_the_tasks_kind(monkeypatch):
    """``temporal.retinal_jacobian``: the filter is told whether the target is retinal from the task (the kind the
    surgeon stated), never from the marks."""
    import eyels.control.robust as robust_mod

    seen = []
    real = robust_mod.filter_observation
    monkeypatch.setattr(robust_mod, "filter_observation",
                        lambda cfg, st, o, retinal=False: (seen.append(retinal), real(cfg, st, o, retinal))[1])
    floating = obs()
    on_its_shadow = replace(floating, target_shadow=floating.target.copy())  # marks coincide
    for task, o, want in ((RETINAL, floating, True), (FLOATING, on_its_shadow, False), (RETINAL, on_its_shadow, True)):
        ctl = RobustController(Stub(), RobustConfig(temporal=TemporalConfig()))
        ctl.decide(o, ctl.init_memory(task))
        assert seen.pop() is want


def test_memory_forwards_to_the_cores_memory():
    ctl, m = wrapped()
    assert m.esp == (1.0, 2.0) and m.light_moves == 0 and m.task is FLOATING
    with pytest.raises(AttributeError):
        m.no_such_field


# --------------------------------------------------------------------------- wiring


def test_cores_declare_their_capabilities():
    """No names are checked: each core declares what the agent needs of it."""
    flags = {"paper": (True, True), "servo": (False, True), "metric": (False, False)}  # (uses_esp, moves_light)
    assert set(REGISTRY) == set(flags)
    for name, cls in REGISTRY.items():
        for meth in ("init_memory", "plan", "safety", "act", "needs_shadow", "waits_for_shadow", "commanded"):
            assert callable(getattr(cls, meth)), (name, meth)
        assert (cls.uses_esp, cls.moves_light) == flags[name]
        ctl = make_controller({"name": name})
        assert isinstance(ctl, RobustController) and isinstance(ctl.core, cls) and ctl.name == name
    assert REGISTRY["paper"] is PaperController and REGISTRY["servo"] is ServoController


def test_config_wiring():
    ctl = make_controller({"name": "paper", "robust": {"enabled": False}})
    assert isinstance(ctl, RobustController) and ctl.cfg.enabled is False
    ctl = make_controller({"name": "servo", "robust": {"hold_patience": 7, "light_control": {"mode": "off"}},
                           "shield": {"max_step_mm": 0.25}})
    assert ctl.cfg.hold_patience == 7 and ctl.cfg.light_control.mode == "off" and ctl.shield.max_step_mm == 0.25
    payload, _ = make_payload(compose_config(["controller=servo", "light_control=off"]))
    ctl = make_controller(payload["controller"])
    assert ctl.name == "servo" and ctl.cfg.light_control.mode == "off"
    payload, _ = make_payload(compose_config(["controller=servo"]))
    assert make_controller(payload["controller"]).cfg.light_control.mode == "auto"  # the default
    payload, _ = make_payload(compose_config(["experiment=paper_oracle"]))
    assert make_controller(payload["controller"]).cfg.enabled is False  # the paper's reproduction
    assert make_controller({"name": "paper", "robust": {"temporal": {"enabled": False}}}).cfg.temporal is None
    with pytest.raises(ControlConfigError, match="hold_patience"):
        robust_config_from({"hold_patience": 0})
    with pytest.raises(ControlConfigError, match="unknown controller.robust"):
        robust_config_from({"hold_patiense": 3})
    with pytest.raises(ControlConfigError, match="unknown controller.robust.degenerate"):
        robust_config_from({"degenerate": {"min_sine": 0.2}})
    with pytest.raises(ControlConfigError, match="temporal.enabled"):
        robust_config_from({"temporal": {"enabled": "auto"}})
    with pytest.raises(ControlConfigError, match="controller.shield"):
        make_controller({"name": "paper", "shield": {"max_stepmm": 0.1}})
    with pytest.raises(ControlConfigError, match="max_step_mm"):
        make_controller({"name": "paper", "shield": {"max_step_mm": 5.0}})
    with pytest.raises(ControlConfigError, match="valid names"):
        make_controller({"name": "nope"})


def test_smoothing_is_resolved_from_the_perception():
    """``temporal.smooth`` unset: the keypoint filter on unless the perception's keypoints are exact."""
    base = {"name": "servo", "robust": {"temporal": {"smooth": None}}}
    assert resolve_smooth(base, exact=True)["robust"]["temporal"]["smooth"] is False
    assert resolve_smooth(base, exact=False)["robust"]["temporal"]["smooth"] is True
    assert resolve_smooth({"name": "servo"}, exact=False)["robust"]["temporal"]["smooth"] is True
    set_ = {"name": "servo", "robust": {"temporal": {"smooth": False}}}
    assert resolve_smooth(set_, exact=False)["robust"]["temporal"]["smooth"] is False  # a set value stays
    assert base["robust"]["temporal"]["smooth"] is None  # a new dict
    assert robust_config_from({"temporal": {"smooth": None}}).temporal.smooth is False  # unresolved: exact
    payload, _ = make_payload(compose_config(["controller=servo", "perception.noise_px=1"]))
    assert make_controller(payload["controller"]).cfg.temporal.smooth is True
    payload, _ = make_payload(compose_config(["controller=servo"]))  # the oracle's exact keypoints
    assert make_controller(payload["controller"]).cfg.temporal.smooth is False
