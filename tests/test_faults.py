"""The fault campaign: settings checked by name, faults drawn per block from the seed, tallies, resume."""

from __future__ import annotations

import json

import pytest

from eyels.studies.faults import CATALOGUE, FaultCampaignError, draw, parse, run_campaign, tally


def test_settings_are_checked_and_overrides_pass_through():
    opts, over = parse(["episodes=20", "seed=3", "controller=servo", "perception.noise_px=1"])
    assert opts["episodes"] == 20 and opts["seed"] == 3 and over == ["controller=servo", "perception.noise_px=1"]
    with pytest.raises(FaultCampaignError, match="faults"):
        parse(["faults=mark_error,no_such_fault"])
    with pytest.raises(FaultCampaignError, match="episodes"):
        parse(["episodes=abc"])


def test_faults_and_severities_are_drawn_from_the_seed():
    opts, _ = parse(["seed=5"])
    a = [draw(opts, i) for i in range(20)]
    assert a == [draw(opts, i) for i in range(20)]
    assert len({n for n, _ in a}) > 3 and all(n in CATALOGUE for n, _ in a)
    assert a != [draw(parse(["seed=6"])[0], i) for i in range(20)]


def test_tally_sums_outcomes_and_keeps_the_smallest_clearance():
    b = [{"fault": "x", "episodes": 2, "success": 1, "stuck": 0, "contact": 0, "lost": 1, "min_clearance_mm": 0.2},
         {"fault": "y", "episodes": 3, "success": 3, "stuck": 0, "contact": 0, "lost": 0, "min_clearance_mm": 0.1}]
    t = tally(b)
    assert t["total"] == {"episodes": 5, "success": 4, "stuck": 0, "contact": 0, "lost": 1, "min_clearance_mm": 0.1}
    assert t["by_fault"]["x"]["lost"] == 1


def test_a_small_campaign_runs_writes_its_table_and_resumes(tmp_path):
    opts, over = parse(["episodes=6", "block=3", "seed=2", f"out_dir={tmp_path / 'c'}", "perception=oracle",
                        "controller=servo", "eval.max_steps=400"])
    res = run_campaign(opts, over, progress=False)
    assert res["total"]["episodes"] == 6 and res["total"]["contact"] == 0
    assert json.loads((tmp_path / "c" / "faults.json").read_text()) == res
    first = (tmp_path / "c" / "blocks" / "00000.json").read_text()
    assert run_campaign(opts, over, progress=False) == res  # resumed from the blocks, not rerun
    assert (tmp_path / "c" / "blocks" / "00000.json").read_text() == first


def test_a_perception_that_raises_ends_the_episode_lost_with_its_reason():
    from eyels.runner import make_payload, rerun_episode
    from eyels.closed_loop import compose_config

    payload, _ = make_payload(compose_config(["perception=oracle", "controller=servo", "eval.num_targets=1",
                                              "perception.fail_prob=0.2"]))
    r = rerun_episode(payload, 0, record=False)
    assert r.outcome == "lost" and r.reason.startswith("perception failed: PerceptionFault")
    assert r.metrics["min_clearance"] > 0.0


def test_outliers_jump_a_keypoint_and_a_stalled_joint_ignores_its_commands():
    import numpy as np

    from eyels import scene as S
    from eyels.contracts import Command
    from eyels.perception.noisy import NoisyPerception
    from eyels.sim.robot import SimRobot

    class Fixed:
        def reset(self, task, marks=None, rng=None):
            pass

        def observe(self, frame, joints, marks, **kw):
            from eyels.contracts import Observation
            z = np.zeros(2)
            return Observation(512, np.array([100.0, 100.0]), np.array([1.0, 0.0]), np.array([200.0, 200.0]),
                               np.array([1.0, 0.0]), z, z, z, z)

    p = NoisyPerception(Fixed(), outlier_prob=1.0, outlier_px=60.0)
    p.reset(None, None, np.random.default_rng(0))
    jumps = []
    for _ in range(20):
        o = p.observe(None, None, None)
        jumps.append(max(np.hypot(*(o.tip - 100.0)), np.hypot(*(o.shadow_tip - 200.0))))
    assert all(20.0 - 1e-9 <= j <= 60.0 + 1e-9 for j in jumps)
    sc = S.sample_scene(S.episode_rng(S.BENCHMARK_SEED, 0), S.SceneConfig())
    rob = SimRobot(sc.rcm, sc.pose, rng=np.random.default_rng(1), stall_prob=1.0, stall_frames=3)
    q0 = rob.joints()
    for _ in range(5):
        rob.move(Command(d_r_mm=0.1, d_polar_deg=0.1, d_azimuth_deg=0.1))
    moved = np.abs(np.array(rob.joints()) - np.array(q0))
    assert (moved < 0.5 - 1e-9).any()  # some joint missed steps while stalled
