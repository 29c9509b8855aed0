"""Robustness sweeps: ``paper`` and ``servo`` under perturbed scenes, perception and robots.

``python -m eyels.studies.robustness --n 300 --out outputs/robustness --plot docs/img/robustness.png``

runs, for each controller, the closed loop (:func:`eyels.closed_loop.run`, oracle perception) on the
same benchmark targets (scenes 0..n−1 of ``eval=benchmark``) at every point of these axes:

- ``light``: the light probe moved to other placements, or jittered per episode (N(0, 1 mm) per axis,
  from its own seeded stream), with the targets kept: the benchmark scenes with only the light
  replaced (recorded in a scenes file, ``eval.scenes_file``). Targets whose shadow would leave the
  visible range or the light cone under any placement are left out of this axis (so every placement
  runs the same targets; the table says how many);
- ``azimuth``: the trocar moved to another azimuth (its start tip rotated with it, as
  :func:`eyels.scene.sample_scene` does), the targets and the light kept;
- ``noise``: keypoint noise ``perception.noise_px`` (px of the frame, tip and shadow tip);
- ``actuation``: relative actuation noise ``robot.noise_frac`` of every executed step;
- ``latency``: ``robot.latency_frames``;
- ``combined``: the issue's number, 2 px keypoint noise and 1 frame of latency, with the light fixed
  (``light_control=off``) and moved on a degenerate light (``light_control=auto``, the robust wrapper's
  temporal filter off so the controller sees the raw keypoints).

Each run's own files are in ``<out>/<axis>/<value>/<controller>/``; the summary table is
``<out>/robustness.md`` (and ``.json``), the plot ``--plot``. A point whose ``summary.json`` exists is
read back, not rerun (``--force`` reruns). Runs are deterministic: the same command gives the same table.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from eyels import geometry as g
from eyels.io import write_json, write_text
from eyels.report import fmt as _f
from eyels.scene import BENCHMARK_SEED, LightProbe, SceneConfig, episode_rng, sample_scene, sphere_point
from eyels.closed_loop import compose_config, run

#: light placements (mm) of the ``light`` axis; the first is the default scene's
LIGHT_PLACEMENTS = ((1.0, 5.5, -1.0), (-2.0, 5.0, -1.0), (0.0, 3.0, 1.0), (4.0, 6.0, 0.0), (-1.0, 2.0, -3.0))
LIGHT_JITTER_MM = 1.0
AZIMUTHS_DEG = (150.0, 165.0, 180.0, 195.0, 210.0)
NOISE_PX = (0.0, 1.0, 2.0, 3.0)
ACTUATION = (0.0, 0.05, 0.1, 0.2)
LATENCY = (0, 1, 2)
CONTROLLERS = ("paper", "servo")
STANDOFF_MM = 0.10  # servo's default retinal standoff (the table's |clearance − standoff| column)


@dataclass(frozen=True)
class Point:
    """One sweep point: an axis, its value's label, closed-loop overrides, optionally a scenes file."""

    axis: str
    label: str
    overrides: tuple[str, ...] = ()
    scenes: str | None = None  # name of a scene transform (see :func:`transformed_scenes`)
    extra: dict = field(default_factory=dict)


def _light(position, cfg: SceneConfig) -> LightProbe:
    L = np.asarray(position, dtype=float)
    trocar = sphere_point(cfg.light_trocar_azimuth_deg, cfg.light_trocar_elevation_deg)
    axis = np.asarray(cfg.light_aim, dtype=float) - L
    return LightProbe(tuple(map(float, L)), tuple(map(float, trocar)), tuple(map(float, axis / np.linalg.norm(axis))),
                      cfg.light_half_angle_deg)


def _shadow_ok(scene, cfg: SceneConfig) -> bool:
    """The target's shadow inside the visible range (with the sampler's margin) and the light cone."""
    L = np.asarray(scene.light.position, dtype=float)
    S = g.shadow_point(L, np.asarray(scene.target.xyz, dtype=float))
    lim = scene.visible_radius - cfg.target_margin_mm
    v = S - L
    lit = float(v @ np.asarray(scene.light.axis)) >= math.cos(math.radians(scene.light.half_angle_deg)) * float(
        np.linalg.norm(v))
    return bool(S[0] ** 2 + S[1] ** 2 <= lim * lim) and lit


