"""RobustController: holds (never a blind motion), lost with a reason, gating, the degenerate detector, wiring."""

from dataclasses import dataclass, replace

import numpy as np
import pytest

from eyels.closed_loop import compose_config
from eyels.runner import make_payload
from eyels.control.base import ControlConfigError
from eyels.control.registry import make_controller
from eyels.contracts import Command
from eyels.control.robust import (DegenerateConfig, RobustConfig, RobustController, degenerate_reason,
                                  needs_shadow, resolve_auto, robust_config_from, target_degenerate)
from eyels.contracts import Observation
from eyels.perception.temporal import TemporalConfig

SIZE = 512
TROCAR = np.array([-240.0, 255.5])


def obs(tip=(150.0, 255.5), shadow=(200.0, 300.0), light=(300.0, 20.0), target=(300.0, 260.0), joints=(10.0, 0.0, 40.0)):
    """A normal frame: the light tip far off the cannula's image line (trocar → tip is horizontal)."""
    return Observation(size=SIZE, tip=None if tip is None else np.array(tip, float),
                       tip_dir=None if tip is None else np.array([1.0, 0.0]),
                       shadow_tip=None if shadow is None else np.array(shadow, float),
                       shadow_dir=None if shadow is None else np.array([0.6, 0.8]),
                       target=np.array(target, float), target_shadow=np.array(target, float) + [10.0, 20.0],
                       light_tip=np.array(light, float), trocar=TROCAR, joints=joints)


@dataclass(frozen=True)
class Mem:
    calls: int = 0
    shadow_seen: bool = False
    esp: tuple | None = (1.0, 2.0)


class Stub:
    """Always moves ΔV down; counts its calls; needs the shadow once seen (an own ``needs_shadow``)."""

    name = "stub"

    def __init__(self, need: bool = True):
        self.need = need

    def init_memory(self, o):
        return Mem()

    def decide(self, o, m):
        return Command(d_polar_deg=0.5, phase="move"), replace(m, calls=m.calls + 1,
                                                              shadow_seen=m.shadow_seen or o.shadow_visible)

    def needs_shadow(self, m):
        return self.need and m.shadow_seen


def wrapped(need=True, **kw):
    cfg = RobustConfig(temporal=TemporalConfig(smooth=False), **kw)
    return RobustController(Stub(need), cfg)


def test_missing_needed_shadow_holds_then_lost():
    ctl = wrapped(hold_patience=4)
    m = ctl.init_memory(obs())
    cmd, m = ctl.decide(obs(), m)
    assert cmd.is_motion and m.inner.calls == 1
    cmds = []
    for _ in range(4):
        cmd, m = ctl.decide(obs(shadow=None), m)
        cmds.append(cmd)
    assert [c.is_motion for c in cmds] == [False] * 4 and m.inner.calls == 1  # held: the inner never saw them
    assert cmds[-1].abort and "cannula shadow missing for 4 frames" in cmds[-1].abort
    assert all(c.abort is None for c in cmds[:-1])


def test_shadow_not_needed_passes_through_and_hold_resets():
    ctl = wrapped(need=False, hold_patience=3)
    m = ctl.init_memory(obs())
    _, m = ctl.decide(obs(), m)
    cmd, m = ctl.decide(obs(shadow=None), m)
    assert cmd.is_motion and m.inner.calls == 2
    ctl = wrapped(hold_patience=3)
    m = ctl.init_memory(obs())
    _, m = ctl.decide(obs(), m)
    for k in range(5):  # missing, missing, back, missing, missing: never 3 in a row
        cmd, m = ctl.decide(obs(shadow=None if k != 2 else (200.0, 300.0)), m)
        assert cmd.abort is None


def test_missing_cannula_holds_then_lost_and_gate_rejection_holds():
    ctl = wrapped(hold_patience=2)
    m = ctl.init_memory(obs())
    _, m = ctl.decide(obs(), m)
    cmd, m = ctl.decide(obs(tip=(400.0, 255.5)), m)  # a 250 px jump after ΔV 0.5°: rejected → hold
    assert not cmd.is_motion and cmd.abort is None and m.rejections == 1
    cmd, m = ctl.decide(obs(tip=None), m)
    assert cmd.abort and "cannula not visible for 2 frames" in cmd.abort


