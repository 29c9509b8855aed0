"""Closed-loop report files: results.csv, summary.json, episodes.jsonl and table.md (atomic writes)."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

from eyels.io import write_json, write_text
from eyels.metrics import OUTCOMES, PAPER_OUTCOMES, PAPER_TABLE_III, by_rim_distance
from eyels.runner import RESULT_COLUMNS


def results_csv(rows: list[dict]) -> str:
    """results.csv text; floats as ``repr`` so a rerun with the same seed is byte-identical."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(RESULT_COLUMNS), lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (repr(float(v)) if isinstance(v, float) else v) for k, v in r.items()})
    return buf.getvalue()


def read_results_csv(path: str | Path) -> list[dict]:
    """results.csv back into rows (numbers as float/int where they parse)."""
    out = []
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            d = {}
            for k, v in r.items():
                try:
                    d[k] = int(v)
                except ValueError:
                    try:
                        d[k] = float(v)
                    except ValueError:
                        d[k] = v
            out.append(d)
    return out


def fmt(v, nd: int = 4) -> str:
    """A table cell: ``v`` with ``nd`` decimals, "—" for a missing figure."""
    return "—" if v is None else f"{v:.{nd}f}"



def _speed_line(summary: dict) -> str:
    """Wall time and steps/s of the episodes run now ("" when none ran)."""
    if not summary.get("steps_per_s"):
        return ""
    resumed = summary.get("resumed_episodes")
    note = f" ({resumed} episodes read back from an earlier run, not timed)." if resumed else "."
    return (f"Wall time {summary['wall_s']:.1f} s on {summary['n_jobs']} job(s), "
            f"{summary['steps_per_s']:.0f} steps/s{note}")


def rim_table_md(by_rim: list[dict]) -> list[str]:
    """The lines of the outcomes-by-rim-distance table (:func:`eyels.metrics.by_rim_distance`)."""
    lines = ["Outcomes by the target's distance inside the view's rim (x-y, mm):", "",
             "| rim distance (mm) | n | " + " | ".join(OUTCOMES) + " | success rate |",
             "|---|---|" + "---|" * len(OUTCOMES) + "---|"]
    for b in by_rim:
        span = f"≥ {b['lo']:g}" if b["hi"] is None else f"{b['lo']:g}–{b['hi']:g}"
        rate = f"{100.0 * b['success'] / b['n']:.1f} %" if b["n"] else "—"
        lines.append(f"| {span} | {b['n']} | " + " | ".join(str(b[o]) for o in OUTCOMES) + f" | {rate} |")
    return lines