def base_scenes(n: int, cfg: SceneConfig | None = None) -> list:
    """The first ``n`` benchmark scenes (``episode_rng(1926, k)``, default scene config)."""
    cfg = cfg or SceneConfig()
    return [sample_scene(episode_rng(BENCHMARK_SEED, k), cfg) for k in range(n)]


def light_scene(scene, name: str, k: int, cfg: SceneConfig):
    """``scene`` with its light replaced: ``light_i`` (placement i) or ``light_jitter`` (seeded per episode)."""
    if name == "light_jitter":
        rng = np.random.default_rng(np.random.SeedSequence([BENCHMARK_SEED, k, 7]))
        L = np.asarray(LIGHT_PLACEMENTS[0]) + rng.normal(0.0, LIGHT_JITTER_MM, 3)
        r = float(np.linalg.norm(L))
        if r > g.EYE_RADIUS_MM - 1.0:
            L *= (g.EYE_RADIUS_MM - 1.0) / r
        return replace(scene, light=_light(L, cfg))
    return replace(scene, light=_light(LIGHT_PLACEMENTS[int(name.split("_")[1])], cfg))


def azimuth_scene(scene, azimuth_deg: float, cfg: SceneConfig):
    """``scene`` with the trocar at ``azimuth_deg`` and the start tip rotated with it about the z axis."""
    if azimuth_deg == cfg.trocar_azimuth_deg:
        return scene
    d = math.radians(azimuth_deg - cfg.trocar_azimuth_deg)
    c, s = math.cos(d), math.sin(d)
    t = scene.tip
    tip = np.array([c * t[0] - s * t[1], s * t[0] + c * t[1], t[2]])
    rcm = sphere_point(azimuth_deg, cfg.trocar_elevation_deg)
    return replace(scene, rcm=tuple(map(float, rcm)), pose=g.pose_from_tip(rcm, tip)).validated()


def light_axis_episodes(n: int, cfg: SceneConfig | None = None) -> list[int]:
    """The episodes < n whose target shadow is visible and lit under every light of the ``light`` axis."""
    cfg = cfg or SceneConfig()
    names = [f"light_{i}" for i in range(len(LIGHT_PLACEMENTS))] + ["light_jitter"]
    return [k for k, sc in enumerate(base_scenes(n, cfg))
            if all(_shadow_ok(light_scene(sc, nm, k, cfg), cfg) for nm in names)]


def transformed_scenes(name: str, n: int, cfg: SceneConfig | None = None) -> list[dict]:
    """The episodes.jsonl records of scene transform ``name`` (``light_i``, ``light_jitter``, ``azimuth_<deg>``)."""
    cfg = cfg or SceneConfig()
    scenes = base_scenes(n, cfg)
    if name.startswith("light"):
        keep = set(light_axis_episodes(n, cfg))
        out = [(k, light_scene(sc, name, k, cfg)) for k, sc in enumerate(scenes) if k in keep]
    elif name.startswith("azimuth_"):
        az = float(name.split("_", 1)[1])
        out = [(k, azimuth_scene(sc, az, cfg)) for k, sc in enumerate(scenes)]
    else:
        raise ValueError(f"unknown scene transform {name!r}: light_<i>, light_jitter or azimuth_<deg>")
    return [{"episode": k, "seed": BENCHMARK_SEED, "scene": sc.to_dict()} for k, sc in out]


def points() -> list[Point]:
    """Every sweep point (the baseline once per axis it belongs to, run once)."""
    pts = [Point("light", f"({x:g}, {y:g}, {z:g})" + (" default" if i == 0 else ""), scenes=f"light_{i}")
           for i, (x, y, z) in enumerate(LIGHT_PLACEMENTS)]
    pts.append(Point("light", f"default ± N(0, {LIGHT_JITTER_MM:g} mm)", scenes="light_jitter"))
    pts += [Point("azimuth", f"{a:g}°", scenes=f"azimuth_{a:g}") for a in AZIMUTHS_DEG]
    pts += [Point("noise", f"{s:g} px", (f"perception.noise_px={s}",)) for s in NOISE_PX]
    pts += [Point("actuation", f"{a:g}", (f"robot.noise_frac={a}",)) for a in ACTUATION]
    pts += [Point("latency", f"{n} frames", (f"robot.latency_frames={n}",)) for n in LATENCY]
    both = ("perception.noise_px=2.0", "robot.latency_frames=1")
    pts.append(Point("combined", "2 px + 1 frame", both))
    pts.append(Point("combined", "2 px + 1 frame, light_control=auto",
                     both + ("light_control=auto", "controller.robust.temporal.enabled=false")))
    return pts


