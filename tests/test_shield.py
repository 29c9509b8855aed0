"""The safety shield (eyels.control.shield): every motion held to its limits; the certificate's hidden verdict."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from eyels import geometry as g
from eyels.contracts import Command, Observation
from eyels.control import rcm
from eyels.control.shield import Certificate, Limits, Safety, ShieldConfig, ShieldMemory, apply, certify, limits

SHIELD = ShieldConfig()
JOINTS = (12.0, -5.0, 40.0)
LIGHT, TROCAR = np.array([297.0, 25.0]), np.array([-230.0, 255.0])


def _after(q, cmd: Command) -> tuple[float, float, float]:
    """The joints after ``cmd`` (joints are (r, azimuth, polar), a command's steps (Δr, Δpolar, Δazimuth))."""
    return q[0] + cmd.d_r_mm, q[1] + cmd.d_azimuth_deg, q[2] + cmd.d_polar_deg


# --------------------------------------------------------------------------- apply: the motion bound


_joints = st.tuples(st.floats(3.0, 24.0), st.floats(-180.0, 180.0), st.floats(-30.0, 89.0))
_command = st.builds(Command, d_r_mm=st.floats(-1.0, 1.0), d_polar_deg=st.floats(-6.0, 6.0),
                     d_azimuth_deg=st.floats(-6.0, 6.0), phase=st.just("law"))


@settings(max_examples=400, deadline=None, database=None)
@given(q=_joints, cmd=_command, above=st.floats(-2.0, 5.0), max_down=st.floats(0.0, 3.0),
       max_step=st.floats(0.01, 2.0))
def test_apply_never_ends_below_the_floor_descends_past_max_down_or_steps_past_max_step(q, cmd, above, max_down,
                                                                                       max_step):
    """Joints anywhere in the robot's range, the tip ``above`` mm over the floor, any motion: it ends on or above the
    floor (a tip below it rises towards it by up to a step), descends at most ``max_down`` and steps at most
    ``max_step``."""
    z = float(rcm.tip_offset(q)[2])
    lim = Limits(floor_z=z - above, max_down=max_down, max_step=max_step)
    out = apply(SHIELD, cmd, q, lim)
    dv = rcm.tip_offset(_after(q, out)) - rcm.tip_offset(q)
    if cmd.is_motion:
        assert z + dv[2] >= min(lim.floor_z, z + max_step) - 1e-6
    assert -dv[2] <= max_down + 1e-6
    assert float(np.linalg.norm(dv)) <= max_step + 1e-6
    if out is not cmd:  # cut, never invented: a passed command is the caller's, a cut one is marked
        assert out.phase == "guard"
    else:
        np.testing.assert_allclose(rcm.tip_offset(_after(q, out)), rcm.tip_offset(_after(q, cmd)))


@settings(max_examples=300, deadline=None, database=None)
@given(q=st.tuples(st.floats(3.0, 24.0), st.floats(-180.0, 180.0), st.floats(0.5, 89.0)), cmd=_command,
       above=st.floats(0.0, 5.0), max_down=st.floats(0.0, 3.0), max_step=st.floats(0.1, 2.0))
def test_a_retreat_never_passes_a_descent(q, cmd, above, max_down, max_step):
    """With ``retreat`` no command lowers the tip: a descent becomes a retreat (ΔR out where that raises the tip,
    else a rise), a rise passes within the step bound."""
    z = float(rcm.tip_offset(q)[2])
    lim = Limits(floor_z=z - above, max_down=max_down, max_step=max_step, retreat=True)
    out = apply(SHIELD, cmd, q, lim)
    dv = rcm.tip_offset(_after(q, out)) - rcm.tip_offset(q)
    assert dv[2] >= -1e-9
    assert float(np.linalg.norm(dv)) <= max_step + 1e-6
    asked = rcm.tip_offset(_after(q, cmd)) - rcm.tip_offset(q)
    if asked[2] < 0.0:
        assert out.phase == "shield_retreat" and dv[2] > 0.0


def test_a_retreat_never_descends_with_the_cannula_pointing_up():
    q = (15.0, 10.0, -20.0)  # polar -20°: within the robot's range [-30, 89]°, the tip above its trocar
    z = float(rcm.tip_offset(q)[2])
    lim = Limits(floor_z=z - 1.0, max_down=0.0, max_step=0.5, retreat=True)
    out = apply(SHIELD, Command(d_polar_deg=1.0, phase="law"), q, lim)  # polar up: a descent
    assert rcm.tip_offset(_after(q, out))[2] >= z - 1e-9


def test_verdicts_and_holds_pass_the_shield_unchanged():
    lim = Limits(floor_z=1e9, max_down=0.0, max_step=0.01, retreat=True)
    for cmd in (Command(arrive=True, phase="arrive"), Command(abort="why", phase="lost"), Command(phase="hold")):
        assert apply(SHIELD, cmd, JOINTS, lim) is cmd
    down = Command(d_polar_deg=1.0, phase="law")
    held = apply(SHIELD, down, None, lim)  # no joint readings: the tip's height is unknown, no motion is certified
    assert held.phase == "guard" and not held.is_motion


# --------------------------------------------------------------------------- limits from the certificate


def test_limits_bound_a_descent_by_the_certificate_the_floor_or_refuse_it():
    z = -10.0
    lim = limits(SHIELD, Certificate(h=1.0, visible=True), Safety(), z)
    assert lim.max_down == pytest.approx(SHIELD.descent_frac * 1.0) and not lim.retreat
    # a floor nearer than the certificate governs too
    lim = limits(SHIELD, Certificate(h=1.0, visible=True), Safety(z - 0.2), z)
    assert lim.max_down == pytest.approx(SHIELD.descent_frac * 0.2) and lim.floor_z == z - 0.2
    # the shadow hidden by design (no certificate): the floor alone; without that, no certificate, no descent
    lim = limits(SHIELD, Certificate(h=0.0), Safety(z - 0.6, expect_hidden=True), z)
    assert lim.max_down == pytest.approx(SHIELD.descent_frac * 0.6)
    assert limits(SHIELD, Certificate(h=0.0), Safety(z - 0.6), z).max_down == 0.0
    # hidden under the cannula: a retreat; the cannula not seen: nothing moves down
    lim = limits(SHIELD, Certificate(h=2.0, hidden=True), Safety(), z)
    assert lim.retreat and lim.max_down == 0.0
    assert limits(SHIELD, Certificate(), Safety(), None).max_down == 0.0


# --------------------------------------------------------------------------- certify: hidden under the cannula


def _frame(tip, shadow=None, joints=JOINTS, gap_px=None) -> Observation:
    tip = np.asarray(tip, float)
    return Observation(size=512, tip=tip, tip_dir=np.array([1.0, 0.0]),
                       shadow_tip=None if shadow is None else np.asarray(shadow, float),
                       shadow_dir=None if shadow is None else np.array([1.0, 0.0]),
                       target=np.array([260.0, 280.0]), target_shadow=np.array([300.0, 330.0]), light_tip=LIGHT,
                       trocar=TROCAR, joints=joints, shadow_gap_px=gap_px)


def _lowered(q, dz: float):
    dr, dp, dh = rcm.joint_step(q, np.array([0.0, 0.0, -dz]))
    return q[0] + dr, q[1] + dh, q[2] + dp


TIP = np.array([255.0, 200.0])
U = g.unit_2d(TIP - LIGHT)


@pytest.mark.parametrize("hidden_height_mm,hidden", [(1.0, True), (0.2, True), (0.1, False), (0.05, False)])
def test_a_shadow_last_seen_at_the_tip_hides_under_the_cannula_only_while_dead_reckoning_puts_the_tip_low(
        hidden_height_mm, hidden):
    """The shadow seen 10 px (at 512) beyond the tip along the light line certifies 10 / 60 = 0.167 mm; 0.05 mm lower
    and gone, dead reckoning certifies 0.117 mm: hidden under the cannula below ``hidden_height_mm``, else not."""
    cfg = dataclasses.replace(SHIELD, hidden_height_mm=hidden_height_mm).validate()
    cert, mem = certify(cfg, ShieldMemory(), _frame(TIP, TIP + 10.0 * U))
    assert cert.visible and not cert.hidden and cert.h == pytest.approx(10.0 / 60.0)
    cert, mem = certify(cfg, mem, _frame(TIP, None, _lowered(JOINTS, 0.05)))
    assert not cert.visible and cert.h == pytest.approx(10.0 / 60.0 - 0.05, abs=1e-9)
    assert cert.hidden is hidden
    # the limits follow: a retreat, or a descent within the dead-reckoned certificate
    lim = limits(cfg, cert, Safety(), float(rcm.tip_offset(_lowered(JOINTS, 0.05))[2]))
    assert lim.retreat is hidden
    assert lim.max_down == (0.0 if hidden else pytest.approx(cfg.descent_frac * cert.h))


def test_a_shadow_last_seen_far_from_the_tip_is_not_hiding_under_it():
    cfg = dataclasses.replace(SHIELD, hidden_height_mm=20.0).validate()
    _, mem = certify(cfg, ShieldMemory(), _frame(TIP, TIP + 120.0 * U))  # 120 px: beyond 3 occlusion radii
    cert, _ = certify(cfg, mem, _frame(TIP, None, _lowered(JOINTS, 0.05)))
    assert not cert.hidden and cert.h == pytest.approx(2.0 - 0.05)


@pytest.mark.parametrize("gap_px,hidden", [(10.0, True), (30.0, False)])
def test_shadow_pixels_merged_with_an_unmeasured_tip_are_hidden_even_before_any_shadow_was_seen(gap_px, hidden):
    cert, _ = certify(SHIELD, ShieldMemory(), _frame(TIP, gap_px=gap_px))  # shadow_gap_px 40 at 1024: 20 at 512
    assert cert.hidden is hidden and not cert.visible
    assert cert.h > 0.0  # (the rim's certificate: the tip is mid-field)


def test_dead_reckoning_certifies_the_last_visible_height_less_the_descent_since():
    _, mem = certify(SHIELD, ShieldMemory(), _frame(TIP, TIP + 60.0 * U))  # 1 mm certified
    q = _lowered(JOINTS, 0.3)
    cert, mem = certify(SHIELD, mem, _frame(TIP, None, q))
    assert cert.h == pytest.approx(0.7, abs=1e-9) and not cert.hidden
    # never seen: the rim's certificate alone (the shadow would show before the field's rim along the light line)
    rim, _ = certify(SHIELD, ShieldMemory(), _frame(TIP, None, q))
    d_exit = g.ray_exit_distance(TIP, U, 255.5, 0.95 * 256.0)
    assert rim.h == pytest.approx(d_exit / 60.0) and rim.h > 2.0
    assert math.isfinite(cert.h)


@pytest.mark.parametrize("slope", [0.0, 1.0])
def test_dead_reckoning_takes_the_retinas_rise_under_a_sideways_move(slope):
    """Moved 0.3 mm sideways at the same height since the shadow certified 2 mm: the retina may have risen
    ``retina_slope`` × 0.3 mm under the tip."""
    cfg = dataclasses.replace(SHIELD, retina_slope=slope).validate()
    _, mem = certify(cfg, ShieldMemory(), _frame(TIP, TIP + 120.0 * U))
    dr, dp, dh = rcm.joint_step(JOINTS, np.array([0.3, 0.0, 0.0]))
    cert, _ = certify(cfg, mem, _frame(TIP, None, (JOINTS[0] + dr, JOINTS[1] + dh, JOINTS[2] + dp)))
    assert cert.h == pytest.approx(2.0 - slope * 0.3, abs=1e-9)
