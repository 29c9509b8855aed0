"""The simulated RCM robot: fixed trocar, joint limits, noise, backlash, latency, config checks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from eyels import geometry as g
from eyels.contracts import Command
from eyels.sim.robot import JointLimits, RobotConfigError, SimRobot, robot_config_from

RCM = (-10.392304845413264, 0.0, 6.0)
POSE = g.Pose(11.0, -3.0, 51.0)


def test_tip_matches_geometry_and_rcm_stays_fixed():
    rob = SimRobot(RCM, POSE)
    rng = np.random.default_rng(0)
    for _ in range(50):
        rob.move(Command(d_r_mm=float(rng.choice([-0.067, 0.067])), d_polar_deg=float(rng.choice([-0.5, 0.5])),
                         d_azimuth_deg=float(rng.choice([-0.5, 0.0, 0.5]))))
        tip = np.array(rob.tip())
        np.testing.assert_allclose(tip, g.tip_position(np.asarray(RCM), rob.pose), atol=1e-12)
        assert math.dist(tip, RCM) == pytest.approx(rob.joints()[0])
    assert rob.rcm == RCM


def test_steps_add_exactly_without_noise():
    rob = SimRobot(RCM, POSE)
    rob.move(Command(d_r_mm=0.067, d_polar_deg=0.5, d_azimuth_deg=-0.5))
    assert rob.joints() == pytest.approx((11.067, -3.5, 51.5))


def test_joint_limits_clamp_and_are_counted():
    rob = SimRobot(RCM, g.Pose(1.0, 0.0, 88.8), JointLimits(r_min_mm=0.9, r_max_mm=5.0, polar_max_deg=89.0))
    rob.move(Command(d_r_mm=-0.067, d_polar_deg=0.5))
    rob.move(Command(d_r_mm=-0.067, d_polar_deg=0.5))
    r, _, p = rob.joints()
    assert r == pytest.approx(0.9) and p == pytest.approx(89.0) and rob.clamped_steps == 2
    rob.move(Command(d_r_mm=10.0))
    assert rob.joints()[0] == pytest.approx(5.0)


def test_noise_is_seeded_and_relative():
    a = SimRobot(RCM, POSE, noise_frac=0.2, rng=np.random.default_rng(5))
    b = SimRobot(RCM, POSE, noise_frac=0.2, rng=np.random.default_rng(5))
    for _ in range(20):
        a.move(Command(d_r_mm=0.067))
        b.move(Command(d_r_mm=0.067))
    assert a.joints() == b.joints()
    assert a.joints()[0] != pytest.approx(11.0 + 20 * 0.067, abs=1e-9)
    assert abs(a.joints()[0] - (11.0 + 20 * 0.067)) < 0.2 * 0.067 * 20
    assert a.joints()[1:] == pytest.approx((-3.0, 51.0))  # zero commands stay zero
    with pytest.raises(RobotConfigError, match="rng"):
        SimRobot(RCM, POSE, noise_frac=0.1)


def test_backlash_swallows_reversals():
    rob = SimRobot(RCM, POSE, backlash_deg=0.4)
    for _ in range(4):
        rob.move(Command(d_polar_deg=0.5))
    p_fwd = rob.joints()[2]
    assert p_fwd == pytest.approx(51.0 + 2.0 - 0.2)  # first motion takes up half the play
    rob.move(Command(d_polar_deg=-0.5))  # reversal: 0.4 of the 0.5 is lost in the dead band
    assert rob.joints()[2] == pytest.approx(p_fwd - 0.1)


def test_latency_delays_commands_by_frames():
    rob = SimRobot(RCM, POSE, latency_frames=2)
    rob.move(Command(d_r_mm=0.1))
    rob.move(Command(d_r_mm=0.1))
    assert rob.joints()[0] == pytest.approx(11.0)
    rob.move(Command())
    assert rob.joints()[0] == pytest.approx(11.1)
    rob.move(Command())
    assert rob.joints()[0] == pytest.approx(11.2)


def test_config_from_mapping_validates():
    cfg = robot_config_from({"noise_frac": 0.1, "latency_frames": 2})
    assert cfg.noise_frac == 0.1 and cfg.latency_frames == 2
    with pytest.raises(RobotConfigError, match="noise_fra"):
        robot_config_from({"noise_fra": 0.1})
    with pytest.raises(RobotConfigError, match="latency_frames"):
        robot_config_from({"latency_frames": 1.5})
    with pytest.raises(RobotConfigError, match="r_min_mm"):
        robot_config_from({"r_min_mm": 5.0, "r_max_mm": 4.0})
    with pytest.raises(RobotConfigError, match="noise_frac"):
        robot_config_from({"noise_frac": 2.0})
