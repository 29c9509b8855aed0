"""The fault campaign: closed-loop episodes with faults drawn from a catalogue, tallied by fault.

    python -m eyels.faults episodes=2000 seed=0 out_dir=outputs/faults [perception=learned] [controller=servo]

Episodes run in blocks of ``block``; each block draws one fault of ``faults`` and its severity from
``seed`` and the block's index, and runs ``block`` random targets (scene seed ``seed · 1000 + block``) with the
closed loop's config plus that fault's overrides. Every other ``key=value`` is a closed-loop override. Writes
``out_dir/faults.json`` — ``{"total": {...}, "by_fault": {name: {...}}}`` with ``episodes``, ``success``, ``stuck``,
``contact``, ``lost`` and ``min_clearance_mm`` (the smallest tip clearance at any step of any episode) — and
``faults.md``; finished blocks are kept in ``out_dir/blocks/`` so a killed campaign resumes.

The catalogue (:data:`CATALOGUE`): hand-mark error, keypoint noise, dropouts, direction noise, keypoint outliers (a
keypoint jumping 20–80 px for a frame), the perception raising mid-episode, robot latency, actuation noise, backlash, a
joint stalling for k steps, eye motion (a 0.05 mm sway at 0.2–0.3 Hz; a 0.3 mm jump), the light probe drifting unseen
or moved once (:mod:`eyels.sim.disturb`), corrupted frames and an appearance shift (gamma, colour, exposure), and
several at once. The last two act on frames: with the oracle perception (which reads none) they change nothing, so an
oracle campaign leaves them out (``faults=``).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
from tqdm import tqdm

from eyels.closed_loop import compose_config
from eyels.io import write_json, write_text
from eyels.outdir import claim
from eyels.runner import make_payload, run_config

OUTCOMES = ("success", "stuck", "contact", "lost")


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return round(float(rng.uniform(lo, hi)), 3)


#: fault → rng → closed-loop overrides (its severity drawn per block)
CATALOGUE: dict[str, Callable[[np.random.Generator], dict]] = {
    "mark_error": lambda r: {"perception.mark_error_px": _u(r, 0.0, 4.0)},
    "keypoint_noise": lambda r: {"perception.noise_px": _u(r, 0.0, 3.0)},
    "dropouts": lambda r: {"perception.drop_prob": _u(r, 0.0, 0.3), "perception.shadow_drop_prob": _u(r, 0.0, 0.3)},
    "direction_noise": lambda r: {"perception.dir_noise_deg": _u(r, 0.0, 10.0)},
    "latency": lambda r: {"robot.latency_frames": int(r.integers(1, 3))},
    "actuation_noise": lambda r: {"robot.noise_frac": _u(r, 0.0, 0.2)},
    "backlash": lambda r: {"robot.backlash_r_mm": _u(r, 0.0, 0.05), "robot.backlash_deg": _u(r, 0.0, 0.5)},
    "outliers": lambda r: {"perception.outlier_prob": _u(r, 0.0, 0.1)},
    "perception_failure": lambda r: {"perception.fail_prob": _u(r, 0.0, 0.02)},
    "joint_stall": lambda r: {"robot.stall_prob": _u(r, 0.0, 0.05), "robot.stall_frames": int(r.integers(1, 11))},
    "eye_motion": lambda r: {"disturb.eye_amp_mm": 0.05, "disturb.eye_freq_hz": _u(r, 0.2, 0.3)},
    "eye_jump": lambda r: {"disturb.eye_jump_mm": 0.3},
    "light_drift": lambda r: {"disturb.light_drift_deg": _u(r, 0.0, 0.05)},
    "light_moved": lambda r: {"disturb.light_jump_deg": _u(r, 2.0, 15.0)},
    "frame_corruption": lambda r: {"disturb.frame_fault_prob": _u(r, 0.0, 0.1)},
    "appearance_shift": lambda r: {"render.gamma": _u(r, 0.7, 1.4), "render.color_jitter": _u(r, 0.04, 0.15),
                                   "render.brightness_jitter": _u(r, 0.06, 0.2), "render.light_gain": _u(r, 1.0, 1.6)},
    "combined": lambda r: {"perception.mark_error_px": _u(r, 0.0, 2.0), "perception.noise_px": _u(r, 0.0, 1.5),
                           "perception.drop_prob": _u(r, 0.0, 0.1), "robot.latency_frames": int(r.integers(0, 2)),
                           "robot.noise_frac": _u(r, 0.0, 0.1)},
}
CAMPAIGN_KEYS = ("episodes", "seed", "block", "out_dir", "faults")


class FaultCampaignError(ValueError):
    """A campaign setting out of range."""


def parse(argv: list[str]) -> tuple[dict, list[str]]:
    """(campaign settings, closed-loop overrides) from ``key=value`` arguments."""
    opts = {"episodes": 2000, "seed": 0, "block": 50, "out_dir": "outputs/faults", "faults": ",".join(CATALOGUE)}
    over = []
    for a in argv:
        k, sep, v = a.partition("=")
        if sep and k in CAMPAIGN_KEYS:
            opts[k] = v
        else:
            over.append(a)
    for k in ("episodes", "seed", "block"):
        try:
            opts[k] = int(opts[k])
        except ValueError:
            raise FaultCampaignError(f"{k} = {opts[k]!r} is out of range: an integer") from None
    if not 1 <= opts["episodes"] <= 10_000_000 or not 1 <= opts["block"] <= 10_000 or not 0 <= opts["seed"] < 4_000_000:
        raise FaultCampaignError(f"episodes / block / seed = {opts['episodes']} / {opts['block']} / {opts['seed']}: "
                                 "allowed [1, 1e7] / [1, 1e4] / [0, 4e6)")
    names = [n for n in str(opts["faults"]).split(",") if n]
    bad = [n for n in names if n not in CATALOGUE]
    if bad or not names:
        raise FaultCampaignError(f"faults = {opts['faults']!r}: unknown {bad}; the catalogue: {sorted(CATALOGUE)}")
    opts["faults"] = names
    return opts, over


def draw(opts: dict, i: int) -> tuple[str, dict]:
    """Block ``i``'s fault and its overrides."""
    rng = np.random.default_rng([opts["seed"], i, 4242])
    name = opts["faults"][int(rng.integers(len(opts["faults"])))]
    return name, CATALOGUE[name](rng)


