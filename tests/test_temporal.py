"""Temporal keypoint filter: the command-bound gate, reacquisition, latency, the Kalman filter."""

import math

import numpy as np
import pytest

from eyels.contracts import Observation
from eyels.perception.temporal import (FilterState, TemporalConfig, TemporalConfigError, filter_observation,
                                       frame_bounds_px, record_command, temporal_config_from, tip_motion_bound_mm)

SIZE = 512
RAW = TemporalConfig(smooth=False)


def obs(tip=(100.0, 200.0), shadow=(150.0, 260.0), joints=(10.0, 0.0, 40.0)):
    return Observation(size=SIZE, tip=None if tip is None else np.array(tip, float),
                       tip_dir=None if tip is None else np.array([1.0, 0.0]),
                       shadow_tip=None if shadow is None else np.array(shadow, float),
                       shadow_dir=None if shadow is None else np.array([1.0, 0.0]),
                       target=np.array([300.0, 250.0]), target_shadow=np.array([320.0, 280.0]),
                       light_tip=np.array([300.0, 20.0]), trocar=np.array([-240.0, 255.5]), joints=joints)


def step(cfg, state, o, cmd=(0.0, 0.0, 0.0), retinal=False):
    out, state, ev = filter_observation(cfg, state, o, retinal)
    return out, record_command(cfg, state, *cmd), ev


def test_motion_bound_of_a_step():
    assert tip_motion_bound_mm(0.5, 0.0, 0.0, 10.0) == pytest.approx(0.5)
    assert tip_motion_bound_mm(0.0, 1.0, 0.0, 10.0) == pytest.approx(10.0 * math.pi / 180.0)
    assert tip_motion_bound_mm(-0.1, 0.0, -0.5, 10.0) == pytest.approx(0.1 + 10.1 * 0.5 * math.pi / 180.0)


def test_gate_rejects_a_jump_a_hold_cannot_explain():
    st = FilterState()
    out, st, ev = step(RAW, st, obs())  # first frame: accepted, then a hold (no motion)
    assert out.tip is not None and not ev
    out, st, ev = step(RAW, st, obs(tip=(130.0, 200.0)))  # 30 px after a hold: slack is 6 px at 512
    assert out.tip is None and out.tip_dir is None and "tip" in ev and "tip" in out.info["gate"]
    assert out.shadow_tip is not None  # the shadow did not jump


def test_gate_accepts_a_jump_the_last_command_explains():
    cfg = TemporalConfig(smooth=False, history=1)  # no latency allowance: only the last command counts
    st = FilterState()
    _, st, _ = step(cfg, st, obs(), cmd=(0.5, 0.0, 0.0))  # ΔR 0.5 mm → ≤ 1.5·100·0.5·0.5 = 37.5 px + 6 px slack
    out, st, ev = step(cfg, st, obs(tip=(140.0, 200.0)))
    assert out.tip is not None and out.tip[0] == pytest.approx(140.0) and not ev
    out, st, ev = step(cfg, st, obs(tip=(190.0, 200.0)))  # 50 px after a hold: rejected
    assert out.tip is None
    out, st, ev = step(cfg, st, obs(tip=(141.0, 200.0)), cmd=(0.0, 1.0, 0.0))  # back where it was: accepted
    assert out.tip is not None
    out, st, ev = step(cfg, st, obs(tip=(141.0, 170.0)))  # ΔV 1° at r = 10 mm: ≤ 1.5·100·0.5·0.175 ≈ 13 + 6 px
    assert out.tip is not None


def test_bound_covers_latency_and_accumulates_while_rejected():
    st = FilterState()
    _, st, _ = step(RAW, st, obs(), cmd=(0.5, 0.0, 0.0))
    _, st, _ = step(RAW, st, obs())
    out, st, _ = step(RAW, st, obs(tip=(135.0, 200.0)))  # the ΔR two frames back (latency 1) still explains it
    assert out.tip is not None
    b_tip, b_sh = frame_bounds_px(RAW, FilterState(commands=((0.5, 0.0, 0.0),)), obs())
    assert b_tip == pytest.approx(37.5) and b_sh > b_tip


def test_persistent_measurement_is_reacquired():
    cfg = TemporalConfig(smooth=False, reacquire_frames=3)
    st = FilterState()
    _, st, _ = step(cfg, st, obs())
    seen = []
    for _ in range(3):
        out, st, _ = step(cfg, st, obs(tip=(160.0, 200.0)))
        seen.append(out.tip is not None)
    assert seen == [False, False, True]


def test_missing_keypoint_stays_missing_and_never_guessed():
    st = FilterState()
    _, st, _ = step(RAW, st, obs())
    out, st, ev = step(RAW, st, obs(shadow=None))
    assert out.shadow_tip is None and not ev


def test_kalman_filter_reduces_noise_and_follows_motion():
    cfg = TemporalConfig(smooth=True, jacobian="joints")  # J below is over the joints (the default learns over the tip)
    rng = np.random.default_rng(3)
    J = np.array([[40.0, 0.0, 2.0], [0.0, -3.0, 1.5]])  # px per (mm, deg, deg)
    q = np.array([10.0, 0.0, 40.0])
    x0 = np.array([100.0, 200.0])
    st = FilterState()
    raw_err, filt_err = [], []
    for k in range(120):
        dq = rng.uniform(-1, 1, 3) * np.array([0.3, 0.5, 0.5]) if k < 60 else np.zeros(3)  # move, then hold
        q = q + dq
        true = x0 + J @ (q - np.array([10.0, 0.0, 40.0]))
        z = true + rng.normal(0.0, 1.0, 2)
        out, st, _ = step(cfg, st, obs(tip=tuple(z), joints=tuple(q)), cmd=(dq[0], dq[2], dq[1]))
        if k >= 80:
            raw_err.append(np.hypot(*(z - true)))
            filt_err.append(np.hypot(*(out.tip - true)))
    assert np.mean(filt_err) < 0.5 * np.mean(raw_err)
    Jhat = np.array(st.tip.J).reshape(2, 3)
    assert np.allclose(Jhat[:, 0], J[:, 0], atol=8.0)  # the learned image Jacobian's r column


