"""Resumable closed-loop runs: finished episodes kept in ``out_dir/resume/<run key>/``, one file per chunk.

A run writes each chunk's (results row, scene record) pairs as soon as the chunk finishes, atomically.
Run again with the same ``out_dir`` — after a kill, or with a larger ``eval.num_targets`` — and only the
episodes not on disk are run. The run key covers everything an episode's result depends on: the
payload (seed, step budget, scene, controller, perception, render, robot, disturbances and recorded scenes), the
bytes of the ``eyels`` source files, of any perception checkpoint and of a fundus photograph (``render.texture_path``). A change to any of them is
another key, so stale episodes are never reused; they stay in their own folder until deleted.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from eyels.io import write_json
from eyels.perception.learned import resolve_checkpoint

PACKAGE_DIR = Path(__file__).resolve().parent


def _code_digest() -> str:
    h = hashlib.sha1()
    for p in sorted(PACKAGE_DIR.rglob("*.py")):
        h.update(str(p.relative_to(PACKAGE_DIR)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def checkpoint_digest(perception: dict) -> str | None:
    """sha1 (hex) of the segmenter checkpoint a perception config loads; None if it loads none or the
    file is missing."""
    return _file_digest(perception, perception.get("checkpoint"))


def content_digest(path) -> str | None:
    """sha1 (hex) of a file's bytes; None if it is missing."""
    p = Path(str(path)).expanduser()
    return hashlib.sha1(p.read_bytes()).hexdigest() if p.is_file() else None


def _file_digest(perception: dict, ckpt) -> str | None:
    if not ckpt or perception.get("masks", "net") == "truth":
        return None
    return content_digest(resolve_checkpoint(ckpt))


def run_key(payload: dict) -> str:
    """16 hex digits naming what determines every episode's result (payload, code, checkpoint)."""
    perception = dict(payload.get("perception") or {})
    spec = {"payload": payload, "code": _code_digest(), "checkpoint": checkpoint_digest(perception)}
    if perception.get("zoom") and perception.get("zoom_checkpoint"):
        spec["zoom_checkpoint"] = _file_digest(perception, perception["zoom_checkpoint"])
    tex = (payload.get("render") or {}).get("texture_path")
    if tex:  # a photograph replaced under the same name is another fundus
        spec["texture"] = content_digest(tex)
    return hashlib.sha1(json.dumps(spec, sort_keys=True, default=str).encode()).hexdigest()[:16]


class EpisodeStore:
    """Finished episodes of one run key under ``root`` (``out_dir/resume/<key>``)."""

    def __init__(self, out_dir: str | Path, payload: dict):
        self.key = run_key(payload)
        self.root = Path(out_dir) / "resume" / self.key

    def load(self) -> dict[int, tuple[dict, dict]]:
        """Episode → (row, scene record) of every chunk file on disk; unreadable files are skipped."""
        done: dict[int, tuple[dict, dict]] = {}
        if not self.root.is_dir():
            return done
        for p in sorted(self.root.glob("chunk-*.json")):
            try:
                pairs = json.loads(p.read_text())
                for row, rec in pairs:
                    done[int(row["episode"])] = (row, rec)
            except (ValueError, KeyError, TypeError):
                continue  # a foreign or damaged file: its episodes are run again
        return done

    def save(self, pairs: list[tuple[dict, dict]]) -> None:
        """Write one finished chunk (atomically)."""
        if not pairs:
            return
        eps = [int(r["episode"]) for r, _ in pairs]
        write_json(self.root / f"chunk-{min(eps):07d}-{max(eps):07d}-{len(eps)}.json",
                   [[r, s] for r, s in pairs], indent=None)
