"""One run owns its output folder: a lock refuses a second writer, and the run lists the files it wrote.

:func:`claim` (a context manager) checks before any work that ``out_dir`` is a writable folder, takes
``out_dir/.lock`` (O_EXCL, the owner's pid inside; a lock left by a dead process is taken over), deletes the
half-written temporaries a killed run left, and on exit writes ``out_dir/outputs.json`` — the files this run wrote —
after deleting the files an earlier run there listed and this one did not write again (its figures, say), so that a
folder never mixes two runs' outputs.
"""

from __future__ import annotations

import json
import os
import re
from contextlib import contextmanager
from pathlib import Path

from eyels.io import write_json

LOCK, MANIFEST = ".lock", "outputs.json"


class OutputFolderError(RuntimeError):
    """The output folder is not usable: not a folder, not writable, or owned by a running process."""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _take_lock(path: Path) -> None:
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                pid = int(path.read_text().strip() or 0)
            except (OSError, ValueError):
                pid = 0
            if pid and pid != os.getpid() and _alive(pid):
                raise OutputFolderError(f"out_dir {str(path.parent)!r} is in use by another run (pid {pid}); give "
                                        "this run its own out_dir, or wait for that one") from None
            path.unlink(missing_ok=True)  # left by a run that died: take it over
            continue
        with os.fdopen(fd, "w") as f:
            f.write(str(os.getpid()))
        return
    raise OutputFolderError(f"could not take the lock {str(path)!r}")


#: the temporary beside a file that :func:`eyels.io.atomic_path` writes: ``.<name>.<random chars><suffix>``
_TEMP = re.compile(r"^\.(?P<name>.+)\.[a-z0-9_]{3,}(?P<suffix>\.[A-Za-z0-9]+)$")


def drop_stale_temporaries(folder: Path) -> list[str]:
    """Delete the half-written temporaries a killed run left in ``folder`` and its subfolders (the lock is held: no
    writer of this run is under way). Returns their names."""
    gone = []
    for p in folder.rglob(".*"):
        m = _TEMP.match(p.name)
        if m and p.is_file() and p.name != LOCK and m["suffix"] in (Path(m["name"]).suffix or ".tmp", ".tmp"):
            p.unlink(missing_ok=True)
            gone.append(str(p.relative_to(folder)))
    return gone


@contextmanager
def claim(out_dir: str | os.PathLike):
    """Own ``out_dir`` for the ``with`` block; yields a list to which the run appends the names it wrote."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise OutputFolderError(f"out_dir {str(out)!r} is a file, not a folder: choose another out_dir")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputFolderError(f"out_dir {str(out)!r} cannot be created: {e.strerror}") from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise OutputFolderError(f"out_dir {str(out)!r} is not writable: choose another out_dir")
    lock = out / LOCK
    _take_lock(lock)
    drop_stale_temporaries(out)
    written: list[str] = []
    try:
        yield written
        try:
            before = json.loads((out / MANIFEST).read_text()).get("files", [])
        except (OSError, ValueError, AttributeError):
            before = []
        for name in set(before) - set(written):
            p = out / name
            if p.is_file() and p.parent == out:
                p.unlink()
        write_json(out / MANIFEST, {"files": sorted(set(written))})
    finally:
        lock.unlink(missing_ok=True)


@contextmanager
def folder_lock(folder: str | os.PathLike):
    """Hold ``folder/.lock`` for the ``with`` block (one writer per folder), without a manifest: for writers that own
    their files by name (the dataset generator)."""
    lock = Path(folder) / LOCK
    _take_lock(lock)
    try:
        yield lock
    finally:
        lock.unlink(missing_ok=True)

