"""`make bench`: the slow measurements (render speed, closed-loop speed, segmenter speed) → BENCHMARKS.md.

Each section is a function returning rows ``{"what", "value", "unit", "target", "ok"}``; a section that
fails is reported as failed, never skipped silently. Run ``python -m eyels.studies.bench --only render`` for one.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import os
import json
import platform
import sys
import time
import traceback
from collections.abc import Callable

from eyels.io import write_json, write_text
from eyels.studies.render_bench import measure
from eyels.closed_loop import benchmark
from eyels.studies.perception_bench import measure_inference, measure_learned_loop

Row = dict


def _machine() -> str:
    cpu = platform.processor() or "unknown CPU"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    import numpy
    import torch

    return (f"{cpu}; {os.cpu_count()} cores; Python {platform.python_version()}; numpy {numpy.__version__}; "
            f"torch {torch.__version__}; {platform.system()} {platform.machine()}")


def _row(what: str, value: float, unit: str, target: float | None = None, higher_is_better: bool = True,
         note: str = "") -> Row:
    ok = None if target is None else (value >= target if higher_is_better else value <= target)
    return {"what": what, "value": value, "unit": unit,
            "target": None if target is None else (("≥ " if higher_is_better else "≤ ") + f"{target:g}"),
            "ok": ok, "note": note}


def bench_render() -> list[Row]:
    """Rendering with labels, one core (targets: ≥ 60 fps at 512 px, ≥ 15 fps at 1024 px)."""

    rows = []
    for size, n, target in ((512, 300, 60.0), (1024, 80, 15.0)):
        m = measure(size=size, n_frames=n, seed=0)
        rows.append(_row(f"render + labels, {size}×{size}, 1 core", m["fps"], "frames/s", target,
                         note=f"{m['frames']} frames in {m['seconds']:.2f} s"))
    return rows


def bench_closed_loop() -> list[Row]:
    """The full 1926-target oracle run with the paper's controller on 2 cores (target: ≤ 5 min)."""

    m = benchmark(n_targets=1926, n_jobs=2)
    return [
        _row("closed loop, paper controller, oracle, 1926 targets, 2 jobs", m["wall_s"], "s", 300.0,
             higher_is_better=False),
        _row("closed loop steps/s (same run)", m["steps_per_s"], "steps/s"),
    ]


def bench_segmenter() -> list[Row]:
    """Segmenter inference (torch and ONNX Runtime) and the whole learned-loop step."""

    by_backend = {b: measure_inference(backend=b, threads=2, n_frames=200) for b in ("torch", "onnx")}
    rows = [_row(f"segmenter inference ({b}), input {m['input_size']} px, 2 threads", m["fps"], "frames/s", 100.0)
            for b, m in by_backend.items()]
    rows.append(_row("frame → labels (torch): resize + net + upsample + argmax, 512 px, 2 threads",
                     by_backend["torch"]["frame_to_labels_fps"], "frames/s"))
    guided = {"mode": "guided"}
    m = measure_inference(backend="torch", threads=2, n_frames=200, refine=guided)
    rows.append(_row("frame → labels (torch), refined against the frame's edges (refine.mode=guided)",
                     m["frame_to_labels_fps"], "frames/s"))
    m = measure_learned_loop(n_steps=300, threads=2)
    rows.append(_row("learned loop step (render + segment + extract + decide), 512 px, 2 threads",
                     m["steps_per_s"], "steps/s", 30.0, note=m.get("breakdown", "")))
    m = measure_learned_loop(n_steps=300, threads=2, refine=guided)
    rows.append(_row("… the same with perception.refine.mode=guided (off in the loop by default)",
                     m["steps_per_s"], "steps/s", note=m.get("breakdown", "")))
    return rows


SECTIONS: dict[str, Callable[[], list[Row]]] = {
    "render": bench_render,
    "closed_loop": bench_closed_loop,
    "segmenter": bench_segmenter,
}


def _fmt(v) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def render_markdown(results: dict[str, dict]) -> str:
    """BENCHMARKS.md from the per-section records (each keeps its own command, date and machine)."""
    lines = ["# Benchmarks", "",
             "Slow measurements, not tests: `make bench` reruns them all; `python -m eyels.studies.bench --only SECTION` one.",
             "Each section records the command, the date (UTC) and the machine it ran on.", ""]
    for name, rec in results.items():
        load = f"; 1-min load average {rec['load']:.1f} at its start" if "load" in rec else ""
        lines += [f"## {name}", "", f"`{rec['command']}` — {rec['started']} UTC, {rec['wall_s']:.0f} s; "
                  f"{rec['machine']}{load}.", ""]
        if rec.get("error"):
            lines += [f"**FAILED**: {rec['error']}", ""]
            continue
        lines += ["| what | value | unit | target | met | note |", "|---|---|---|---|---|---|"]
        for r in rec["rows"]:
            met = "" if r["ok"] is None else ("yes" if r["ok"] else "**no**")
            lines.append(f"| {r['what']} | {_fmt(r['value'])} | {r['unit']} | {r['target'] or ''} | {met} | {r['note']} |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="BENCHMARKS.md")
    ap.add_argument("--only", nargs="*", choices=sorted(SECTIONS), help="run only these sections")
    args = ap.parse_args(argv)
    store = os.path.splitext(args.out)[0] + ".json"
    results: dict[str, dict] = {}
    if os.path.exists(store):
        with open(store) as f:
            results = json.load(f)
    machine = _machine()
    failed = False
    for name in args.only or list(SECTIONS):
        print(f"[bench] {name} …", flush=True)
        started = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M")
        t0 = time.perf_counter()
        rec = {"command": f"python -m eyels.studies.bench --only {name}", "started": started, "machine": machine,
               "rows": [], "error": None, "load": os.getloadavg()[0]}
        try:
            rec["rows"] = SECTIONS[name]()
        except Exception as e:  # a failed section is reported in the file, never hidden
            traceback.print_exc()
            rec["error"] = f"{type(e).__name__}: {e}"[:300]
            failed = True
        rec["wall_s"] = time.perf_counter() - t0
        results[name] = rec
        print(f"[bench] {name}: {rec['rows'] or rec['error']}", flush=True)
        write_json(store, results)  # after each section, so a killed run keeps what it measured
        write_text(args.out, render_markdown({k: results[k] for k in SECTIONS if k in results}))
    print(open(args.out).read())
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
