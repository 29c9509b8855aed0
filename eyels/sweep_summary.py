"""A table comparing the runs of a closed-loop sweep (``-m``): ``sweep.md`` in the sweep folder.

Written automatically at the end of a multirun by :class:`SweepSummaryCallback` (registered in
``configs/closed_loop.yaml``), or by hand: ``python -m eyels.sweep_summary <multirun dir>``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from hydra.experimental.callback import Callback

from eyels.io import write_text
from eyels.metrics import OUTCOMES
from eyels.report import fmt as _f


def collect(sweep_dir: str | Path) -> list[dict]:
    """One record per job folder holding a summary.json: its overrides and summary."""
    out = []
    for s in sorted(Path(sweep_dir).glob("*/summary.json"), key=lambda p: (len(p.parent.name), p.parent.name)):
        job = s.parent
        ov_file = job / ".hydra" / "overrides.yaml"
        overrides = []
        if ov_file.is_file():
            import yaml

            overrides = yaml.safe_load(ov_file.read_text()) or []
        out.append({"job": job.name, "overrides": overrides, "summary": json.loads(s.read_text())})
    return out


def sweep_table(records: list[dict]) -> str:
    """Markdown: one row per run with outcome counts and the Table III means."""
    lines = [
        "# Closed-loop sweep",
        "",
        "| job | overrides | n | " + " | ".join(OUTCOMES) + " | floating dz | floating \\|dz\\| | retinal dz | "
        "retinal \\|dz\\| | p95 \\|dz\\| (all) | min clearance | wall s |",
        "|---|---|---|" + "---|" * len(OUTCOMES) + "---|---|---|---|---|---|---|",
    ]
    for r in records:
        s = r["summary"]
        a, fl, rt = s["all"], s["floating"], s["retinal"]
        lines.append(
            f"| {r['job']} | {' '.join(r['overrides']) or '—'} | {a['n']} | "
            + " | ".join(str(a[o]) for o in OUTCOMES)
            + f" | {_f(fl['mean_dz'])} | {_f(fl['mean_abs_dz'])} | {_f(rt['mean_dz'])} | {_f(rt['mean_abs_dz'])} | "
            f"{_f(a['p95_abs_dz'])} | {_f(a['min_clearance'])} | {_f(s.get('wall_s'), 1)} |")
    lines.append("")
    return "\n".join(lines)


def write_sweep_summary(sweep_dir: str | Path) -> Path:
    """Write ``sweep.md`` into ``sweep_dir`` and return its path."""
    recs = collect(sweep_dir)
    if not recs:
        raise FileNotFoundError(f"no */summary.json under {sweep_dir}: is it a closed-loop multirun folder?")
    path = Path(sweep_dir) / "sweep.md"
    write_text(path, sweep_table(recs))
    return path


class SweepSummaryCallback(Callback):
    """Hydra callback: after a multirun, write ``sweep.md`` into the sweep folder."""

    def on_multirun_end(self, config, **kwargs) -> None:
        d = Path(config.hydra.sweep.dir)
        try:
            p = write_sweep_summary(d)
        except FileNotFoundError as e:
            print(f"[sweep_summary] {e}", file=sys.stderr)
        else:
            print(f"[sweep_summary] wrote {p}")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m eyels.sweep_summary <multirun dir>", file=sys.stderr)
        return 2
    print(write_sweep_summary(argv[0]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
