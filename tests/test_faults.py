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
