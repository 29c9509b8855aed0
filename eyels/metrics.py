"""Summaries of a run's episodes (docs/ARCHITECTURE.md, Metrics): outcome counts and statistics per target kind, by rim distance."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np

from eyels import geometry as g
from eyels.sim.scoring import rim_distance_mm

OUTCOMES = ("success", "stuck", "contact", "lost")
KINDS = ("floating", "retinal")

#: The paper's Table III: mean relative altitude (mm) of the tip to the target and to the retina.
PAPER_TABLE_III = {"floating": {"target": 0.0127, "retina": 2.6161}, "retinal": {"target": 0.3473, "retina": 0.3628}}
#: The paper's outcome report (§IV-A-2): one failure and three stuck cases of 1926 targets.
PAPER_OUTCOMES = {"n": 1926, "failure": 1, "stuck": 3}
#: Bin edges (mm) of a target's distance inside the view's rim for :func:`by_rim_distance`.
RIM_BINS_MM = (0.0, 0.5, 1.0, 2.0, math.inf)


def _stats(rows: Sequence[dict]) -> dict:
    n = len(rows)
    if n == 0:
        return {k: None for k in ("mean_dz", "mean_abs_dz", "median_abs_dz", "p95_abs_dz", "mean_dxy", "mean_d3",
                                  "mean_clearance", "min_clearance", "median_steps")}
    dz = np.array([r["dz"] for r in rows], float)
    return {
        "mean_dz": float(dz.mean()),
        "mean_abs_dz": float(np.abs(dz).mean()),
        "median_abs_dz": float(np.median(np.abs(dz))),
        "p95_abs_dz": float(np.percentile(np.abs(dz), 95)),
        "mean_dxy": float(np.mean([r["dxy"] for r in rows])),
        "mean_d3": float(np.mean([r["d3"] for r in rows])),
        "mean_clearance": float(np.mean([r["clearance"] for r in rows])),
        "min_clearance": float(np.min([r["min_clearance"] for r in rows])),
        "median_steps": float(np.median([r["steps"] for r in rows])),
    }


def summarize(rows: Iterable[dict]) -> dict:
    """Per ``floating`` / ``retinal`` / ``all``: n, outcome counts and the metric statistics.

    The statistics describe the *successful* episodes (the paper's Table III reports the altitude
    "after approaching"); ``over_all_episodes`` repeats them over every episode at its last step, so
    failures are not hidden.
    """
    rows = list(rows)
    out = {}
    for group in (*KINDS, "all"):
        sel = [r for r in rows if group == "all" or r["kind"] == group]
        d = {"n": len(sel)}
        for o in OUTCOMES:
            d[o] = sum(1 for r in sel if r["outcome"] == o)
        d.update(_stats([r for r in sel if r["outcome"] == "success"]))
        d["over_all_episodes"] = _stats(sel)
        out[group] = d
    return out


def by_rim_distance(rows: Iterable[dict], scenes: Iterable[dict], bins: Sequence[float] = RIM_BINS_MM) -> list[dict]:
    """Outcome counts by the target's distance inside the view's rim (:func:`rim_distance_mm`).

    ``scenes``: the run's scene records (``{"episode": k, "scene": Scene.to_dict()}``, as in episodes.jsonl),
    matched to ``rows`` by episode. One dict per bin [lo, hi) mm with ``lo``, ``hi`` (None for an open last bin:
    summary.json stays strict JSON), ``n`` and each outcome's count: a perception that fails by the rim shows here.
    """
    edges = [float(b) for b in bins]
    if len(edges) < 2 or any(b >= a for a, b in zip(edges[1:], edges[:-1])):
        raise ValueError(f"rim bins {list(bins)}: need at least two increasing edges (mm)")
    where = {}
    for rec in scenes:
        sc = rec["scene"]
        where[int(rec["episode"])] = rim_distance_mm(sc["target"]["xyz"], sc.get("visible_radius", g.VISIBLE_RADIUS_MM))
    out = [{"lo": lo, "hi": None if math.isinf(hi) else hi, "n": 0, **dict.fromkeys(OUTCOMES, 0)}
           for lo, hi in zip(edges[:-1], edges[1:])]
    for r in rows:
        k = int(r["episode"])
        if k not in where:
            raise ValueError(f"episode {k} has a result row but no scene record: pass the run's episodes.jsonl records")
        for b in out:
            if b["lo"] <= where[k] < (math.inf if b["hi"] is None else b["hi"]):
                b["n"] += 1
                b[r["outcome"]] += 1
                break
    return out
