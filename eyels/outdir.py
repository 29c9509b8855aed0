"""One run owns its output folder: a lock refuses a second writer, and the run lists the files it wrote.

:func:`claim` (a context manager) checks before any work that ``out_dir`` is a writable folder, takes
``out_dir/.lock`` (O_EXCL, the owner's pid inside; a lock left by a dead process is taken over) and on exit writes
``out_dir/outputs.json`` — the files this run wrote — after deleting the files an earlier run there listed and this
one did not write again (its figures, say), so that a folder never mixes two runs' outputs.
"""

from __future__ import annotations

import json
import os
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