def _slug(p: Point) -> str:
    s = p.scenes or "_".join(o.split("=", 1)[1] for o in p.overrides) or "default"
    return "".join(ch if ch.isalnum() or ch in "._-" else "_" for ch in s)


def point_dir(out: Path, p: Point, controller: str) -> Path:
    return out / p.axis / _slug(p) / controller


def run_point(p: Point, controller: str, n: int, out: Path, n_jobs: int = 1, force: bool = False) -> dict:
    """Run (or read back) one point for one controller; returns its table row."""

    d = point_dir(out, p, controller)
    if force or not (d / "summary.json").is_file():
        ov = ["eval=benchmark", "perception=oracle", f"controller={controller}", f"eval.num_targets={n}",
              f"eval.n_jobs={n_jobs}", "eval.plots=false", "eval.gif=false", "eval.progress=false", *p.overrides]
        if p.scenes:
            sf = out / p.axis / _slug(p) / "scenes.jsonl"
            if force or not sf.is_file():
                write_text(sf, "".join(json.dumps(r) + "\n" for r in transformed_scenes(p.scenes, n)))
            ov.append(f"eval.scenes_file={sf}")
        run(compose_config(ov), d)
    return row_from_results(p, controller, d)


def row_from_results(p: Point, controller: str, d: Path) -> dict:
    """The table row of a run folder (its results.csv)."""
    rows = list(csv.DictReader(open(d / "results.csv")))
    ok = [r for r in rows if r["outcome"] == "success"]
    fl = [abs(float(r["dz"])) for r in ok if r["kind"] == "floating"]
    rt = [float(r["clearance"]) for r in ok if r["kind"] == "retinal"]

    def mean(x):
        return float(np.mean(x)) if x else None

    return {"axis": p.axis, "value": p.label, "controller": controller, "n": len(rows),
            **{o: sum(r["outcome"] == o for r in rows) for o in ("success", "stuck", "contact", "lost")},
            "floating_mean_abs_dz": mean(fl), "retinal_mean_clearance": mean(rt),
            "retinal_mean_abs_clearance_minus_standoff": mean([abs(c - STANDOFF_MM) for c in rt]),
            "median_steps": float(np.median([int(r["steps"]) for r in ok])) if ok else None,
            "min_clearance": min(float(r["min_clearance"]) for r in rows), "overrides": list(p.overrides),
            "scenes": p.scenes, "dir": str(d)}


def table_md(rows: list[dict]) -> str:
    """The Markdown table: one row per point and controller."""
    head = ("| axis | value | controller | n | success | stuck | contact | lost | floating mean \\|dz\\| | "
            "retinal mean clearance | retinal mean \\|clearance − 0.10\\| | median steps |")
    lines = [head, "|" + "---|" * 12]
    for r in rows:
        lines.append(f"| {r['axis']} | {r['value']} | {r['controller']} | {r['n']} | "
                     f"{r['success']} ({100.0 * r['success'] / max(r['n'], 1):.1f} %) | {r['stuck']} | {r['contact']} | "
                     f"{r['lost']} | {_f(r['floating_mean_abs_dz'])} | {_f(r['retinal_mean_clearance'], 3)} | "
                     f"{_f(r['retinal_mean_abs_clearance_minus_standoff'], 3) if r['controller'] != 'paper' else '—'} | "
                     f"{_f(r['median_steps'], 0)} |")
    return "\n".join(lines) + "\n"


