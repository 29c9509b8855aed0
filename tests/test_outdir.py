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


def test_a_killed_runs_half_written_temporaries_are_removed_and_nothing_else(tmp_path):
    """A run killed while writing (a GIF, a chunk of the resume store) leaves atomic_path's temporary beside the
    file; the next run that owns the folder deletes it, and keeps a user's own dotfiles."""
    out = tmp_path / "o"
    (out / "resume" / "k").mkdir(parents=True)
    stale = [out / ".episode_0.gif.ab12cd_9.gif", out / "resume" / "k" / ".chunk-0-7-8.json.zz99yy00.json"]
    for p in stale:
        p.write_bytes(b"half")
    keep = [out / ".gitkeep", out / ".notes.txt"]
    for p in keep:
        p.write_text("mine")
    with claim(out) as written:
        written.append("x.txt")
        (out / "x.txt").write_text("1")
    assert not any(p.exists() for p in stale)
    assert all(p.exists() for p in keep)


def test_a_run_with_out_dir_leaves_no_empty_hydra_folder(tmp_path):
    r = subprocess.run([sys.executable, "-m", "eyels.closed_loop", "perception=oracle", "eval.num_targets=1",
                        "eval.plots=false", "eval.gif=false", "eval.progress=false", f"out_dir={tmp_path / 'o'}",
                        f"hydra.run.dir={tmp_path / 'h'}"], cwd=ROOT, env=ENV, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert (tmp_path / "o" / "results.csv").is_file()
    assert not (tmp_path / "h").exists()


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(d.name))
            except (OSError, IndexError, ValueError):
                pass
    return out


def _alive(pid: int) -> bool:
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads /proc")
def test_a_killed_runs_workers_do_not_outlive_it(tmp_path):
    """kill -9 of a parallel run: its worker processes exit (they watch their parent) instead of running on."""
    import signal
    import time

    p = subprocess.Popen([sys.executable, "-m", "eyels.closed_loop", "perception=oracle", "controller=servo",
                          "eval.num_targets=400", "eval.n_jobs=2", "eval.chunk_size=4", "eval.plots=false",
                          "eval.gif=false", "eval.progress=false", f"out_dir={tmp_path / 'o'}",
                          f"hydra.run.dir={tmp_path / 'h'}"], cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    try:
        workers = []
        for _ in range(600):  # until the workers have taken a chunk (a store chunk is on disk)
            workers = [c for c in _children(p.pid) if _alive(c)]
            if len(workers) >= 2 and list((tmp_path / "o").glob("resume/*/chunk-*.json")):
                break
            time.sleep(0.2)
        assert len(workers) >= 2, "the run did not start its workers"
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        for _ in range(300):
            if not any(_alive(w) for w in workers):
                break
            time.sleep(0.2)
        assert not any(_alive(w) for w in workers)
    finally:
        if p.poll() is None:
            p.kill()
