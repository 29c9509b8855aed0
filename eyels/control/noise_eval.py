"""A quick robustness check for controllers: oracle keypoints plus Gaussian noise and dropped frames.

``python -m eyels.control.noise_eval --controller servo --n 300 --noise 1.0 --drop 0.02 --set noise_px=2``
runs benchmark scenes 0..n-1 through :func:`eyels.closed_loop.run_episode` with
:class:`NoisyPerception`: every frame, the tip and shadow-tip keypoints get N(0, ``noise`` px) noise
(at the frame's own size) and, with probability ``drop``, the frame loses its cannula and shadow (a
missed segmentation). Hand marks stay exact. Prints and (``--out``) writes the DESIGN §3 figures.
It stands in for learned perception until that exists; it is a measurement, not a test.

``python -m eyels.control.noise_eval --angles outputs/bench_servo_oracle/results.csv`` instead tallies a
results.csv by the light–shaft angle of each benchmark scene (:func:`light_shaft_angle_deg`): the image
angle between the light ray through the target (light tip → target) and the cannula (target → trocar).
Near 0° the cannula shaft covers the light line beyond the tip, so the tip's shadow hides under the
shaft wherever it could be used (the paper's Fig. 9 geometry).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from collections import Counter

import numpy as np

from eyels.closed_loop import EpisodeConfig, run_episode
from eyels.control import make_controller
from eyels.io import write_json
from eyels.perception.oracle import OraclePerception
from eyels.robot import RobotConfig
from eyels.scene import BENCHMARK_SEED, SceneConfig, episode_rng, sample_scene


class NoisyPerception:
    """Oracle perception with keypoint noise (px, std) and randomly dropped frames (probability)."""

    def __init__(self, noise_px: float = 0.0, drop: float = 0.0, **oracle_kw):
        if not (0.0 <= noise_px <= 20.0 and 0.0 <= drop < 1.0):
            raise ValueError(f"NoisyPerception: noise_px = {noise_px} must be in [0, 20] px, drop = {drop} in [0, 1)")
        self.base = OraclePerception(**oracle_kw)
        self.noise_px, self.drop = float(noise_px), float(drop)
        self.trocar = self.base.trocar

    def reset(self, scene, rng):
        self.base.reset(scene, rng)

    def set_trocar(self, px):
        self.base.set_trocar(px)

    def observe(self, scene, rng):
        obs = self.base.observe(scene, rng)
        if self.drop > 0.0 and rng.random() < self.drop:
            return dataclasses.replace(obs, tip=None, tip_dir=None, shadow_tip=None, shadow_dir=None)
        if self.noise_px > 0.0:
            obs = dataclasses.replace(
                obs, tip=None if obs.tip is None else obs.tip + rng.normal(0.0, self.noise_px, 2),
                shadow_tip=None if obs.shadow_tip is None else obs.shadow_tip + rng.normal(0.0, self.noise_px, 2))
        return obs


def summary(results, standoff: float) -> dict:
    """Outcome counts and the DESIGN §3 figures over the successful episodes."""
    c = Counter(r.outcome for r in results)
    ok = [r for r in results if r.outcome == "success"]
    fl = [abs(r.metrics["dz"]) for r in ok if r.kind == "floating"]
    rt = [abs(r.metrics["clearance"] - standoff) for r in ok if r.kind == "retinal"]
    return {"n": len(results), **{k: c.get(k, 0) for k in ("success", "stuck", "contact", "lost")},
            "success_pct": 100.0 * c.get("success", 0) / max(len(results), 1),
            "floating_mean_abs_dz": float(np.mean(fl)) if fl else math.nan,
            "retinal_mean_abs_clearance_minus_standoff": float(np.mean(rt)) if rt else math.nan,
            "retinal_mean_clearance": float(np.mean([r.metrics["clearance"] for r in ok if r.kind == "retinal"]))
            if rt else math.nan,
            "median_steps": float(np.median([r.steps for r in ok])) if ok else math.nan,
            "min_clearance": float(min(r.metrics["min_clearance"] for r in results)),
            "lost_reasons": dict(Counter(r.reason[:70] for r in results if r.outcome != "success"))}


def light_shaft_angle_deg(scene) -> float:
    """Image angle (deg) between light tip → target and target → trocar, from the scene's projections."""
    from eyels import geometry as g

    t = g.project(scene.camera, np.asarray(scene.target.xyz, dtype=float))
    a = t - g.project(scene.camera, scene.L)
    b = g.project(scene.camera, np.asarray(scene.rcm, dtype=float)) - t
    return math.degrees(math.acos(max(-1.0, min(1.0, float(a @ b) / float(np.linalg.norm(a) * np.linalg.norm(b))))))


def angle_table(results_csv: str, edges=(0.0, 10.0, 15.0, 20.0, 25.0, 180.0)) -> list[dict]:
    """Episodes and successes of a benchmark results.csv per light–shaft angle bin."""
    import csv

    cfg = SceneConfig()
    rows = list(csv.DictReader(open(results_csv)))
    ang = np.array([light_shaft_angle_deg(sample_scene(episode_rng(BENCHMARK_SEED, int(r["episode"])), cfg))
                    for r in rows])
    ok = np.array([r["outcome"] == "success" for r in rows])
    return [{"angle_deg": f"[{lo:g}, {hi:g})", "n": int(((ang >= lo) & (ang < hi)).sum()),
             "success": int(ok[(ang >= lo) & (ang < hi)].sum())} for lo, hi in zip(edges[:-1], edges[1:])]


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", default="servo")
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--noise", type=float, default=0.0, help="keypoint noise std, px at the frame size")
    ap.add_argument("--drop", type=float, default=0.0, help="probability of a frame without cannula/shadow")
    ap.add_argument("--set", nargs="*", default=[], help="controller overrides key=value (numbers)")
    ap.add_argument("--max-steps", type=int, default=1500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    ap.add_argument("--angles", default=None, help="a benchmark results.csv: tally it by light–shaft angle")
    a = ap.parse_args(argv)
    if a.angles:
        table = angle_table(a.angles)
        print(json.dumps(table, indent=1))
        return {"angles": table}
    over = {}
    for kv in a.set:
        k, v = kv.split("=", 1)
        over[k] = int(v) if v.lstrip("-").isdigit() else float(v)
    ctrl = make_controller({"name": a.controller, **over})
    cfg = SceneConfig()
    results = []
    for k in range(a.n):
        scene = sample_scene(episode_rng(BENCHMARK_SEED, k), cfg)
        rng = np.random.default_rng(np.random.SeedSequence([a.seed, k]))
        results.append(run_episode(scene, ctrl, NoisyPerception(a.noise, a.drop),
                                   EpisodeConfig(max_steps=a.max_steps, robot=RobotConfig()), rng, episode=k))
    out = {"controller": a.controller, "overrides": over, "noise_px": a.noise, "drop": a.drop,
           **summary(results, getattr(ctrl.cfg, "standoff_mm", 0.1))}
    print(json.dumps(out, indent=1))
    if a.out:
        write_json(a.out, out)
    return out


if __name__ == "__main__":
    main()