def plot(rows: list[dict], path: str | Path) -> None:
    """Success rate (top) and end precision (bottom) per axis, paper beside servo; contacts annotated."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    axes = [a for a in ("light", "azimuth", "noise", "actuation", "latency", "combined") if any(r["axis"] == a for r in rows)]
    titles = {"light": "light placement", "azimuth": "trocar azimuth", "noise": "keypoint noise (px)",
              "actuation": "actuation noise (rel.)", "latency": "latency (frames)", "combined": "2 px + 1 frame"}
    colors = {"paper": "#c44e52", "servo": "#4c72b0"}
    fig, ax = plt.subplots(2, len(axes), figsize=(3.1 * len(axes), 6.0), squeeze=False)
    for j, a in enumerate(axes):
        labels = list(dict.fromkeys(r["value"] for r in rows if r["axis"] == a))
        x = np.arange(len(labels))
        for i, c in enumerate(CONTROLLERS):
            rr = {r["value"]: r for r in rows if r["axis"] == a and r["controller"] == c}
            if not rr:
                continue
            succ = [100.0 * rr[lb]["success"] / rr[lb]["n"] if lb in rr else np.nan for lb in labels]
            xs = x + (i - 0.5) * 0.38
            ax[0, j].bar(xs, succ, 0.36, color=colors[c], label=c)
            for xx, lb in zip(xs, labels):
                if lb in rr and rr[lb]["contact"]:
                    ax[0, j].text(xx, 2, f"{rr[lb]['contact']}✕", ha="center", va="bottom", fontsize=7, color="k",
                                  rotation=90)
            fl = [rr[lb]["floating_mean_abs_dz"] if lb in rr and rr[lb]["floating_mean_abs_dz"] is not None else np.nan
                  for lb in labels]
            rt = [rr[lb]["retinal_mean_clearance"] if lb in rr and rr[lb]["retinal_mean_clearance"] is not None
                  else np.nan for lb in labels]
            ax[1, j].plot(x, fl, "o-", color=colors[c], label=f"{c}: floating |dz|")
            ax[1, j].plot(x, rt, "s--", color=colors[c], label=f"{c}: retinal clearance")
        short = [lb.replace(" default", "*").replace(", light_control=auto", "\n+light auto") for lb in labels]
        for k in (0, 1):
            ax[k, j].set_xticks(x)
            ax[k, j].set_xticklabels(short, fontsize=7, rotation=30 if a == "light" else 0)
        ax[0, j].set_ylim(0, 105)
        ax[0, j].set_title(titles[a], fontsize=9)
        ax[1, j].set_yscale("log")
        ax[1, j].axhline(STANDOFF_MM, color="0.6", lw=0.7, ls=":")
    ax[0, 0].set_ylabel("success (%)  (n✕: contacts)")
    ax[1, 0].set_ylabel("mm (successful episodes)")
    h0, l0 = ax[0, 0].get_legend_handles_labels()
    h1, l1 = ax[1, 0].get_legend_handles_labels()
    fig.legend(h0 + h1, [f"{x}: success" for x in l0] + l1, loc="upper center", ncol=6, fontsize=7, frameon=False,
               bbox_to_anchor=(0.5, 0.955))
    fig.suptitle("Robustness: paper vs servo, oracle perception, the same benchmark targets "
                 "(bottom: floating mean |dz|, retinal mean clearance; dotted: 0.10 mm)", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=300, help="benchmark targets per point (scenes 0..n−1)")
    ap.add_argument("--out", default="outputs/robustness")
    ap.add_argument("--plot", default=None, help="write the plot here (PNG)")
    ap.add_argument("--axes", default="light,azimuth,noise,actuation,latency,combined")
    ap.add_argument("--controllers", default=",".join(CONTROLLERS))
    ap.add_argument("--n-jobs", type=int, default=1)
    ap.add_argument("--force", action="store_true", help="rerun points whose results exist")
    a = ap.parse_args(argv)
    if not 1 <= a.n <= 1926:
        raise SystemExit(f"--n = {a.n}: allowed [1, 1926] benchmark targets")
    want = a.axes.split(",")
    bad = sorted(set(want) - {"light", "azimuth", "noise", "actuation", "latency", "combined"})
    if bad:
        raise SystemExit(f"--axes: unknown {bad}; allowed light, azimuth, noise, actuation, latency, combined")
    ctrls = a.controllers.split(",")
    out = Path(a.out)
    from tqdm import tqdm

    todo = [(p, c) for p in points() if p.axis in want for c in ctrls]
    rows = [run_point(p, c, a.n, out, a.n_jobs, a.force) for p, c in tqdm(todo, desc="sweep points", unit="run")]
    write_json(out / "robustness.json", rows)
    write_text(out / "robustness.md", table_md(rows))
    if a.plot:
        plot(rows, a.plot)
    print(table_md(rows))
    return rows


if __name__ == "__main__":
    main()
