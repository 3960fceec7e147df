"""Training runs under eval: a real (tiny) trained B4 row (``b4_run``, tests/conftest.py) evaluates
deterministically, and a bad run directory is a one-line DanError. (`danctl eval --run` and
`danctl show run` on it: tests/cli/test_eval.py, tests/cli/test_show_run.py.)"""

from __future__ import annotations

import json
import shutil

import pytest

from dan.errors import DanError
from dan.eval.evaluate import EvalConfig, evaluate
from dan.eval.runs import open_run


def test_trained_row_evaluates_deterministically(b4_run, tmp_path):
    a = evaluate(EvalConfig(run=b4_run, envs=3, episodes_per_env=2, out=tmp_path / "a"))
    b = evaluate(EvalConfig(run=b4_run, envs=3, episodes_per_env=2, batch=1, out=tmp_path / "b"))
    assert a.rows == b.rows and len(a.rows) == 6
    row = a.summary["row"]
    assert (row["id"], row["task"], row["regime"], row["reference"]) == ("B4", "B", "e2e", False)
    assert "envs" in row["train_scale"]




def bad_runs(b4_run, tmp_path) -> list[tuple]:
    """(run directory, the refusal's words) for each way a run directory can be unusable."""
    no_model = tmp_path / "no_model"
    shutil.copytree(b4_run, no_model)
    (no_model / "best.pt").unlink()
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    damaged = tmp_path / "damaged"
    shutil.copytree(b4_run, damaged)
    (damaged / "config.json").write_text(json.dumps({"nothing": 1}))
    return [(tmp_path / "nope", "does not exist"), (foreign, "not a training run"), (damaged, "damaged"),
            (no_model, "no trained model")]


def test_bad_runs(b4_run, tmp_path):
    for path, needle in bad_runs(b4_run, tmp_path):
        with pytest.raises(DanError, match=needle):
            open_run(path)
    with pytest.raises(DanError, match="B4 is a Task B row.*cannot run Task A"):
        open_run(b4_run, "A")
