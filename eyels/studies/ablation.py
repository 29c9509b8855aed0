"""The {controller} × {perception} ablation table (docs/RESULTS.md): several closed-loop runs on the same targets.

Each run folder holds ``results.csv`` and ``summary.json`` (``python -m eyels.closed_loop ... out_dir=DIR``).
By default every run is cut to the episode ids common to all runs (and to the first ``--episodes N`` of
them), and the targets of those episodes are checked to be the same in every run (``target_x/y/z``, mm),
so an oracle run on 1926 targets and a learned run on 500 compare on the same 500 targets::

    python -m eyels.studies.ablation outputs/final_paper_oracle outputs/final_servo_oracle:servo [--episodes 500] \
        [--each-own] [--out docs/ablation.md]

A ``DIR:LABEL`` argument overrides the row's label (default ``controller × perception`` from summary.json).
Distances are in mm, as in docs/ARCHITECTURE.md, Metrics; the metric statistics follow :func:`eyels.metrics.summarize`
(successful episodes only), the minima are over every episode.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from eyels.io import write_text
from eyels.metrics import OUTCOMES, PAPER_OUTCOMES, PAPER_TABLE_III, summarize
from eyels.report import fmt as _f, read_results_csv

#: Standoff (mm) assumed for retinal targets when the controller config has no ``standoff_mm``.
DEFAULT_STANDOFF_MM = 0.10
#: Two runs' targets for the same episode id count as the same when they agree to this (mm).
TARGET_TOL_MM = 1e-9

Run = tuple[str, list[dict], dict]


def run_label(summary: dict) -> str:
    """``controller × perception`` from a summary.json, e.g. ``servo × oracle``."""
    ctrl = summary.get("controller", {}).get("name", "?")
    target = summary.get("perception", {}).get("_target_", "?").rsplit(".", 1)[-1]
    perc = target.removesuffix("Perception").lower() or "?"
    return f"{ctrl} × {perc}"


def load_run(run_dir: str | Path, label: str | None = None) -> Run:
    """``(label, rows, summary)`` of a closed-loop run folder; summary.json may be absent (then ``{}``)."""
    d = Path(run_dir)
    rows = read_results_csv(d / "results.csv")
    s_path = d / "summary.json"
    summary = json.loads(s_path.read_text()) if s_path.is_file() else {}
    summary.setdefault("_dir", d.name)
    return (label or run_label(summary), rows, summary)


def common_episodes(runs: list[Run]) -> list[int]:
    """Sorted episode ids present in every run."""
    sets = [{int(r["episode"]) for r in rows} for _, rows, _ in runs]
    return sorted(set.intersection(*sets)) if sets else []


def check_same_targets(runs: list[Run], episodes: list[int], tol_mm: float = TARGET_TOL_MM) -> None:
    """Raise ``ValueError`` if an episode id has a different target (mm) in two runs."""
    keys = ("target_x", "target_y", "target_z")
    ref_label, ref_rows, _ = runs[0]
    ref = {int(r["episode"]): r for r in ref_rows}
    for label, rows, _ in runs[1:]:
        by_ep = {int(r["episode"]): r for r in rows}
        for k in episodes:
            a, b = ref[k], by_ep[k]
            if any(not isinstance(a.get(c), (int, float)) or not isinstance(b.get(c), (int, float)) for c in keys):
                continue  # no target columns: nothing to check
            if any(abs(a[c] - b[c]) > tol_mm for c in keys):
                raise ValueError(
                    f"episode {k} has a different target in '{label}' than in '{ref_label}' "
                    f"({[b[c] for c in keys]} vs {[a[c] for c in keys]} mm): different seed or scene config? "
                    "Use --each-own to compare runs on their own episodes.")


def _num(v) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None


def _min_col(rows: list[dict], col: str) -> float | None:
    vals = [x for x in (_num(r.get(col)) for r in rows) if x is not None]
    return min(vals) if vals else None


def standoff_of(summary: dict) -> tuple[float, bool]:
    """(standoff mm, read from the controller config?) — :data:`DEFAULT_STANDOFF_MM` when absent."""
    v = summary.get("controller", {}).get("standoff_mm")
    return (float(v), True) if isinstance(v, (int, float)) else (DEFAULT_STANDOFF_MM, False)


def run_figures(rows: list[dict], summary: dict) -> dict:
    """One table row's figures (mm, steps): :func:`summarize` plus the standoff error and shaft minimum."""
    s = summarize(rows)
    fl, rt, al = s["floating"], s["retinal"], s["all"]
    standoff, from_cfg = standoff_of(summary)
    rt_ok = [r for r in rows if r["kind"] == "retinal" and r["outcome"] == "success"]
    return {
        "n": al["n"], **{o: al[o] for o in OUTCOMES},
        "success_pct": 100.0 * al["success"] / al["n"] if al["n"] else None,
        "fl_mean_dz": fl["mean_dz"], "fl_mean_abs_dz": fl["mean_abs_dz"], "fl_median_abs_dz": fl["median_abs_dz"],
        "fl_p95_abs_dz": fl["p95_abs_dz"], "fl_mean_clearance": fl["mean_clearance"],
        "rt_mean_dz": rt["mean_dz"], "rt_mean_clearance": rt["mean_clearance"],
        "rt_standoff_err": (float(np.mean([abs(r["clearance"] - standoff) for r in rt_ok])) if rt_ok else None),
        "standoff": standoff, "standoff_from_cfg": from_cfg,
        "min_clearance": al["over_all_episodes"]["min_clearance"],
        "min_shaft_clearance": _min_col(rows, "min_shaft_clearance"),
        "median_steps": al["median_steps"],
    }


