"""Where the retinal standoff is lost: |clearance − standoff| of each retinal landing against the light's gain.

    .venv/bin/python docs/retinal_gain.py RUN_DIR[:label] ... [--out docs/img/retinal_gain.png] [--standoff 0.10]

The gain k is the tip–shadow gap's px (at the scene's frame size) per mm of height for a tip on the light ray
through the target, from the scene's own light (episodes.jsonl; ``eyels.geometry.light_ray_gain``, h = 0.5 mm,
about where the shadow hides under the cannula). A low gain means the
light tip's image lies near the target's: the gap grows slowly with height and hides far above the retina, so the
retina is extrapolated from far. Episodes whose light the robust wrapper moved are drawn hollow (their gain is the
scene's, not the moved light's). Prints a markdown table of the mean error by gain bin for each run.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from eyels import geometry as g  # noqa: E402
from eyels.report import read_run  # noqa: E402
from eyels.scene import Scene  # noqa: E402

BINS = [0.0, 10.0, 15.0, 20.0, 25.0, 30.0, 40.0, np.inf]
H_MM = 0.5


def retinal_landings(run_dir: Path, standoff: float) -> list[tuple[float, float, bool]]:
    """(gain px/mm, |clearance − standoff| mm, light moved) per successful retinal episode of a run."""
    rows, records = read_run(run_dir)
    scenes = {int(rec["episode"]): Scene.from_dict(rec["scene"]) for rec in records}
    out = []
    for r in rows:
        if r["kind"] == "retinal" and r["outcome"] == "success":
            sc = scenes[r["episode"]]
            gain = g.light_ray_gain(sc.camera, sc.target.xyz, sc.light.position, H_MM)
            out.append((gain, abs(r["clearance"] - standoff), bool(r.get("light_moves") or 0)))
    return out


def bin_table(runs: list[tuple[str, list]]) -> str:
    """Markdown: per gain bin, each run's landings and mean |clearance − standoff| (mm)."""
    names = [f"[{lo:g}, {hi:g})" if np.isfinite(hi) else f"≥ {lo:g}" for lo, hi in zip(BINS[:-1], BINS[1:])]
    lines = ["| gain k (px/mm) | " + " | ".join(f"{lab}: n, mean \\|err\\|" for lab, _ in runs) + " |",
             "|---|" + "---|" * len(runs)]
    for i, name in enumerate(names):
        cells = []
        for _, pts in runs:
            e = [err for k, err, _ in pts if BINS[i] <= k < BINS[i + 1]]
            cells.append(f"{len(e)}, {np.mean(e):.3f}" if e else "0, —")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines.append("| all | " + " | ".join(f"{len(p)}, {np.mean([e for _, e, _ in p]):.3f}" for _, p in runs) + " |")
    return "\n".join(lines)


def plot(runs: list[tuple[str, list]], out: Path, standoff: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.5), dpi=110)
    for i, (lab, pts) in enumerate(runs):
        c = f"C{i}"
        k = np.array([p[0] for p in pts])
        e = np.array([p[1] for p in pts])
        moved = np.array([p[2] for p in pts], bool)
        ax.scatter(k[~moved], e[~moved], s=9, color=c, alpha=0.5, label=f"{lab} ({len(pts)} landings)")
        ax.scatter(k[moved], e[moved], s=9, facecolors="none", edgecolors=c, alpha=0.6)
        mids, means = [], []
        for lo, hi in zip(BINS[:-1], BINS[1:]):
            sel = (k >= lo) & (k < hi)
            if sel.any():
                mids.append(float(np.median(k[sel])))
                means.append(float(e[sel].mean()))
        ax.plot(mids, means, "-o", color=c, lw=2, ms=5)
    ax.axhline(0.05, color="k", ls="--", lw=1)
    ax.text(ax.get_xlim()[1], 0.05, " issue 5: mean ≤ 0.05 mm", va="bottom", ha="right", fontsize=8)
    ax.set_yscale("log")
    ax.set_ylim(1e-4, 3.0)
    ax.set_xlabel("light gain k: tip–shadow gap per mm of height on the target's light ray (px at 512 px)")
    ax.set_ylabel(f"|clearance − {standoff:g} mm| (mm)")
    ax.set_title("Retinal landings: standoff error against the light's gain (dots; lines: bin means)", fontsize=10)
    ax.legend(fontsize=8, loc="upper right")
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(out)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="closed-loop out_dir, optionally :label")
    ap.add_argument("--out", default="docs/img/retinal_gain.png")
    ap.add_argument("--standoff", type=float, default=0.10, help="the runs' controller.standoff_mm (mm)")
    a = ap.parse_args(argv)
    runs = []
    for spec in a.runs:
        d, _, lab = spec.partition(":")
        d = Path(d)
        try:
            runs.append((lab or d.name, retinal_landings(d, a.standoff)))
        except FileNotFoundError as e:
            ap.error(str(e))
    plot(runs, Path(a.out), a.standoff)
    print(bin_table(runs))
    print(f"\nwrote {a.out}")


if __name__ == "__main__":
    main()
