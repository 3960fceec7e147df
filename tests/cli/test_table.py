"""`danctl table` (dan/cli/table.py): Markdown on stdout, the same rows as CSV with --csv, and
bad paths as one line. (How rows are merged: tests/eval/test_table.py.)"""

from __future__ import annotations

import csv
import re

from dan.eval.evaluate import EvalConfig, evaluate
from tests.conftest import one_error_line


def test_table_prints_markdown_and_writes_csv(tmp_path, danctl):
    for policy in ("stay", "optimal"):
        evaluate(EvalConfig(policy=policy, task="B", envs=2, out=tmp_path / "runs" / f"ref_{policy}_B" / "eval_test500"))
    code, out, err = danctl("table", *sorted((tmp_path / "runs").iterdir()), "--csv", tmp_path / "t.csv")
    assert code == 0, err
    rows = [ln for ln in out.splitlines() if ln.startswith("| B ")]
    assert len(rows) == 2 and "always stay" in out and "| 100.0 [" in out
    table = list(csv.DictReader(open(tmp_path / "t.csv")))
    assert sorted(t["id"] for t in table) == ["optimal", "stay"]


def test_bad_paths_are_one_line_and_write_nothing(tmp_path, danctl):
    (tmp_path / "empty").mkdir()
    for paths, needle in (([tmp_path / "nope"], "does not exist"), ([tmp_path / "empty"], "no eval results")):
        code, out, err = danctl("table", *paths, "--csv", tmp_path / "t.csv")
        assert code == 2 and needle in one_error_line(err) and out == ""
    assert not (tmp_path / "t.csv").exists()


def test_table_of_the_zoo_prints_every_shipped_row(danctl):
    from pathlib import Path
    zoo = sorted((Path(__file__).resolve().parents[2] / "zoo").iterdir())     # what `danctl table zoo/*` gets
    code, out, err = danctl("table", *zoo)
    assert code == 0, err
    ids = [ln.split(" | ")[3] for ln in out.splitlines()[2:] if ln.startswith("| ")]   # past header and rule
    # a row's seeds are one table row; rows by task, then by number (D2 before D10)
    rows = sorted(dict.fromkeys(p.name.split("__")[0] for p in zoo),
                  key=lambda r: [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", r)])
    assert ids == rows and "| A4 | DAN(P) |" in out and "test500 500 envs × 1" in out


def test_a_quoted_pattern_is_expanded_as_the_shell_would(tmp_path, danctl, monkeypatch):
    from tests.eval.synthetic import pattern, write_eval
    monkeypatch.chdir(tmp_path)
    write_eval(tmp_path / "runs", "B4", 0, pattern(20, 18))
    write_eval(tmp_path / "runs", "B3", 0, pattern(20, 5))
    code, out, err = danctl("table", "runs/*", "--layout", "headline")
    assert code == 0 and "| B | B3 |" in out and "| B | B4 |" in out, err
    code, out, err = danctl("table", "runs/Q*")
    assert code == 2 and "runs/Q* matches nothing" in one_error_line(err) and out == ""