HEADER = ("run", "folder", "n", *OUTCOMES, "success %", "floating: mean dz", "floating: mean \\|dz\\|",
          "floating: median \\|dz\\|", "floating: p95 \\|dz\\|", "floating: mean clearance", "retinal: mean dz",
          "retinal: mean clearance", "retinal: mean \\|clearance − standoff\\| (standoff)",
          "min clearance (any step, all episodes)", "min shaft clearance (all episodes)", "median steps")


def _paper_row() -> list[str]:
    n, fail, stuck = PAPER_OUTCOMES["n"], PAPER_OUTCOMES["failure"], PAPER_OUTCOMES["stuck"]
    ok = n - fail - stuck
    P = PAPER_TABLE_III
    return ["paper (Table III)", "—", str(n), str(ok), str(stuck), "—", f"{fail}†", f"{100.0 * ok / n:.1f}",
            _f(P["floating"]["target"]), "—", "—", "—", _f(P["floating"]["retina"]),
            _f(P["retinal"]["target"]), _f(P["retinal"]["retina"]), "—", "—", "—", "—"]


def _run_row(label: str, summary: dict, f: dict) -> list[str]:
    so = f"{f['standoff']:.2f}{'' if f['standoff_from_cfg'] else ' default'}"
    return [label, f"`{summary.get('_dir', '?')}`", str(f["n"]), *(str(f[o]) for o in OUTCOMES),
            _f(f["success_pct"], 1), _f(f["fl_mean_dz"]), _f(f["fl_mean_abs_dz"]), _f(f["fl_median_abs_dz"]),
            _f(f["fl_p95_abs_dz"]), _f(f["fl_mean_clearance"]), _f(f["rt_mean_dz"]), _f(f["rt_mean_clearance"]),
            f"{_f(f['rt_standoff_err'])} ({so})", _f(f["min_clearance"]), _f(f["min_shaft_clearance"]),
            _f(f["median_steps"], 0)]


def _episodes_text(eps: list[int]) -> str:
    if not eps:
        return "no episodes"
    if eps == list(range(eps[0], eps[-1] + 1)):
        return f"episodes {eps[0]}–{eps[-1]}"
    return f"{len(eps)} episode ids from {eps[0]} to {eps[-1]}"