def test_shadow_guard_backs_out_when_shadow_pixels_touch_an_unmeasured_tip():
    ctl = wrapped(need=False, shadow_guard_px=40.0, shadow_guard_mm=0.1)
    m = ctl.init_memory(obs())

    def with_gap(gap, shadow=None):
        return replace(obs(shadow=shadow), info={"shadow_gap_px": gap})

    cmd, m = ctl.decide(with_gap(8.0), m)  # 8 px at 512 px < 20: the inner's ΔV down becomes ΔR out
    assert cmd.phase == "shadow_guard" and cmd.d_r_mm == pytest.approx(-0.1) and cmd.d_polar_deg == 0.0
    cmd, m = ctl.decide(with_gap(30.0), m)  # farther than the guard: the inner's command passes
    assert cmd.phase == "move" and cmd.d_polar_deg == 0.5
    cmd, m = ctl.decide(with_gap(8.0, shadow=(200.0, 300.0)), m)  # a measured shadow tip: the inner decides
    assert cmd.phase == "move"
    cmd, m = ctl.decide(obs(shadow=None), m)  # no pixel information (oracle): unchanged
    assert cmd.phase == "move"
    off = wrapped(need=False, shadow_guard_px=0.0)
    cmd, _ = off.decide(with_gap(1.0), off.init_memory(obs()))
    assert cmd.phase == "move"
    own = wrapped(need=False)
    own.inner.own_retina_guard = True  # servo, metric: their own guard; the wrapper leaves them alone
    cmd, _ = own.decide(with_gap(1.0), own.init_memory(obs()))
    assert cmd.phase == "move"
    with pytest.raises(ControlConfigError, match="shadow_guard_mm"):
        RobustConfig(shadow_guard_mm=0.0).validate()
    # latched: once fired, descents stay refused (no pixels needed) until a shadow tip is measured again
    lat = wrapped(need=False, shadow_guard_latch=True)
    m = lat.init_memory(obs())
    cmd, m = lat.decide(with_gap(8.0), m)
    assert cmd.phase == "shadow_guard" and m.guard_latched
    cmd, m = lat.decide(obs(shadow=None), m)  # no shadow pixels now: still refused
    assert cmd.phase == "shadow_guard"
    cmd, m = lat.decide(obs(), m)  # a shadow tip: released
    assert cmd.phase == "move" and not m.guard_latched
    cmd, m = ctl.decide(obs(shadow=None), ctl.init_memory(obs()))  # unlatched (default): passes
    assert cmd.phase == "move"


def test_shadow_last_seen_at_the_rim_is_left_to_the_inner_controller():
    ctl = wrapped(hold_patience=2)
    m = ctl.init_memory(obs())
    _, m = ctl.decide(obs(shadow=(255.5, 255.5 + 240.0)), m)  # 3 px inside the field-of-view rim
    cmd, m = ctl.decide(obs(shadow=None), m)
    assert cmd.is_motion and m.inner.calls == 2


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
    # light behind the trocar: p_esp ill-defined (esp users only)
    behind = obs(light=(-300.0, 255.0), target=(300.0, 254.0))
    assert target_degenerate(behind, cfg, esp=True) and target_degenerate(behind, cfg, esp=False) is None
    esp_bad = obs(shadow=(200.0, 300.0), light=(300.0, 20.0), target=(300.0, 260.0))
    esp_bad = replace(esp_bad, shadow_dir=np.array([0.0, 1.0]))  # parallel to l_lp→t (vertical)
    assert "p_esp ill-defined" in degenerate_reason(esp_bad, cfg, need=True, esp=True)


def test_wrapper_stops_a_degenerate_light_on_the_first_frame():
    ctl = wrapped()
    m = ctl.init_memory(obs())
    cmd, m = ctl.decide(obs(light=(450.0, 258.0), target=(300.0, 256.0)), m)
    assert cmd.abort and cmd.abort.startswith("degenerate light") and m.inner.calls == 0


def test_first_frame_degenerate_check_spares_a_controller_that_never_needs_the_shadow():
    frame = obs(light=(450.0, 258.0), target=(300.0, 256.0))  # degenerate at the target, as above
    frame = replace(frame, target_shadow=frame.target.copy())  # marked on the target itself: a retinal target
    cfg = RobustConfig(temporal=TemporalConfig(smooth=False))
    for source, spared in (("auto", True), ("kinematics", True), ("triangulate", False)):
        ctl = RobustController(make_controller({"name": "metric", "tip_source": source}), cfg)
        cmd, _ = ctl.decide(frame, ctl.init_memory(frame))
        assert (cmd.abort is None or not cmd.abort.startswith("degenerate light")) is spared, (source, cmd)
    floating = replace(frame, target_shadow=frame.target + [10.0, 20.0])  # auto triangulates a floating target
    ctl = RobustController(make_controller({"name": "metric", "tip_source": "auto"}), cfg)
    cmd, _ = ctl.decide(floating, ctl.init_memory(floating))
    assert cmd.abort and cmd.abort.startswith("degenerate light")


