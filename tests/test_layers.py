"""The import contract of docs/ARCHITECTURE.md, read from the code's own imports.

Layers, lowest first: base (geometry, contracts, config helpers, io) < scene < render < sim < perception < control
< runner < studies / train. A module imports only from its own layer or below; perception and control import
nothing of the simulator's side (scene, render, sim, the runner) — they see frames, joint readings and marks; no
import cycle; no ``eyels`` import inside a function; no file in ``eyels/`` over 600 lines; every experiment file at
most 30 lines.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "eyels"

#: (layer, module prefixes), lowest first
LAYERS = (
    ("base", ("eyels", "eyels.geometry", "eyels.contracts", "eyels.config_keys", "eyels.io")),
    ("scene", ("eyels.scene",)),
    ("render", ("eyels.render",)),
    ("sim", ("eyels.sim",)),
    ("perception", ("eyels.perception",)),
    ("control", ("eyels.control",)),
    ("runner", ("eyels.runner", "eyels.closed_loop", "eyels.report", "eyels.plots", "eyels.resume", "eyels.metrics",
                "eyels.sweep_summary", "eyels.configs")),
    ("studies", ("eyels.studies", "eyels.train", "eyels.faults")),
)
SIM_SIDE = ("eyels.scene", "eyels.render", "eyels.sim", "eyels.runner", "eyels.closed_loop")


def _module(f: Path, root: Path = ROOT) -> str:
    parts = list(f.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _layer(mod: str) -> int:
    best = None
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if (mod == p or mod.startswith(p + ".")) and (best is None or len(p) > best[1]):
                best = (i, len(p))
    assert best is not None, f"{mod}: not in any layer of tests/test_layers.py"
    return best[0]


def _imports(pkg: Path = PKG) -> dict[str, list[tuple[str, int, bool]]]:
    """module → [(imported eyels module, line, inside a function)] of the package folder ``pkg``."""
    mods = {_module(f, pkg.parent): f for f in pkg.rglob("*.py")}
    out = {}
    for m, f in mods.items():
        tree = ast.parse(f.read_text())
        pkg = m if f.name == "__init__.py" else m.rsplit(".", 1)[0]
        inner = {id(x) for fn in ast.walk(tree) if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef))
                 for x in ast.walk(fn) if isinstance(x, (ast.Import, ast.ImportFrom))}
        found = []
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = pkg.split(".")
                    base = ".".join(up[: len(up) - (node.level - 1)] + ([base] if base else []))
                names = [base] + [f"{base}.{a.name}" for a in node.names]
            else:
                continue
            targets = {n for n in names if n in mods} | {n.rsplit(".", 1)[0] for n in names
                                                          if n not in mods and n.rsplit(".", 1)[0] in mods}
            targets.discard(m)
            found += [(t, node.lineno, id(node) in inner) for t in sorted(targets)]
        out[m] = found
    return out


IMPORTS = _imports()


def test_every_module_has_a_layer():
    for m in IMPORTS:
        _layer(m)


def test_imports_go_down_the_layers_only():
    bad = [f"{m}:{line} imports {t} ({LAYERS[_layer(t)][0]} above {LAYERS[_layer(m)][0]})"
           for m, imps in IMPORTS.items() for t, line, _ in imps if _layer(t) > _layer(m)]
    assert not bad, "\n".join(bad)


def test_perception_and_control_see_nothing_of_the_simulator():
    bad = [f"{m}:{line} imports {t}" for m, imps in IMPORTS.items() if _layer(m) in (4, 5)
           for t, line, _ in imps if t.startswith(SIM_SIDE)]
    assert not bad, "\n".join(bad)


def test_no_eyels_import_inside_a_function():
    bad = [f"{m}:{line} imports {t}" for m, imps in IMPORTS.items() for t, line, inner in imps if inner]
    assert not bad, "\n".join(bad)


def test_no_import_cycle():
    graph = {m: {t for t, _, _ in imps} for m, imps in IMPORTS.items()}
    seen, stack, cycles = set(), [], []

    def visit(v, path):
        if v in path:
            cycles.append(path[path.index(v):] + [v])
            return
        if v in seen:
            return
        seen.add(v)
        for w in sorted(graph.get(v, ())):
            visit(w, path + [v])

    for v in sorted(graph):
        visit(v, [])
    assert not cycles, "\n".join(" -> ".join(c) for c in cycles)


@pytest.mark.parametrize("path", sorted(PKG.rglob("*.py")), ids=lambda p: str(p.relative_to(ROOT)))
def test_no_file_over_600_lines(path):
    assert len(path.read_text().splitlines()) <= 600


@pytest.mark.parametrize("path", sorted((ROOT / "configs" / "experiment").glob("*.yaml")), ids=lambda p: p.name)
def test_experiments_are_short(path):
    assert len(path.read_text().splitlines()) <= 30


def test_the_checker_finds_planted_violations(tmp_path):
    """The rules above can fail: in a planted package, a control module importing the simulator inside a function
    and a cycle are found."""
    pkg = tmp_path / "eyels"
    for d in ("", "control", "sim"):
        (pkg / d).mkdir(exist_ok=True)
        (pkg / d / "__init__.py").write_text("")
    (pkg / "sim" / "env.py").write_text("from eyels.control import law\n")
    (pkg / "control" / "law.py").write_text("def f():\n    from eyels.sim.env import EyeEnv\n")
    found = _imports(pkg)
    assert ("eyels.sim.env", 2, True) in found["eyels.control.law"]
    assert ("eyels.control.law", 1, False) in found["eyels.sim.env"]
