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


def test_every_config_composes():
    for ov in ([], ["eval=benchmark"], ["experiment=paper_oracle"], ["experiment=paper_oracle_no_occlusion"],
               ["experiment=paper_oracle_trocar_estimated"]):
        cfg = compose_config(ov)
        assert cfg.controller.name == "paper" and cfg.perception._target_.endswith("OraclePerception")
        assert "render" in cfg
    b = compose_config(["experiment=paper_oracle"])
    assert b.eval.num_targets == 1926 and b.eval.seed == 1926 and b.eval.benchmark
    assert compose_config(["experiment=paper_oracle_no_occlusion"]).perception.occlusion is False
    c = compose_config(["experiment=servo_learned_calibrated"])
    assert c.controller.name == "servo" and c.perception._target_.endswith("LearnedPerception") and c.eval.benchmark
    assert c.perception.shadow_tip_bias_px > 0 and c.perception.static_target_shadow
    assert c.controller.two_fits_max_alt_unc_mm > 0
    assert c.controller.along_line_samples and c.controller.floating_endgame
    assert c.perception.features.shaft_cap_fit and c.controller.probe_missing_axes and c.controller.floating_stub_shadow
    assert c.perception.floating_features.min_partial_arc_deg < c.perception.features.min_partial_arc_deg
    assert c.controller.floating_across_px > c.controller.on_ray_px and c.controller.floating_guard_patience > 0
    assert c.controller.waypoint_max_frac < compose_config(["controller=servo"]).controller.waypoint_max_frac
    assert c.controller.robust.light_control.start_room_px > 0 and c.controller.robust.light_control.mode == "auto"
    assert c.controller.retinal_stub_px > 0 and c.perception.features.stub_ellipse
    assert c.controller.retinal_across_px > c.controller.on_ray_px
    assert compose_config(["controller=servo"]).controller.retinal_stub_px == 0
    assert c.perception.zoom and c.perception.zoom_checkpoint and not compose_config(["perception=learned"]).perception.zoom
    assert c.controller.min_clearance_mm > compose_config(["controller=servo"]).controller.min_clearance_mm
    assert c.controller.retinal_cert_check and not compose_config(["controller=servo"]).controller.retinal_cert_check
    lrn, auto = compose_config(["perception=learned"]).perception, compose_config(["light_control=auto"])
    assert c.perception.floating_features.stray_cannula_px > 0 and not c.perception.features.get("stray_cannula_px")
    assert lrn.floating_features.stray_cannula_px == 0 and not lrn.features.get("stray_cannula_px")
    lc, lc0 = c.controller.robust.light_control, auto.controller.robust.light_control
    assert lc.start_rim_px > 0 and lc.walk_through_steps > 0 and lc0.start_rim_px == 0 and lc0.walk_through_steps == 0
    assert lc.probe_clear_px == 60.0 and lc0.probe_clear_px == 0.0
    assert not c.perception.features.get("occluded_tip_px")  # measured, not set (docs/RESULTS.md, 2026-12-24 #4)
    servo0 = compose_config(["controller=servo"]).controller
    assert c.controller.sample_patience > 0 and servo0.sample_patience == 0
    # the retinal floor's uncertainty grows with the fit's extrapolation (benchmark 513's contact)
    assert c.controller.extrap_unc_frac > 0 and servo0.extrap_unc_frac == 0
    # retinal light-ray fits in the microscope's perspective: measured, not set (a contact on all 1926, 2026-12-24 #5)
    assert c.controller.retinal_perspective_mm == servo0.retinal_perspective_mm == 0.0 and not c.controller.endgame_samples
    # a floating endgame's shadow seen beyond the target shadow lowers the goal (2026-12-24 #6): the experiment only
    assert c.controller.floating_endgame_shadow_px == 12.0 and servo0.floating_endgame_shadow_px == 0.0
    # tight light-ray samples with exact keypoints (robustness light (−1, 2, −3) scene 203): the default, not for the net
    assert servo0.tight_samples and not c.controller.tight_samples
    # measured, not kept (exact masks: retinal contacts): off in the experiment as in the defaults
    assert c.controller.retinal_noise_floor_px == servo0.retinal_noise_floor_px == 0
    # the tip-space filter Jacobian for floating targets only; the defaults keep the joint-space one for all
    t, t0 = c.controller.robust.temporal, auto.controller.robust.temporal
    assert (t.jacobian, t.retinal_jacobian) == ("tip", "joints") and (t0.jacobian, t0.retinal_jacobian) == ("joints", "same")
    # a needed keypoint held longer before the episode is lost (held-out 2027: two landings more)
    assert c.controller.robust.hold_patience == 24 and auto.controller.robust.hold_patience == 8
    payload, _ = make_payload(c)  # the options reach the controller and perception configs they name (unknown keys fail)
    assert payload["controller"]["robust"]["temporal"]["jacobian"] == "tip"
    assert payload["controller"]["robust"]["temporal"]["retinal_jacobian"] == "joints"
    m = compose_config(["experiment=metric_learned"])
    assert m.controller.name == "metric" and m.perception._target_.endswith("LearnedPerception") and m.eval.benchmark
    assert m.controller.tip_source == "auto" and m.controller.offset_window > 1 and m.controller.offset_arm > 1
    assert m.controller.offset_freeze_px > 0 and m.controller.offset_rim_px > 0
    assert m.controller.max_ray_gap_mm > 0 and m.controller.arrive_check_px > 0
    d = compose_config(["controller=metric"]).controller  # each off by default
    assert d.offset_freeze_px == 0 and d.max_ray_gap_mm == 0 and d.arrive_check_px == 0
    make_payload(m)


def test_the_demo_is_the_calibrated_experiment_on_its_own_targets():
    """make demo runs experiment=servo_learned_calibrated on 8 random targets of seed 7 (not the benchmark set);
    experiment=demo_servo_defaults the same targets on servo's own defaults."""
    from omegaconf import OmegaConf

    d, c = compose_config(["experiment=demo"]), compose_config(["experiment=servo_learned_calibrated"])
    assert (d.eval.num_targets, d.eval.seed, d.eval.benchmark, d.eval.max_steps, d.eval.resume) == (8, 7, False, 600, False)
    assert d.out_dir == "outputs/demo"
    for key in ("controller", "perception", "robot", "render", "scene"):
        assert OmegaConf.to_container(d[key]) == OmegaConf.to_container(c[key]), key
    s = compose_config(["experiment=demo_servo_defaults"])
    assert (s.eval.num_targets, s.eval.seed, s.eval.benchmark, s.eval.max_steps) == (8, 7, False, 600)
    servo0 = compose_config(["controller=servo", "perception=learned"])
    assert OmegaConf.to_container(s.controller) == OmegaConf.to_container(servo0.controller)
    assert not s.perception.zoom and s.controller.floating_endgame_shadow_px == 0.0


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
