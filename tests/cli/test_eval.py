"""`danctl eval` (dan/cli/eval.py): its summary line and output files, and every bad argument or
run directory as one line that writes nothing. (What eval computes: tests/eval/.)"""

from __future__ import annotations

import re

import pytest

from tests.conftest import one_error_line
from tests.eval.test_runs import bad_runs


@pytest.mark.parametrize("args,needle", [
    (["--policy", "stay", "--task", "B", "--split", "nope"], "'nope' is not one of"),
    (["--policy", "stay", "--task", "B", "--envs", "0"], "--envs must be in 1..500"),
    (["--policy", "stay", "--task", "B", "--envs", "501"], "--envs must be in 1..500"),
    (["--policy", "greedy", "--task", "B"], "'greedy' is not one of 'expert'"),
    (["--policy", "stay"], "needs --task"),
    (["--policy", "stay", "--task", "E"], "'E' is not one of 'A'"),
    (["--task", "B"], "exactly one of"),
    (["--policy", "stay", "--task", "B", "--video", "2", "--envs", "1"], "--video must be in 0..1"),
])
def test_bad_input_is_one_line_and_writes_nothing(tmp_path, monkeypatch, danctl, args, needle):
    monkeypatch.chdir(tmp_path)
    code, out, err = danctl("eval", *args, "--out", tmp_path / "ev")
    assert code == 2 and needle in one_error_line(err) and err.count("\n") == 1, err
    assert list(tmp_path.iterdir()) == []


def test_cli_writes_summary(tmp_path, danctl):
    code, out, err = danctl("eval", "--policy", "optimal", "--task", "A", "--envs", "3", "-o", tmp_path / "ev")
    assert code == 0, err
    line = out.strip().splitlines()[-1]
    assert re.fullmatch(rf"wrote {re.escape(str(tmp_path / 'ev'))}: 3 episodes, success 100.0%, steps [\d.]+, "
                        r"collisions 0.0%, reward [\d.]+ in [\d.]+ s", line), line
    assert sorted(p.name for p in (tmp_path / "ev").iterdir()) == ["config.json", "episodes.csv", "summary.json"]


def test_bad_runs_are_one_line(b4_run, tmp_path, danctl):
    for path, needle in bad_runs(b4_run, tmp_path):
        code, _, err = danctl("eval", "--run", path, "--envs", "2", "--out", tmp_path / "ev")
        assert code == 2 and needle in one_error_line(err)
    code, _, err = danctl("eval", "--run", b4_run, "--task", "A", "--out", tmp_path / "ev")
    assert code == 2 and "B4 is a Task B row" in one_error_line(err) and "cannot run Task A" in err
    assert not (tmp_path / "ev").exists()