def test_memory_forwards_to_the_inner_memory():
    ctl = wrapped()
    m = ctl.init_memory(obs())
    assert m.esp == (1.0, 2.0) and m.light_moves == 0
    with pytest.raises(AttributeError):
        m.no_such_field


def test_needs_shadow_adapters_for_paper_and_servo():
    paper = make_controller({"name": "paper"})
    from eyels.control.paper import PaperMemory

    assert needs_shadow(paper, PaperMemory(shadow_seen=True, last_shadow_gap_px=200.0), obs(), True)
    assert not needs_shadow(paper, PaperMemory(shadow_seen=True, last_shadow_gap_px=5.0), obs(), True)
    assert not needs_shadow(paper, PaperMemory(), obs(), False)
    servo = make_controller({"name": "servo"})
    from eyels.control.servo import ServoMemory

    if getattr(servo.cfg, "dead_reckoning", False):  # servo certifies its own way without the shadow
        assert not needs_shadow(servo, ServoMemory(shadow_seen=True, phase="slide", last_gap=200.0), obs(), True)
        servo = make_controller({"name": "servo", "dead_reckoning": False})

    assert not needs_shadow(servo, ServoMemory(shadow_seen=True, phase="endgame"), obs(), True)
    assert not needs_shadow(servo, ServoMemory(shadow_seen=True, phase="slide", near_end=True), obs(), True)
    assert needs_shadow(servo, ServoMemory(shadow_seen=True, phase="slide", last_gap=200.0), obs(), True)


def test_config_wiring_and_auto():
    assert isinstance(make_controller({"name": "paper", "robust": {"enabled": True}}), RobustController)
    assert not isinstance(make_controller({"name": "paper", "robust": {"enabled": "auto"}}), RobustController)
    d = resolve_auto({"name": "paper", "robust": {"enabled": "auto"}}, {"_target_": "x.LearnedPerception"})
    assert d["robust"]["enabled"] is True
    d = resolve_auto({"name": "paper", "robust": {"enabled": "auto"}}, {"_target_": "x.OraclePerception"})
    assert d["robust"]["enabled"] is False
    payload, _ = make_payload(compose_config(["controller=servo", "light_control=auto"]))
    ctl = make_controller(payload["controller"])
    assert isinstance(ctl, RobustController) and ctl.name == "servo" and ctl.cfg.light.mode == "auto"
    payload, _ = make_payload(compose_config([]))
    assert not isinstance(make_controller(payload["controller"]), RobustController)  # oracle: unchanged
    with pytest.raises(ControlConfigError, match="hold_patience"):
        robust_config_from({"hold_patience": 0})
    with pytest.raises(ControlConfigError, match="unknown controller.robust"):
        robust_config_from({"hold_patiense": 3})
    with pytest.raises(ControlConfigError, match="light_control=auto needs"):
        robust_config_from({"enabled": False, "light_control": {"mode": "auto"}})


def test_smoothing_auto_follows_the_perception():
    rb = {"enabled": "auto", "temporal": {"smooth": "auto"}}
    exact = resolve_auto({"name": "servo", "robust": rb}, {"_target_": "a.OraclePerception", "noise_px": 0.0})
    noisy = resolve_auto({"name": "servo", "robust": rb}, {"_target_": "a.OraclePerception", "noise_px": 2.0})
    learned = resolve_auto({"name": "servo", "robust": rb}, {"_target_": "a.LearnedPerception"})
    assert exact["robust"]["temporal"]["smooth"] is False and noisy["robust"]["temporal"]["smooth"] is True
    assert learned["robust"]["temporal"]["smooth"] is True and learned["robust"]["enabled"] is True
    payload, _ = make_payload(compose_config(["controller=servo", "robust=on", "perception.noise_px=1"]))
    assert make_controller(payload["controller"]).cfg.temporal.smooth is True


