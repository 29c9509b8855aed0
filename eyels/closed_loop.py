"""``python -m eyels.closed_loop``: the closed-loop evaluation (Hydra, ``configs/closed_loop.yaml``).

Runs ``eval.num_targets`` episodes — or the 1926-target benchmark set with ``eval=benchmark`` — through
:mod:`eyels.runner` and writes to ``out_dir`` (default: Hydra's run folder) ``results.csv``, ``summary.json``,
``episodes.jsonl``, ``table.md``, ``fig7_altitude.png``, ``fig8_depth.png`` and ``episode.gif``.

Episode k's scene is drawn from ``episode_rng(eval.seed, k)`` (the benchmark's logic), and its run noise from an
independent stream of the same seed, so results do not depend on ``eval.n_jobs``; ``eval.episode=K`` reruns one
episode alone, ``eval.scenes_file=<episodes.jsonl>`` reruns from the recorded scene dicts (``Scene.from_dict``).
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import hydra
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode

from eyels import configs, plots, report  # noqa: F401  (configs: the structured defaults, registered on import)
from eyels.control.base import ControlConfigError
from eyels.control.light import LightControlConfigError
from eyels.perception.checkpoint import SegmenterError
from eyels.perception.learned import LearnedPerceptionError
from eyels.perception.noisy import NoisyPerceptionError
from eyels.perception.temporal import TemporalConfigError
from eyels.render import RenderError
from eyels.outdir import OutputFolderError, claim
from eyels.runner import ClosedLoopConfigError, make_payload, rerun_episode, run_config
from eyels.scene import BENCHMARK_SIZE, SceneError
from eyels.sim.disturb import DisturbConfigError
from eyels.sim.env import EnvConfigError
from eyels.sim.oracle import OraclePerceptionError
from eyels.sim.robot import RobotConfigError

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"
#: the errors of a bad setting (each names its key and the allowed values): reported in one line
CONFIG_ERRORS = (ClosedLoopConfigError, ControlConfigError, SceneError, RenderError, EnvConfigError, RobotConfigError,
                 OraclePerceptionError, LearnedPerceptionError, NoisyPerceptionError, TemporalConfigError,
                 SegmenterError, LightControlConfigError, DisturbConfigError)


def run(cfg, out_dir: str | Path | None = None) -> dict:
    """Run the closed-loop evaluation described by ``cfg`` and write its outputs to ``out_dir``.

    Returns the summary (what ``summary.json`` holds). ``out_dir=None`` writes nothing. The run owns ``out_dir``
    (:func:`eyels.outdir.claim`): checked before any work, locked against a second writer, and its files listed.
    """
    if out_dir is None:
        return run_config(cfg, None).summary
    prepared = make_payload(cfg)  # a bad setting fails before the folder is touched
    out = Path(out_dir)
    with claim(out) as written:
        res = run_config(cfg, out, prepared)
        written += report.write_outputs(out, res.rows, res.scenes, res.summary)
        ev = res.eval
        if ev.plots or ev.gif:
            examples, gif_k = plots.plot_episodes(res.rows, ev)
            again = sorted(set(examples) | ({gif_k} if gif_k is not None else set()))
            if ev.progress:  # with learned perception these reruns take tens of seconds
                print(f"[closed_loop] plots: rerunning episode(s) {', '.join(map(str, again))} with their frames "
                      "recorded")
            recorded = {k: rerun_episode(res.payload, k, record=True) for k in again}
            written += plots.write_plots(out, res.rows, recorded, ev, res.payload.get("render"), res.payload["seed"])
    return res.summary


def benchmark(n_targets: int = BENCHMARK_SIZE, n_jobs: int = 2) -> dict:
    """Time the oracle benchmark run with the paper's controller (no files written).

    Returns ``wall_s`` (episodes only), ``steps_per_s``, ``total_steps``, ``n_targets``, ``n_jobs``
    and the outcome counts.
    """
    cfg = compose_config(["eval=benchmark", "perception=oracle", "controller=paper",
                          f"eval.num_targets={int(n_targets)}", f"eval.n_jobs={int(n_jobs)}",
                          "eval.progress=false"])
    s = run(cfg, None)
    return {"wall_s": s["wall_s"], "steps_per_s": s["steps_per_s"], "total_steps": s["total_steps"],
            "n_targets": int(n_targets), "n_jobs": int(n_jobs),
            "outcomes": {o: s["all"][o] for o in ("success", "stuck", "contact", "lost")}}


def compose_config(overrides: list[str] | tuple[str, ...] = ()):
    """The closed-loop config composed with Hydra's compose API (for tests, notebooks, benchmarks)."""
    if GlobalHydra.instance().is_initialized():
        return compose(config_name="closed_loop", overrides=list(overrides))
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(config_name="closed_loop", overrides=list(overrides))


def drop_hydra_folder(folder: Path) -> bool:
    """Remove Hydra's run folder when ``out_dir`` took the outputs: it then holds nothing but Hydra's own ``.hydra/``
    (the config, also in ``summary.json``) and an empty log. Anything else in it stays. True if removed."""
    if not folder.is_dir():
        return False
    for p in folder.iterdir():
        if not (p.name == ".hydra" and p.is_dir() or p.suffix == ".log" and p.is_file() and p.stat().st_size == 0):
            return False
    shutil.rmtree(folder, ignore_errors=True)
    return True


@hydra.main(version_base="1.3", config_path=str(CONFIG_DIR), config_name="closed_loop")
def main(cfg) -> float | None:
    hc = HydraConfig.get()
    out_dir = cfg.get("out_dir") or hc.runtime.output_dir
    if cfg.get("out_dir") and hc.mode == RunMode.MULTIRUN:
        out_dir = str(Path(out_dir) / str(hc.job.num))  # each job of a sweep its own folder
    try:
        s = run(cfg, out_dir)
    except (*CONFIG_ERRORS, OutputFolderError) as e:  # a bad setting: its name and the fix, not a traceback
        print(f"[closed_loop] error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    if cfg.get("out_dir"):
        drop_hydra_folder(Path(hc.runtime.output_dir))
    a = s["all"]
    print(f"[closed_loop] {a['n']} episodes: success {a['success']}, stuck {a['stuck']}, "
          f"contact {a['contact']}, lost {a['lost']}; wall {s['wall_s']:.1f} s; outputs in {out_dir}")
    return a["success"] / a["n"]


if __name__ == "__main__":
    main()
