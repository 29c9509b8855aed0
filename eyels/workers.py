"""Worker processes that do not outlive their run: a killed parent takes its workers with it."""

from __future__ import annotations

import os
import threading
import time

_WATCHING = False


def exit_with_parent(poll_s: float = 1.0) -> None:
    """In a worker process: exit as soon as the process that started it is gone (polled every ``poll_s`` s by a
    daemon thread; started once per process). A killed run must not leave its workers running on."""
    global _WATCHING
    if _WATCHING:
        return
    _WATCHING = True
    parent = os.getppid()

    def watch():
        while True:
            time.sleep(poll_s)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, daemon=True, name="eyels-parent-watch").start()
