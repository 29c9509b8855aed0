"""One run owns its output folder: a second writer is refused, a folder that is a file or unwritable fails before any
work, an earlier run's files that this run does not write are removed, and each job of a sweep gets its own folder."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from eyels.closed_loop import compose_config, run
from eyels.outdir import LOCK, MANIFEST, OutputFolderError, claim

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "NO_ALBUMENTATIONS_UPDATE": "1", "MPLBACKEND": "Agg"}


def test_a_second_writer_is_refused_and_a_dead_owners_lock_is_taken_over(tmp_path):
    with claim(tmp_path / "o"):
        with pytest.raises(OutputFolderError, match="in use by another run"):
            sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
            try:
                (tmp_path / "o" / LOCK).write_text(str(sleeper.pid))  # a live other owner
                with claim(tmp_path / "o"):
                    pass
            finally:
                sleeper.kill()
                sleeper.wait()
    (tmp_path / "o" / LOCK).write_text(str(sleeper.pid))  # its owner is dead now: taken over
    with claim(tmp_path / "o"):
        pass
    assert not (tmp_path / "o" / LOCK).exists()


def test_a_file_or_an_unwritable_folder_fails_before_any_work(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(OutputFolderError, match="is a file"):
        with claim(tmp_path / "f"):
            pass
    with pytest.raises(OutputFolderError, match="cannot be created"):
        with claim(tmp_path / "f" / "sub"):  # under a file: no folder can be made there
            pass


def test_a_run_removes_the_figures_an_earlier_run_left_in_its_folder(tmp_path):
    out = tmp_path / "run"
    base = ["perception=oracle", "controller=servo", "eval.num_targets=2", "eval.progress=false"]
    run(compose_config([*base, "eval.plots=true", "eval.gif=false"]), out)
    assert (out / "fig7_altitude.png").is_file()
    run(compose_config([*base, "eval.plots=false", "eval.gif=false", "eval.resume=false"]), out)
    assert not (out / "fig7_altitude.png").exists() and (out / "results.csv").is_file()
    assert "fig7_altitude.png" not in (out / MANIFEST).read_text()


def test_each_job_of_a_sweep_writes_its_own_folder(tmp_path):
    r = subprocess.run([sys.executable, "-m", "eyels.closed_loop", "-m", "controller=paper,servo", "perception=oracle",
                        "eval.num_targets=1", "eval.plots=false", "eval.gif=false", "eval.progress=false",
                        f"out_dir={tmp_path / 'sweep'}", f"hydra.sweep.dir={tmp_path / 'h'}"],
                       cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert (tmp_path / "sweep" / "0" / "results.csv").is_file() and (tmp_path / "sweep" / "1" / "results.csv").is_file()
    assert not (tmp_path / "sweep" / "results.csv").exists()
