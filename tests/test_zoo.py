"""The trained models shipped in zoo/: each loads with no dataset on disk and reproduces its own
test500 episodes (eval is a pure function of the policy and the episode)."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from dan.eval.evaluate import EvalConfig, evaluate
from dan.eval.runs import open_run
from dan.sim import task_spec

ZOO = Path(__file__).resolve().parents[1] / "zoo"
ROWS = sorted(p.name for p in ZOO.iterdir() if p.is_dir()) if ZOO.is_dir() else []


def test_the_zoo_holds_b4():
    assert "B4" in ROWS


def _envs(spec) -> int:
    """Test envs per row, kept within the suite's time: an image row renders every step (~2.4 s an
    env, up to 238 steps), a SARSOP row solves a POMDP for every env (~1 min of CPU)."""
    if spec.planner == "sarsop":
        return 1
    return 2 if task_spec(spec.task).observation == "image" else 12


@pytest.mark.parametrize("row", ROWS)
def test_a_zoo_run_reproduces_its_stored_test500_episodes(row, tmp_path):
    run = ZOO / row
    info = open_run(run)
    assert info.spec.id == row.split("__")[0]       # zoo/<id> (seed 0) and zoo/<id>__s<seed>
    stored = {(int(r["env"]), int(r["episode"])): r for r in csv.DictReader((run / "eval_test500" / "episodes.csv").open())}
    assert len(stored) == 500
    envs = _envs(info.spec)
    res = evaluate(EvalConfig(run=run, envs=envs, out=tmp_path / "ev"))
    for r in res.rows:
        want = stored[(r["env"], r["episode"])]
        assert int(r["success"]) == int(want["success"]) and r["steps"] == int(want["steps"])
        assert r["collisions"] == int(want["collisions"])
        assert r["discounted_return"] == pytest.approx(float(want["discounted_return"]), abs=1e-5)
