"""eyels.studies.ablation: common episodes, counts, one figure by hand, the CLI (synthetic rows, no closed loop)."""

from __future__ import annotations

import csv
import json

import pytest

from eyels.studies import ablation as ab

COLS = ("episode", "kind", "outcome", "steps", "dz", "dxy", "d3", "clearance", "min_clearance",
        "min_shaft_clearance", "target_x", "target_y", "target_z")


def row(ep: int, kind: str = "floating", outcome: str = "success", dz: float = 0.01, clearance: float = 2.0,
        min_clearance: float | None = None, shaft: float = 0.3, steps: int = 30) -> dict:
    """A results.csv row (mm); the target depends only on the episode id, as in a shared seed."""
    return {"episode": ep, "kind": kind, "outcome": outcome, "steps": steps, "dz": dz, "dxy": 0.001,
            "d3": abs(dz), "clearance": clearance,
            "min_clearance": clearance if min_clearance is None else min_clearance,
            "min_shaft_clearance": shaft, "target_x": 0.1 * ep, "target_y": -0.2 * ep, "target_z": -10.0}


SERVO = {"controller": {"name": "servo", "standoff_mm": 0.1}, "seed": 1926,
         "perception": {"_target_": "eyels.sim.oracle.OraclePerception"}}
PAPER = {"controller": {"name": "paper"}, "seed": 1926,
         "perception": {"_target_": "eyels.perception.learned.LearnedPerception"}}


def table_row(text: str, label: str) -> list[str]:
    line = next(ln for ln in text.splitlines() if ln.startswith(f"| {label} |"))
    return [c.strip() for c in line.strip("|").split("|")]


def col(text: str, label: str, name: str) -> str:
    return table_row(text, label)[ab.HEADER.index(name)]


def test_label_from_summary():
    assert ab.run_label(SERVO) == "servo × oracle"
    assert ab.run_label(PAPER) == "paper × learned"


def test_common_episodes_and_first_n():
    a = ("A", [row(k) for k in range(6)], SERVO)          # episodes 0..5
    b = ("B", [row(k) for k in range(2, 9)], PAPER)       # episodes 2..8
    assert ab.common_episodes([a, b]) == [2, 3, 4, 5]
    cut, eps = ab.select_runs([a, b], n_episodes=2)
    assert eps == [2, 3]
    assert [[r["episode"] for r in rows] for _, rows, _ in cut] == [[2, 3], [2, 3]]
    text = ab.ablation_table([a, b])
    assert "same 4 targets (episodes 2–5" in text
    assert col(text, "A", "n") == "4" and col(text, "B", "n") == "4"
    with pytest.raises(ValueError, match="only 4 episode ids"):
        ab.select_runs([a, b], n_episodes=5)


def test_each_own_keeps_every_run_whole():
    a = ("A", [row(k) for k in range(6)], SERVO)
    b = ("B", [row(k) for k in range(2, 9)], PAPER)
    text = ab.ablation_table([a, b], each_own=True)
    assert col(text, "A", "n") == "6" and col(text, "B", "n") == "7"
    assert "do **not** share targets" in text


def test_counts_over_common_episodes_only():
    rows = [row(0), row(1, outcome="stuck"), row(2, outcome="contact", min_clearance=-0.05),
            row(3, outcome="lost"), row(4, outcome="stuck")]   # episode 4 is not common: not counted
    other = [row(k) for k in range(4)]
    text = ab.ablation_table([("A", rows, SERVO), ("B", other, PAPER)])
    assert [col(text, "A", o) for o in ("n", "success", "stuck", "contact", "lost")] == ["4", "1", "1", "1", "1"]
    assert col(text, "A", "success %") == "25.0"
    assert col(text, "A", "min clearance (any step, all episodes)") == "-0.0500"  # from a failed episode
    assert col(text, "B", "success") == "4"