def table_md(summary: dict) -> str:
    """Table III's layout with the paper's numbers beside ours, plus |dz| spread and outcome counts."""
    fl, rt, al = summary["floating"], summary["retinal"], summary["all"]
    P = PAPER_TABLE_III
    lines = [
        "# Closed-loop results beside the paper's Table III",
        "",
        f"controller `{summary['controller'].get('name')}`, perception "
        f"`{summary['perception'].get('_target_', '?').rsplit('.', 1)[-1]}`, "
        f"{al['n']} episodes (seed {summary['seed']}{', benchmark set' if summary['benchmark'] else ''}), "
        f"step budget {summary['max_steps']}.",
        "",
        "Cannula tip's relative altitude (mm), mean over the successful episodes (Table III layout):",
        "",
        "| | floating: target (dz) | floating: retina (clearance) | retinal: target (dz) | retinal: retina (clearance) |",
        "|---|---|---|---|---|",
        f"| paper (1926 targets) | {P['floating']['target']:.4f} | {P['floating']['retina']:.4f} | "
        f"{P['retinal']['target']:.4f} | {P['retinal']['retina']:.4f} |",
        f"| ours, mean | {fmt(fl['mean_dz'])} | {fmt(fl['mean_clearance'])} | {fmt(rt['mean_dz'])} | "
        f"{fmt(rt['mean_clearance'])} |",
        f"| ours, mean \\|dz\\| | {fmt(fl['mean_abs_dz'])} | | {fmt(rt['mean_abs_dz'])} | |",
        f"| ours, median \\|dz\\| | {fmt(fl['median_abs_dz'])} | | {fmt(rt['median_abs_dz'])} | |",
        f"| ours, p95 \\|dz\\| | {fmt(fl['p95_abs_dz'])} | | {fmt(rt['p95_abs_dz'])} | |",
        f"| ours, min clearance (any step) | | {fmt(fl['min_clearance'])} | | {fmt(rt['min_clearance'])} |",
        "",
        "Outcomes (paper: 1926 targets, 1 failure and 3 stuck cases):",
        "",
        "| | n | " + " | ".join(OUTCOMES) + " | mean dxy (mm) | median steps |",
        "|---|---|" + "---|" * len(OUTCOMES) + "---|---|",
    ]
    for name, d in (("floating", fl), ("retinal", rt), ("all", al)):
        lines.append(f"| {name} | {d['n']} | " + " | ".join(str(d[o]) for o in OUTCOMES)
                     + f" | {fmt(d['mean_dxy'], 3)} | {fmt(d['median_steps'], 0)} |")
    if summary.get("by_rim_mm"):
        lines += ["", *rim_table_md(summary["by_rim_mm"])]
    ao = al["over_all_episodes"]
    lines += [
        "",
        f"Over all {al['n']} episodes at their last step (failures included): mean dz {fmt(ao['mean_dz'])}, "
        f"mean |dz| {fmt(ao['mean_abs_dz'])}, p95 |dz| {fmt(ao['p95_abs_dz'])}, mean clearance "
        f"{fmt(ao['mean_clearance'])} mm.",
        "",
        _speed_line(summary),
        "",
        f"(paper reference counts: {PAPER_OUTCOMES})",
        "",
    ]
    return "\n".join(lines)


def write_outputs(out_dir: Path, rows: list[dict], scenes: list[dict], summary: dict) -> list[str]:
    """results.csv, summary.json, episodes.jsonl and table.md in ``out_dir`` (their names returned)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_text(out_dir / "results.csv", results_csv(rows))
    write_json(out_dir / "summary.json", summary)
    write_text(out_dir / "episodes.jsonl", "".join(json.dumps(s) + "\n" for s in scenes))
    write_text(out_dir / "table.md", table_md(summary))
    return ["results.csv", "summary.json", "episodes.jsonl", "table.md"]


def read_run(run_dir: str | Path) -> tuple[list[dict], list[dict]]:
    """A finished closed-loop run directory's results.csv rows and episodes.jsonl scene records."""
    d = Path(run_dir)
    for name in ("results.csv", "episodes.jsonl"):
        if not (d / name).is_file():
            raise FileNotFoundError(f"{d / name} not found: pass a closed-loop run's out_dir")
    rows = read_results_csv(d / "results.csv")
    scenes = [json.loads(line) for line in (d / "episodes.jsonl").read_text().splitlines() if line.strip()]
    return rows, scenes


def rim_report(run_dir: str | Path) -> str:
    """The outcomes-by-rim-distance table of a finished run directory (its results.csv and episodes.jsonl)."""
    rows, scenes = read_run(run_dir)
    return "\n".join([f"{Path(run_dir)}:", "", *rim_table_md(by_rim_distance(rows, scenes))])


if __name__ == "__main__":
    import sys

    if len(sys.argv) < 2 or sys.argv[1] in ("-h", "--help"):
        print("python -m eyels.report RUN_DIR [RUN_DIR ...]: outcomes by the target's distance inside the view's rim")
        raise SystemExit(0 if len(sys.argv) >= 2 else 2)
    for arg in sys.argv[1:]:
        try:
            print(rim_report(arg) + "\n")
        except (FileNotFoundError, ValueError) as e:
            raise SystemExit(f"eyels.report: {e}")
