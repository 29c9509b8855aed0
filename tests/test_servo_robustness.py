"""The robustness sweep driver (eyels.studies.robustness): same targets under scene transforms, table, plot, a tiny run."""

from __future__ import annotations

import json

import numpy as np
import pytest

from eyels.studies import robustness as R
from eyels.scene import Scene, SceneConfig


def test_light_transform_keeps_the_targets_and_moves_only_the_light():
    base = R.base_scenes(12)
    recs = R.transformed_scenes("light_1", 12)
    keep = R.light_axis_episodes(12)
    assert [r["episode"] for r in recs] == keep and len(keep) >= 10
    for r in recs:
        sc, b = Scene.from_dict(r["scene"]), base[r["episode"]]
        assert sc.target == b.target and sc.rcm == b.rcm and sc.pose == b.pose
        np.testing.assert_allclose(sc.light.position, R.LIGHT_PLACEMENTS[1])
        assert R._shadow_ok(sc, SceneConfig())
    # the jitter is per episode, seeded: the same twice, different between episodes
    j1, j2 = R.transformed_scenes("light_jitter", 12), R.transformed_scenes("light_jitter", 12)
    assert j1 == j2 and j1[0]["scene"]["light"] != j1[1]["scene"]["light"]


def test_azimuth_transform_rotates_trocar_and_start_tip_about_z():
    base = R.base_scenes(3)
    for r in R.transformed_scenes("azimuth_150", 3):
        sc, b = Scene.from_dict(r["scene"]), base[r["episode"]]
        assert sc.target == b.target and sc.light == b.light
        assert np.degrees(np.arctan2(sc.rcm[1], sc.rcm[0])) == pytest.approx(150.0)
        t, tb = sc.tip, b.tip
        assert t[2] == pytest.approx(tb[2]) and np.hypot(*t[:2]) == pytest.approx(np.hypot(*tb[:2]))
        assert np.degrees(np.arctan2(t[1], t[0]) - np.arctan2(tb[1], tb[0])) % 360 == pytest.approx(330.0)
    assert R.transformed_scenes("azimuth_180", 2)[0]["scene"] == base[0].to_dict()
    with pytest.raises(ValueError, match="unknown scene transform"):
        R.transformed_scenes("bogus", 2)


def test_points_cover_every_axis_and_the_issue_number():
    pts = R.points()
    axes = {p.axis for p in pts}
    assert axes == {"light", "azimuth", "noise", "actuation", "latency", "combined"}
    combined = [p for p in pts if p.axis == "combined"]
    assert any("perception.noise_px=2.0" in p.overrides and "robot.latency_frames=1" in p.overrides for p in combined)
    assert len({(p.axis, R._slug(p)) for p in pts}) == len(pts)  # one folder per point


def test_a_tiny_sweep_point_runs_and_tabulates(tmp_path):
    p = R.Point("latency", "1 frames", ("robot.latency_frames=1",))
    row = R.run_point(p, "servo", 2, tmp_path)
    assert row["n"] == 2 and row["success"] + row["stuck"] + row["contact"] + row["lost"] == 2
    assert (R.point_dir(tmp_path, p, "servo") / "results.csv").is_file()
    again = R.run_point(p, "servo", 2, tmp_path)  # read back, not rerun
    assert again == row
    pz = R.Point("azimuth", "165°", scenes="azimuth_165")
    row2 = R.run_point(pz, "servo", 2, tmp_path)
    lines = [json.loads(x) for x in (tmp_path / "azimuth" / "azimuth_165" / "scenes.jsonl").read_text().splitlines()]
    assert [x["episode"] for x in lines] == [0, 1]
    md = R.table_md([row, row2])
    assert md.count("\n") == 4 and "| latency | 1 frames | servo | 2 |" in md
    R.plot([row, row2], tmp_path / "p.png")
    assert (tmp_path / "p.png").stat().st_size > 5000
