"""The README's Python examples run as written (the env with a random and a scripted policy, a controller over it)."""

from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_blocks_run(capsys):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert len(blocks) >= 2
    for i, code in enumerate(blocks):
        exec(compile(code, f"README.md block {i}", "exec"), {})
    out = capsys.readouterr().out.split()
    assert out.count("success") == 2  # the scripted policy and the servo both land


def test_readme_stays_short():
    assert len(README.read_text().splitlines()) <= 150