def block_overrides(opts: dict, over: list[str], i: int, n: int) -> tuple[str, dict, list[str]]:
    name, fault = draw(opts, i)
    return name, fault, [*over, *(f"{k}={v}" for k, v in fault.items()), f"eval.num_targets={n}",
                         f"eval.seed={opts['seed'] * 1000 + i}", "eval.benchmark=false", "eval.episode=null",
                         "eval.progress=false", "eval.plots=false", "eval.gif=false"]


def tally(blocks: list[dict]) -> dict:
    """faults.json's content from the finished blocks."""
    def agg(bs):
        t = {"episodes": sum(b["episodes"] for b in bs), **{o: sum(b[o] for b in bs) for o in OUTCOMES}}
        t["min_clearance_mm"] = min((b["min_clearance_mm"] for b in bs), default=None)
        return t
    names = sorted({b["fault"] for b in blocks})
    return {"total": agg(blocks), "by_fault": {n: agg([b for b in blocks if b["fault"] == n]) for n in names}}


def table(res: dict) -> str:
    rows = [("**total**", res["total"]), *res["by_fault"].items()]
    out = ["| fault | episodes | success | stuck | contact | lost | smallest clearance (mm) |", "|---|---|---|---|---|---|---|"]
    for n, t in rows:
        mc = "—" if t["min_clearance_mm"] is None else f"{t['min_clearance_mm']:.4f}"
        out.append(f"| {n} | {t['episodes']} | {t['success']} | {t['stuck']} | {t['contact']} | {t['lost']} | {mc} |")
    return "\n".join(out) + "\n"


def run_campaign(opts: dict, over: list[str], progress: bool = True) -> dict:
    out = Path(opts["out_dir"])
    n_blocks = -(-opts["episodes"] // opts["block"])
    sizes = [min(opts["block"], opts["episodes"] - i * opts["block"]) for i in range(n_blocks)]
    cfgs = [compose_config(block_overrides(opts, over, i, sizes[i])[2]) for i in range(n_blocks)]
    prepared = [make_payload(c) for c in cfgs]  # every block's config is checked before any episode runs
    with claim(out) as written:
        blocks = []
        for i in tqdm(range(n_blocks), desc="fault blocks", disable=not progress):
            path = out / "blocks" / f"{i:05d}.json"
            name, fault, ov = block_overrides(opts, over, i, sizes[i])
            if path.is_file():
                rec = json.loads(path.read_text())
                if rec.get("overrides") == ov:
                    blocks.append(rec)
                    continue
            rows = run_config(cfgs[i], None, prepared[i]).rows
            rec = {"block": i, "fault": name, "params": fault, "overrides": ov, "episodes": len(rows),
                   **{o: sum(r["outcome"] == o for r in rows) for o in OUTCOMES},
                   "min_clearance_mm": min(float(r["min_clearance"]) for r in rows),
                   "not_success": [{"episode": r["episode"], "outcome": r["outcome"], "reason": r["reason"]}
                                   for r in rows if r["outcome"] != "success"]}
            write_json(path, rec)
            blocks.append(rec)
        res = tally(blocks)
        write_json(out / "faults.json", res)
        write_text(out / "faults.md", table(res))
        written += ["faults.json", "faults.md"]
    return res


def main(argv: list[str] | None = None) -> int:
    try:
        opts, over = parse(sys.argv[1:] if argv is None else argv)
        res = run_campaign(opts, over)
    except (FaultCampaignError, ValueError, RuntimeError) as e:
        print(f"[faults] error: {e}", file=sys.stderr)
        return 2
    t = res["total"]
    print(table(res))
    print(f"[faults] {t['episodes']} episodes: contact {t['contact']}, smallest clearance {t['min_clearance_mm']:.4f} mm;"
          f" outputs in {opts['out_dir']}")
    return 0


__all__ = ["CATALOGUE", "FaultCampaignError", "main", "run_campaign", "tally"]