def test_a_far_stub_after_the_shadow_was_near_the_tip_is_no_shadow():
    """Benchmark 269 / 290 (paper × learned): a 12 px tip–shadow gap, then a stub tip 57–63 px away that
    shadow_align followed into the retina. After a near shadow such a stub is dropped and the guard latched."""
    ctl = wrapped(need=False, shadow_guard_px=40.0, shadow_guard_latch=True, shadow_guard_stub_px=80.0)
    m = ctl.init_memory(obs())

    def frame(shadow, stub):
        return replace(obs(shadow=shadow), info={"shadow_stub": stub})

    near, far = (156.0, 265.0), (170.0, 310.0)  # 11 px and 58 px from the tip (150, 255.5), at 512 px
    cmd, m = ctl.decide(frame(far, True), m)  # no near shadow before it: a far stub is a shadow
    assert cmd.phase == "move" and m.inner.calls == 1 and not m.guard_latched and not m.shadow_near
    cmd, m = ctl.decide(frame(near, False), m)  # near the tip
    assert cmd.phase == "move" and m.shadow_near
    cmd, m = ctl.decide(frame(far, True), m)  # dropped: the guard latched turns ΔV down into ΔR out
    assert cmd.phase == "shadow_guard" and m.guard_latched
    cmd, m = ctl.decide(frame(far, True), m)  # latched: still none
    assert cmd.phase == "shadow_guard"
    cmd, m = ctl.decide(frame(far, False), m)  # a shadow with its cap measured: believed, the latch released
    assert cmd.phase == "move" and not m.guard_latched
    # a stub within the bound after a near shadow is kept; the rule off keeps every stub
    for c, sh in ((ctl, (158.0, 270.0)), (wrapped(need=False, shadow_guard_latch=True), far)):
        m = c.init_memory(obs())
        _, m = c.decide(frame(near, False), m)
        cmd, m = c.decide(frame(sh, True), m)
        assert cmd.phase == "move" and not m.guard_latched
    with pytest.raises(ControlConfigError, match="shadow_guard_stub_px"):
        RobustConfig(shadow_guard_stub_px=-1.0).validate()


def test_a_shadow_beside_the_cannula_while_waiting_for_it_is_a_degenerate_light():
    """Benchmark 321 (paper × learned): the light line 15° off the cannula's, shadow pixels beside the cannula
    20–34 px (at 512) from the tip and no shadow tip while the paper descended blindly to enable it: contact."""
    on = DegenerateConfig(beside_px=80.0)

    def frame(gap, light=(450.0, 335.5)):  # light 80 px off the horizontal cannula line, 300 px ahead: sine 0.26
        return replace(obs(shadow=None, light=light), info={"shadow_gap_px": gap})

    assert degenerate_reason(frame(12.0), DegenerateConfig(), need=True, esp=True, waiting=True) is None  # 0.26 > 0.25
    why = degenerate_reason(frame(12.0), on, need=True, esp=True, waiting=True)
    assert why and why.startswith("degenerate light") and "beside the cannula 12.0 px" in why
    assert degenerate_reason(frame(12.0), on, need=True, esp=True, waiting=False) is None  # mid-approach: the guard's
    assert degenerate_reason(frame(50.0), on, need=True, esp=True, waiting=True) is None  # 100 px at 1024 > 80
    assert degenerate_reason(frame(None), on, need=True, esp=True, waiting=True) is None  # no shadow pixels
    assert degenerate_reason(frame(12.0, light=(450.0, 455.5)), on, need=True, esp=True, waiting=True) is None  # 0.62
    with pytest.raises(ControlConfigError, match="beside_px"):
        DegenerateConfig(beside_px=-1.0).validate()

    class Waiting(Stub):
        def waits_for_shadow(self, m):
            return True

    ctl = RobustController(Waiting(need=False), RobustConfig(temporal=TemporalConfig(smooth=False), degenerate=on))
    m = ctl.init_memory(obs())
    cmds = []
    for _ in range(3):
        cmd, m = ctl.decide(frame(12.0), m)
        cmds.append(cmd)
    assert [c.abort is None for c in cmds] == [True, True, False] and "beside the cannula" in cmds[-1].abort


def test_the_wrapper_tells_the_filter_whether_the_hand_marks_are_retinal(monkeypatch):
    """``temporal.retinal_jacobian``: the wrapper judges the target retinal from the hand marks (target and target
    shadow within the inner controller's ``retinal_px``), as servo does; with ``same`` it does not ask."""
    import eyels.control.robust as robust_mod

    seen = []
    real = robust_mod.filter_observation
    monkeypatch.setattr(robust_mod, "filter_observation",
                        lambda cfg, st, o, retinal=False: (seen.append(retinal), real(cfg, st, o, retinal))[1])
    floating = obs()
    retinal = replace(floating, target_shadow=floating.target + 0.2)  # 0.3 px apart: 0.6 at 1024
    for tcfg, o, want in ((TemporalConfig(retinal_jacobian="joints", jacobian="tip"), retinal, True),
                          (TemporalConfig(retinal_jacobian="joints", jacobian="tip"), floating, False),
                          (TemporalConfig(jacobian="tip"), retinal, False)):
        ctl = RobustController(Stub(), RobustConfig(temporal=tcfg))
        ctl.decide(o, ctl.init_memory(o))
        assert seen.pop() is want