def select_runs(runs: list[Run], n_episodes: int | None = None, each_own: bool = False,
                check_targets: bool = True) -> tuple[list[Run], list[int] | None]:
    """Cut every run to the common episodes (first ``n_episodes`` of them), or to its own first ``n_episodes``.

    Returns the cut runs and the common episode ids (``None`` with ``each_own``).
    """
    if not runs:
        raise ValueError("no runs given")
    if each_own:
        out = []
        for label, rows, s in runs:
            rows = sorted(rows, key=lambda r: int(r["episode"]))
            out.append((label, rows[:n_episodes] if n_episodes is not None else rows, s))
        return out, None
    eps = common_episodes(runs)
    if n_episodes is not None:
        if n_episodes > len(eps):
            raise ValueError(f"--episodes {n_episodes} but only {len(eps)} episode ids are common to all runs")
        eps = eps[:n_episodes]
    if not eps:
        raise ValueError("the runs have no episode id in common")
    if check_targets:
        check_same_targets(runs, eps)
    keep = set(eps)
    return [(label, [r for r in rows if int(r["episode"]) in keep], s) for label, rows, s in runs], eps


def ablation_table(runs: list[Run], n_episodes: int | None = None, each_own: bool = False,
                   check_targets: bool = True) -> str:
    """Markdown: the paper's Table III row, then one row per run ``(label, results rows, summary)``."""
    cut, eps = select_runs(runs, n_episodes, each_own, check_targets)
    if eps is not None:
        seeds = sorted({str(s.get("seed", "?")) for _, _, s in cut})
        where = (f"All runs on the same {len(eps)} targets ({_episodes_text(eps)}, seed {', '.join(seeds)}"
                 f"{'; targets checked identical' if check_targets else ''}).")
    else:
        where = ("Each run on its own episodes (" + "; ".join(
            f"{label}: {len(rows)}" for label, rows, _ in cut) + " episodes): rows do **not** share targets.")
    lines = [
        "# Ablation: controller × perception",
        "",
        where + " Outcome counts over those episodes; dz = tip_z − target_z and clearance = tip_z − "
        "retina_z (mm) at the arrival step, mean / median / p95 over the **successful** episodes of each kind "
        "(as `eyels.metrics.summarize` and the paper's Table III, \"after approaching\"); the standoff error is "
        "over successful retinal episodes against the controller's `standoff_mm` (\"default\": not in its "
        f"config, {DEFAULT_STANDOFF_MM:.2f} assumed); the two minima are over **every** episode and step; "
        "median steps over the successes.",
        "",
        "| " + " | ".join(HEADER) + " |",
        "|" + "---|" * len(HEADER),
        "| " + " | ".join(_paper_row()) + " |",
    ]
    for label, rows, s in cut:
        lines.append("| " + " | ".join(_run_row(label, s, run_figures(rows, s))) + " |")
    lines += [
        "",
        f"Paper row: {PAPER_OUTCOMES['n']} targets at 1024 px; success = n − failure − stuck. "
        f"† its one failure (cannula and its shadow stacked in the image, Fig. 9) is closest to our `lost`. "
        "\"—\": no such figure in the paper.",
        "",
    ]
    return "\n".join(lines)


def _parse_run_arg(arg: str) -> tuple[str, str | None]:
    """``DIR`` or ``DIR:LABEL`` (a folder whose own name has a ``:`` is taken whole)."""
    if ":" in arg and not Path(arg).is_dir():
        d, label = arg.rsplit(":", 1)
        return d, label or None
    return arg, None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m eyels.studies.ablation", description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", metavar="DIR[:LABEL]", help="closed-loop run folders (results.csv, summary.json)")
    p.add_argument("--episodes", type=int, default=None, metavar="N",
                   help="only the first N episode ids common to all runs (default: all common ids)")
    p.add_argument("--each-own", action="store_true", help="do not intersect: each run on its own episodes")
    p.add_argument("--out", type=Path, default=None, metavar="FILE.md", help="write the table here (else stdout)")
    a = p.parse_args(argv)
    if a.episodes is not None and a.episodes < 1:
        p.error("--episodes must be ≥ 1")
    runs = []
    for arg in a.runs:
        d, label = _parse_run_arg(arg)
        if not (Path(d) / "results.csv").is_file():
            p.error(f"{d}: no results.csv (is it a closed-loop out_dir?)")
        runs.append(load_run(d, label))
    try:
        text = ablation_table(runs, a.episodes, a.each_own)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if a.out is None:
        sys.stdout.write(text)
    else:
        write_text(a.out, text)
        print(a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
