"""Closed loop: smoke run with every output, determinism, reruns, outcomes, configs, the joblib sweep."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from eyels import geometry as g
from eyels.closed_loop import benchmark, compose_config, run
from eyels.runner import RESULT_COLUMNS, ClosedLoopConfigError, make_payload, run_scene
from eyels.control.registry import make_controller
from eyels.contracts import Command
from eyels.metrics import by_rim_distance
from eyels.sim.scoring import rim_distance_mm, shaft_clearance_f, tip_clearance_f
from eyels.report import rim_report
from eyels.sim.oracle import OraclePerception
from eyels.scene import SceneConfig, episode_rng, sample_scene

REPO = Path(__file__).resolve().parents[1]
SMALL = ["eval.num_targets=4", "eval.progress=false", "eval.gif_max_frames=4", "eval.gif_size=128"]


def _csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("smoke")
    summary = run(compose_config(SMALL), out)
    return out, summary


def test_smoke_run_writes_every_output(smoke):
    out, summary = smoke
    for name in ("results.csv", "summary.json", "episodes.jsonl", "table.md", "fig7_altitude.png",
                 "fig8_depth.png", "episode.gif"):
        assert (out / name).stat().st_size > 0, name
    rows = _csv(out / "results.csv")
    assert [r["episode"] for r in rows] == ["0", "1", "2", "3"]
    assert list(rows[0]) == list(RESULT_COLUMNS)
    assert {r["outcome"] for r in rows} <= {"success", "stuck", "contact", "lost"}
    s = json.loads((out / "summary.json").read_text())
    for group in ("floating", "retinal", "all"):
        for k in ("n", "success", "stuck", "contact", "lost", "mean_dz", "mean_abs_dz", "median_abs_dz",
                  "p95_abs_dz", "mean_dxy", "mean_clearance", "min_clearance", "median_steps"):
            assert k in s[group], (group, k)
    assert s["all"]["n"] == 4 == sum(s["all"][o] for o in ("success", "stuck", "contact", "lost"))
    assert s["wall_s"] > 0 and s["steps_per_s"] > 0
    table = (out / "table.md").read_text()
    assert "0.0127" in table and "2.6161" in table and "0.3473" in table and "0.3628" in table
    assert "mean \\|dz\\|" in table and "p95" in table
    lines = (out / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 4 and json.loads(lines[2])["episode"] == 2


def test_outcomes_by_rim_distance_count_each_episode_in_its_bin(smoke):
    out, summary = smoke
    bins = summary["by_rim_mm"]
    assert sum(b["n"] for b in bins) == 4 == sum(b[o] for b in bins for o in ("success", "stuck", "contact", "lost"))
    assert all(b["success"] <= b["n"] for b in bins) and bins[-1]["hi"] is None
    assert "Infinity" not in (out / "summary.json").read_text()  # strict JSON
    scenes = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    for rec in scenes:  # each scene in the bin its target's x-y distance to the 6 mm rim says
        d = rim_distance_mm(rec["scene"]["target"]["xyz"], rec["scene"]["visible_radius"])
        x, y = rec["scene"]["target"]["xyz"][:2]
        assert d == pytest.approx(6.0 - float(np.hypot(x, y)))
    assert "Outcomes by the target's distance inside the view's rim" in (out / "table.md").read_text()
    assert "| 0–0.5 |" in rim_report(out) and "| ≥ 2 |" in rim_report(out)


def test_by_rim_distance_bins_and_bad_input():
    def scene(k, x):
        return {"episode": k, "scene": {"target": {"xyz": [x, 0.0, -10.0]}, "visible_radius": 6.0}}

    rows = [{"episode": 0, "outcome": "success"}, {"episode": 1, "outcome": "lost"},
            {"episode": 2, "outcome": "success"}, {"episode": 3, "outcome": "stuck"}]
    scenes = [scene(0, 5.8), scene(1, 5.9), scene(2, 5.2), scene(3, 0.0)]  # 0.2, 0.1, 0.8 and 6 mm inside the rim
    b = by_rim_distance(rows, scenes)
    assert [(x["n"], x["success"], x["lost"], x["stuck"]) for x in b] == [(2, 1, 1, 0), (1, 1, 0, 0), (0, 0, 0, 0),
                                                                          (1, 0, 0, 1)]
    with pytest.raises(ValueError, match="episode 3 has a result row but no scene record"):
        by_rim_distance(rows, scenes[:3])
    with pytest.raises(ValueError, match="increasing edges"):
        by_rim_distance(rows, scenes, bins=(0.0, 2.0, 1.0))
    with pytest.raises(FileNotFoundError, match="results.csv"):
        rim_report("/nonexistent/run")


def test_row_metrics_are_consistent(smoke):
    out, _ = smoke
    for r in _csv(out / "results.csv"):
        tip = np.array([float(r["tip_x"]), float(r["tip_y"]), float(r["tip_z"])])
        t = np.array([float(r["target_x"]), float(r["target_y"]), float(r["target_z"])])
        assert float(r["dz"]) == pytest.approx(tip[2] - t[2])
        assert float(r["d3"]) == pytest.approx(np.linalg.norm(tip - t))
        assert float(r["clearance"]) == pytest.approx(g.tip_clearance(tip))
        assert float(r["min_clearance"]) <= float(r["clearance"]) + 1e-12


def test_same_seed_same_results_and_independent_of_n_jobs(smoke, tmp_path):
    out, _ = smoke
    run(compose_config(SMALL + ["eval.n_jobs=2", "eval.chunk_size=1", "eval.plots=false", "eval.gif=false"]),
        tmp_path)
    assert (tmp_path / "results.csv").read_bytes() == (out / "results.csv").read_bytes()
    other = tmp_path / "other"
    run(compose_config(SMALL + ["eval.seed=1", "eval.plots=false", "eval.gif=false"]), other)
    assert (other / "results.csv").read_bytes() != (out / "results.csv").read_bytes()


def test_rerun_one_episode_alone_and_from_jsonl(smoke, tmp_path):
    out, _ = smoke
    full = _csv(out / "results.csv")
    run(compose_config(SMALL + ["eval.episode=2", "eval.plots=false", "eval.gif=false"]), tmp_path / "a")
    assert _csv(tmp_path / "a" / "results.csv") == [full[2]]
    run(compose_config(SMALL + [f"eval.scenes_file={out / 'episodes.jsonl'}", "eval.episode=3", "eval.plots=false",
                                "eval.gif=false"]), tmp_path / "b")
    assert _csv(tmp_path / "b" / "results.csv") == [full[3]]


def test_killed_or_extended_run_resumes_only_the_missing_episodes(smoke, tmp_path, monkeypatch):
    import eyels.runner as cl

    out, _ = smoke
    base = ["eval.progress=false", "eval.plots=false", "eval.gif=false", "eval.chunk_size=1"]
    run(compose_config(base + ["eval.num_targets=2"]), tmp_path)  # as if killed after two episodes
    ran: list[int] = []
    real = cl._run_chunk
    monkeypatch.setattr(cl, "_run_chunk", lambda p, idx: (ran.extend(idx), real(p, idx))[1])
    s = run(compose_config(base + ["eval.num_targets=4"]), tmp_path)
    assert ran == [2, 3] and s["resumed_episodes"] == 2
    assert (tmp_path / "results.csv").read_bytes() == (out / "results.csv").read_bytes()
    # a damaged chunk file: only its episode runs again, with the same result
    chunk = next((tmp_path / "resume").glob("*/chunk-0000001-*.json"))
    chunk.write_text('[[{"episode"')
    ran.clear()
    run(compose_config(base + ["eval.num_targets=4"]), tmp_path)
    assert ran == [1] and (tmp_path / "results.csv").read_bytes() == (out / "results.csv").read_bytes()
    # another controller setting is another run: nothing is reused; nor with eval.resume=false
    for extra in (["controller.delta_v_deg=0.4"], ["eval.resume=false"]):
        ran.clear()
        run(compose_config(base + ["eval.num_targets=2"] + extra), tmp_path)
        assert ran == [0, 1], extra


class _AlwaysDown:
    name = "down"

    def init_memory(self, obs):
        return 0

    def decide(self, obs, mem):
        return Command(d_polar_deg=0.5, d_r_mm=0.067, phase="test"), mem + 1


def _scene(j=0):
    return sample_scene(episode_rng(31, j), SceneConfig())


def test_contact_stops_the_episode():
    s = _scene(0)
    res = run_scene(s, _AlwaysDown(), OraclePerception(), max_steps=1500, record=True)
    assert res.outcome == "contact" and res.metrics["min_clearance"] <= 0.0
    assert res.metrics["clearance"] <= 0.0 < res.trajectory[-1].clearance
    assert res.steps == len(res.trajectory) < 1500


def test_step_budget_gives_stuck():
    s = _scene(1)
    res = run_scene(s, make_controller({"name": "paper"}), OraclePerception(), max_steps=5)
    assert res.outcome == "stuck" and res.steps == 5 and "budget" in res.reason


def test_estimated_trocar_episode():
    s = _scene(2)
    res = run_scene(s, make_controller({"name": "paper"}), OraclePerception(), max_steps=300, trocar="estimated",
                    episode=2)
    assert res.extra["probe_steps"] == 8 and res.extra["trocar_err_px"] < 1e-6
    assert res.outcome in ("success", "stuck", "contact", "lost")


def test_noisy_robot_is_deterministic_per_seed():
    s = _scene(3)
    robot = {"noise_frac": 0.2, "backlash_deg": 0.1}
    ctrl = make_controller({"name": "paper"})
    a = run_scene(s, ctrl, OraclePerception(), max_steps=400, robot=robot, seed=4, episode=3)
    b = run_scene(s, ctrl, OraclePerception(), max_steps=400, robot=robot, seed=4, episode=3)
    c = run_scene(s, ctrl, OraclePerception(), max_steps=400, seed=4, episode=3)
    assert a.row() == b.row() and a.row() != c.row()


def test_scalar_clearances_match_geometry():
    rng = np.random.default_rng(0)
    rcm = np.array([-10.392304845413264, 0.0, 6.0])
    for _ in range(100):
        tip = rng.uniform([-5, -5, -11], [5, 5, 0])
        if np.linalg.norm(tip) >= 12:
            continue
        assert tip_clearance_f(*tip) == pytest.approx(g.tip_clearance(tip))
        assert shaft_clearance_f(tuple(rcm), tuple(tip)) == pytest.approx(g.shaft_clearance(rcm, tip))


def _plain(node) -> dict:
    from omegaconf import OmegaConf

    return OmegaConf.to_container(node, resolve=True)


def _assert_defaults(composed: dict, cls, path: str) -> None:
    """Every field of dataclass ``cls`` composed with its default (nested dataclasses field by field)."""
    from dataclasses import fields, is_dataclass

    d = cls()
    for f in fields(cls):
        assert f.name in composed, f"{path}.{f.name}"
        v, want = composed[f.name], getattr(d, f.name)
        if is_dataclass(want):
            _assert_defaults(v, type(want), f"{path}.{f.name}")
        else:
            assert v == (list(want) if isinstance(want, tuple) else want), (f"{path}.{f.name}", v, want)


def test_every_config_composes():
    for ov in ([], ["eval=benchmark"], ["experiment=paper_oracle"], ["experiment=paper_oracle_no_occlusion"],
               ["experiment=paper_oracle_trocar_estimated"]):
        cfg = compose_config(ov)
        assert cfg.controller.name == "paper" and cfg.perception._target_.endswith("OraclePerception")
        assert "render" in cfg
    b = compose_config(["experiment=paper_oracle"])
    assert b.eval.num_targets == 1926 and b.eval.seed == 1926 and b.eval.benchmark
    assert b.controller.robust.enabled is False and compose_config([]).controller.robust.enabled is True
    assert compose_config(["experiment=paper_oracle_no_occlusion"]).perception.occlusion is False
    assert compose_config(["experiment=paper_oracle_trocar_estimated"]).perception.trocar == "estimated"
    m = compose_config(["experiment=metric_learned"])
    assert m.controller.name == "metric" and m.perception._target_.endswith("LearnedPerception") and m.eval.benchmark
    from eyels.control.metric import MetricConfig
    from eyels.perception.learned import LearnedConfig

    mc = _plain(m.controller)
    _assert_defaults(mc, MetricConfig, "controller")  # the experiment sets the perception only
    assert mc["tip_source"] == "auto" and mc["offset_window"] > 1 and mc["offset_arm"] > 1
    assert m.perception.features == {**LearnedConfig().features, "cannula_neck_frac": 0.5}
    payload, _ = make_payload(m)  # the options reach the controller and perception configs they name
    assert payload["perception"]["features"]["cannula_neck_frac"] == 0.5


def test_servo_with_learned_perception_is_the_dataclass_defaults():
    """The best learned servo (formerly experiment=servo_learned_calibrated) is the defaults: perception=learned
    controller=servo composes to LearnedConfig, ServoConfig, RobustConfig and ShieldConfig as they are."""
    from eyels.control.robust import RobustConfig
    from eyels.control.servo import ServoConfig
    from eyels.control.shield import ShieldConfig
    from eyels.perception.learned import LearnedConfig
    from eyels.runner import TaskConfig

    c = compose_config(["perception=learned", "controller=servo"])
    ctrl, per = _plain(c.controller), _plain(c.perception)
    assert ctrl["name"] == "servo" and per["_target_"] == "eyels.perception.learned.LearnedPerception"
    _assert_defaults(ctrl, ServoConfig, "controller")
    _assert_defaults(ctrl["robust"], RobustConfig, "controller.robust")
    _assert_defaults(ctrl["shield"], ShieldConfig, "controller.shield")
    _assert_defaults(per, LearnedConfig, "perception")
    _assert_defaults(per, TaskConfig, "perception")
    assert set(ctrl) == {f for f in ServoConfig.__dataclass_fields__} | {"name", "robust", "shield"}
    # the calibrated values are those defaults (docs/RESULTS.md has the measurements)
    assert per["zoom"] and per["zoom_checkpoint"] == "checkpoints/segmenter_zoom.pt" and per["static_target_shadow"]
    assert per["shadow_tip_bias_px"] == 1.6 and per["floating_features"]["min_partial_arc_deg"] == 20.0
    assert per["floating_features"]["stray_cannula_px"] == 40.0 and not per["features"]["shadow_dir_edges"]
    assert (ctrl["min_clearance_mm"], ctrl["two_fits_max_alt_unc_mm"], ctrl["waypoint_max_frac"]) == (0.08, 0.5, 0.5)
    assert (ctrl["floating_across_px"], ctrl["retinal_across_px"], ctrl["retinal_stub_px"]) == (16.0, 20.0, 60.0)
    assert (ctrl["extrap_unc_frac"], ctrl["endgame_shadow_px"], ctrl["sample_patience"]) == (0.15, 12.0, 200)
    r = ctrl["robust"]
    assert r["hold_patience"] == 24 and (r["temporal"]["jacobian"], r["temporal"]["retinal_jacobian"]) == ("tip",
                                                                                                           "joints")
    lc = r["light_control"]
    assert (lc["mode"], lc["start_room_px"], lc["start_rim_px"], lc["walk_through_steps"], lc["probe_clear_px"]) == (
        "auto", 100.0, 50.0, 5, 60.0)
    # a command-line override reaches the built components; an unknown key fails by name
    payload, _ = make_payload(compose_config(["perception=learned", "controller=servo", "controller.standoff_mm=0.2",
                                              "perception.zoom=false"]))
    assert payload["controller"]["standoff_mm"] == 0.2 and payload["perception"]["zoom"] is False
    from hydra.errors import ConfigCompositionException

    with pytest.raises(ConfigCompositionException, match="no_such_key"):
        compose_config(["perception=learned", "controller=servo", "controller.no_such_key=1"])


def test_the_demo_is_servo_with_learned_perception_on_its_own_targets():
    """make demo runs perception=learned controller=servo (their defaults) on 8 random targets of seed 7 (not the
    benchmark set)."""
    from eyels.runner import EvalConfig

    d, c = compose_config(["experiment=demo"]), compose_config(["perception=learned", "controller=servo"])
    assert (d.eval.num_targets, d.eval.seed, d.eval.benchmark, d.eval.max_steps, d.eval.resume) == (8, 7, False, 600, False)
    ev = _plain(d.eval)
    assert {k for k, v in ev.items() if v != getattr(EvalConfig(), k)} == {"num_targets", "seed", "max_steps",
                                                                           "resume", "n_jobs"}
    assert d.out_dir == "outputs/demo"
    for key in ("controller", "perception", "robot", "render", "scene"):
        assert _plain(d[key]) == _plain(c[key]), key
    assert not compose_config(["experiment=demo", "perception.zoom=false"]).perception.zoom  # still overridable


def test_bad_eval_config_fails_early(tmp_path):
    with pytest.raises(ClosedLoopConfigError, match="eval.seed"):
        run(compose_config(["eval=benchmark", "eval.seed=3"]), tmp_path)
    with pytest.raises(ClosedLoopConfigError, match="eval.num_targets"):
        run(compose_config(["eval.num_targets=0"]), tmp_path)
    with pytest.raises(ClosedLoopConfigError, match="eval.episode"):
        run(compose_config(["eval.num_targets=3", "eval.episode=3"]), tmp_path)
    with pytest.raises(ClosedLoopConfigError, match="unknown eval"):
        run(compose_config(["+eval.nmu_targets=3"]), tmp_path)
    assert not (tmp_path / "results.csv").exists()


def test_benchmark_function_reports_speed():
    m = benchmark(n_targets=2, n_jobs=1)
    assert m["wall_s"] > 0 and m["steps_per_s"] > 0 and m["n_targets"] == 2
    assert sum(m["outcomes"].values()) == 2


def test_joblib_sweep_writes_sweep_table(tmp_path):
    env = dict(os.environ, NO_ALBUMENTATIONS_UPDATE="1", MPLBACKEND="Agg")
    cmd = [sys.executable, "-m", "eyels.closed_loop", "-m", "controller.sigma_app=10,20", "hydra/launcher=joblib",
           "hydra.launcher.n_jobs=2", f"hydra.sweep.dir={tmp_path}", "eval.num_targets=2", "eval.plots=false",
           "eval.gif=false", "eval.progress=false"]
    p = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "Joblib" in p.stdout + p.stderr
    for job in ("0", "1"):
        assert (tmp_path / job / "results.csv").is_file()
    sigma = [json.loads((tmp_path / j / "summary.json").read_text())["controller"]["sigma_app"] for j in ("0", "1")]
    assert sigma == [10.0, 20.0]
    table = (tmp_path / "sweep.md").read_text()
    assert "controller.sigma_app=10" in table and "controller.sigma_app=20" in table
    assert len([ln for ln in table.splitlines() if ln.startswith("| 0 ") or ln.startswith("| 1 ")]) == 2