def test_config_validation_names_the_key():
    with pytest.raises(TemporalConfigError, match="slack_px"):
        temporal_config_from({"slack_px": -1})
    with pytest.raises(TemporalConfigError, match="unknown temporal"):
        temporal_config_from({"slak_px": 3})
    with pytest.raises(TemporalConfigError, match="history"):
        temporal_config_from({"history": 1.5})
    assert temporal_config_from({"history": 4, "smooth": False}) == TemporalConfig(history=4, smooth=False)
    with pytest.raises(TemporalConfigError, match="smooth"):
        temporal_config_from({"smooth": "auto"})  # unset is None, never a string
    with pytest.raises(TemporalConfigError, match="smooth_shadow"):
        temporal_config_from({"smooth_shadow": None})  # only smooth may stay unset


def test_smooth_unset_by_default_and_unresolved_it_filters_nothing():
    """``smooth`` None: the closed loop resolves it from the perception (eyels.control.robust.resolve_smooth); left
    unresolved it gates like ``smooth=False`` and never filters (no Jacobian learned, the measurement passes)."""
    assert TemporalConfig().smooth is None and temporal_config_from({}).smooth is None
    assert temporal_config_from({"smooth": None}).smooth is None
    assert TemporalConfig().jacobian == "tip" and TemporalConfig().retinal_jacobian == "joints"
    rng = np.random.default_rng(4)
    outs = {}
    for smooth in (None, False, True):
        cfg, st, q, got = TemporalConfig(smooth=smooth), FilterState(), np.array([10.0, 0.0, 40.0]), []
        for k in range(40):
            dq = np.array([0.05, 0.2, 0.1]) * (1 if k % 2 else -1)
            q = q + dq
            z = np.array([100.0, 200.0]) + [30.0 * (q[0] - 10.0), 2.0 * q[2] - 80.0] + rng.normal(0.0, 1.0, 2)
            out, st, _ = step(cfg, st, obs(tip=tuple(z), joints=tuple(q)), cmd=(dq[0], dq[2], dq[1]))
            got.append(np.abs(out.tip - z).max())
        outs[smooth] = (max(got), st.tip.J)
    assert outs[None] == (0.0, None) and outs[False] == (0.0, None)  # raw: the measurement itself
    assert outs[True][0] > 0.0 and outs[True][1] is not None  # the filter moves it, and learns J


def _descent_lag(jacobian: str, retinal_jacobian: str = "same", retinal: bool = False) -> float:
    """Mean |filtered − measured| (px) over descent steps along a light-ray-like direction, after lateral probing;
    the image is an affine camera of the tip's offset (exactly linear in mm, not in the joints)."""
    from eyels.control import rcm
    cfg = TemporalConfig(smooth=True, jacobian=jacobian, retinal_jacobian=retinal_jacobian)
    M = np.array([[22.0, 0.0, 1.0], [0.0, -22.0, 0.5]])  # px per mm of the tip's offset
    rng = np.random.default_rng(5)
    q = (20.0, 5.0, 40.0)
    st = FilterState()
    lags = []
    for k in range(60):
        if k < 30:  # lateral probing moves
            dv = np.append(rng.uniform(-0.3, 0.3, 2), 0.0)
        else:  # descend along a steep ray: mostly down, a little sideways (0.5 mm steps)
            dv = 0.5 * np.array([0.35, 0.2, -0.9]) / np.linalg.norm([0.35, 0.2, -0.9])
        dr, dpol, daz = rcm.joint_step(q, dv)
        q = (q[0] + dr, q[1] + daz, q[2] + dpol)
        z = np.array([200.0, 300.0]) + M @ rcm.tip_offset(q)
        out, st, _ = step(cfg, st, obs(tip=tuple(z), joints=q), cmd=(dr, dpol, daz), retinal=retinal)
        if k >= 36:
            lags.append(float(np.hypot(*(out.tip - z))))
    return float(np.mean(lags))


def test_tip_space_jacobian_follows_a_descent_the_joint_space_one_lags():
    tip, joints = _descent_lag("tip"), _descent_lag("joints")
    assert tip < 0.05
    assert joints > 4.0 * tip
    with pytest.raises(TemporalConfigError, match="jacobian"):
        temporal_config_from({"jacobian": "pixels"})


def test_retinal_jacobian_applies_to_retinal_targets_only():
    tip, joints = _descent_lag("tip"), _descent_lag("joints")
    assert _descent_lag("tip", "joints", retinal=True) == pytest.approx(joints)  # a retinal target: its own choice
    assert _descent_lag("tip", "joints", retinal=False) == pytest.approx(tip)  # a floating one: jacobian
    assert _descent_lag("joints", "tip", retinal=True) == pytest.approx(tip)
    assert _descent_lag("tip", "same", retinal=True) == pytest.approx(tip)  # same: jacobian for both
    with pytest.raises(TemporalConfigError, match="retinal_jacobian"):
        temporal_config_from({"retinal_jacobian": "retina"})