def test_figures_by_hand():
    rows = [row(0, dz=0.02), row(1, dz=-0.04), row(2, dz=9.0, outcome="stuck"),   # stuck: not in the means
            row(3, "retinal", clearance=0.15, dz=0.15), row(4, "retinal", clearance=0.02, dz=0.02),
            row(5, "retinal", clearance=5.0, outcome="lost", shaft=-0.2)]
    f = ab.run_figures(rows, SERVO)
    assert f["fl_mean_dz"] == pytest.approx(-0.01)          # (0.02 − 0.04) / 2
    assert f["fl_mean_abs_dz"] == pytest.approx(0.03)       # (0.02 + 0.04) / 2
    assert f["rt_standoff_err"] == pytest.approx(0.065)     # (|0.15 − 0.1| + |0.02 − 0.1|) / 2
    assert f["min_shaft_clearance"] == pytest.approx(-0.2)  # over every episode, the lost one too
    text = ab.ablation_table([("A", rows, SERVO)])
    assert col(text, "A", "retinal: mean \\|clearance − standoff\\| (standoff)") == "0.0650 (0.10)"


def test_standoff_default_when_absent():
    rows = [row(0, "retinal", clearance=0.4, dz=0.4)]
    f = ab.run_figures(rows, {"controller": {"name": "paper", "standoff_mm": 0.3}})
    assert f["rt_standoff_err"] == pytest.approx(0.1) and f["standoff_from_cfg"]
    f = ab.run_figures(rows, PAPER)
    assert f["rt_standoff_err"] == pytest.approx(0.3) and not f["standoff_from_cfg"]
    assert "(0.10 default)" in ab.ablation_table([("P", rows, PAPER)])


def test_paper_row():
    text = ab.ablation_table([("A", [row(0)], SERVO)])
    r = table_row(text, "paper (Table III)")
    assert r[ab.HEADER.index("n")] == "1926" and r[ab.HEADER.index("success")] == "1922"
    assert r[ab.HEADER.index("floating: mean dz")] == "0.0127"
    assert r[ab.HEADER.index("retinal: mean clearance")] == "0.3628"
    assert r[ab.HEADER.index("min shaft clearance (all episodes)")] == "—"


def test_different_targets_refused():
    moved = [dict(row(k), target_x=row(k)["target_x"] + (0.5 if k == 1 else 0.0)) for k in range(3)]
    runs = [("A", [row(k) for k in range(3)], SERVO), ("B", moved, PAPER)]
    with pytest.raises(ValueError, match="episode 1 has a different target"):
        ab.ablation_table(runs)
    ab.ablation_table(runs, each_own=True)  # no common targets claimed, so no check


def _write_run(d, rows, summary):
    d.mkdir()
    with open(d / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLS, lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    (d / "summary.json").write_text(json.dumps(summary))


def test_cli_writes_file(tmp_path, capsys):
    _write_run(tmp_path / "servo_run", [row(k) for k in range(5)], SERVO)
    _write_run(tmp_path / "paper_run", [row(k, outcome="stuck" if k == 0 else "success") for k in range(3)], PAPER)
    out = tmp_path / "docs" / "ablation.md"
    rc = ab.main([str(tmp_path / "servo_run"), f"{tmp_path / 'paper_run'}:paper, learned seg",
                  "--episodes", "2", "--out", str(out)])
    assert rc == 0 and out.is_file()
    text = out.read_text()
    assert "same 2 targets (episodes 0–1" in text
    assert col(text, "servo × oracle", "folder") == "`servo_run`"
    assert col(text, "paper, learned seg", "stuck") == "1"
    assert str(out) in capsys.readouterr().out


def test_cli_load_run_and_bad_dir(tmp_path, capsys):
    _write_run(tmp_path / "r", [row(0)], SERVO)
    label, rows, summary = ab.load_run(tmp_path / "r")
    assert label == "servo × oracle" and rows[0]["episode"] == 0 and rows[0]["dz"] == pytest.approx(0.01)
    with pytest.raises(SystemExit):
        ab.main([str(tmp_path / "missing")])
    assert "no results.csv" in capsys.readouterr().err
