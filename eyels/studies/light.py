"""``python -m eyels.studies.light [n] [out.json]``: the degenerate-light set (paper Fig. 9) for paper and servo,
with the robust wrapper off / on and light control off / auto."""

from __future__ import annotations

import sys

from eyels.closed_loop import compose_config
from eyels.io import write_json
from eyels.runner import _Worker, episode_options, make_payload, run_episode
from eyels.sim.light_probe import degenerate_set


def degenerate_runs(n: int = 20) -> list[dict]:
    """One row per (controller, wrapper, light control, degenerate scene)."""
    scenes = degenerate_set(n)
    rows = []
    for ctrl in ("paper", "servo"):
        for robust, light in (("off", "off"), ("on", "off"), ("on", "auto")):
            payload, _ = make_payload(compose_config([f"controller={ctrl}", f"robust={robust}",
                                                      f"light_control={light}"]))
            w = _Worker(payload)
            counts: dict = {}
            for k, kind, scene in scenes:
                res = run_episode(w.env, w.controller, w.perception, episode_options(payload), episode=k, seed=1926,
                                  scene=scene)
                rows.append({"controller": ctrl, "robust": robust, "light_control": light, "episode": k,
                             "kind": kind, "target": scene.target.kind, "outcome": res.outcome,
                             "reason": res.reason, "steps": res.steps, "dz": res.metrics["dz"],
                             "min_clearance": res.metrics["min_clearance"],
                             "light_moves": res.extra.get("light_moves", "")})
                counts[(kind, res.outcome)] = counts.get((kind, res.outcome), 0) + 1
            summary = ", ".join(f"{kd}/{o}: {c}" for (kd, o), c in sorted(counts.items()))
            print(f"{ctrl:6s} robust={robust:3s} light_control={light:4s}  {summary}", flush=True)
    return rows


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    rows = degenerate_runs(int(argv[0]) if argv else 20)
    if len(argv) > 1:
        write_json(argv[1], rows)


if __name__ == "__main__":
    main()
