"""A killed eval resumes: finished batches are kept beside the output, a rerun evaluates only the
rest and publishes exactly what an uninterrupted eval would; another setting refuses the journal."""

from __future__ import annotations

import json
import os

import pytest

import dan.eval.evaluate as ev
from dan.errors import DanError
from dan.eval.evaluate import EvalConfig, evaluate
from dan.eval.journal import episodes_done, identity, journal_dir, open_journal

BASE = dict(policy="random", task="B", seed=3, episodes_per_env=2, batch=2)


def _failing_at(monkeypatch, n):
    """run_batch that fails on its ``n``-th call (fault injection); returns the list of calls' pairs."""
    real, calls = ev.run_batch, []

    def run(cfg, pairs, *a, **k):
        calls.append(list(pairs))
        if len(calls) == n:
            raise RuntimeError("power cut")
        return real(cfg, pairs, *a, **k)

    monkeypatch.setattr(ev, "run_batch", run)
    return calls


def test_a_killed_eval_resumes_where_it_stopped_and_publishes_the_uninterrupted_result(tmp_path, monkeypatch):
    evaluate(EvalConfig(**BASE, envs=6, out=tmp_path / "whole"))
    out = tmp_path / "runs" / "ev"
    calls = _failing_at(monkeypatch, 3)
    with pytest.raises(RuntimeError, match="power cut"):
        evaluate(EvalConfig(**BASE, envs=6, out=out))
    assert not out.exists() and sorted(p.name for p in journal_dir(out).iterdir()) == \
        [".lock", "identity.json", "part-00000.json", "part-00001.json"]
    assert episodes_done(out) == 8                                   # what reproduce's plan subtracts
    calls.clear()
    res = evaluate(EvalConfig(**BASE, envs=6, out=out))
    assert [p[0] for c in calls for p in c] == [4, 4, 5, 5]          # only the third batch ran again
    assert (out / "episodes.csv").read_bytes() == (tmp_path / "whole" / "episodes.csv").read_bytes()
    assert res.summary["resumed_episodes"] == 8
    assert not journal_dir(out).exists()


def test_a_resume_may_use_other_workers_batch_and_envs(tmp_path, monkeypatch):
    evaluate(EvalConfig(**BASE, envs=5, out=tmp_path / "whole"))
    out = tmp_path / "ev"
    _failing_at(monkeypatch, 2)
    with pytest.raises(RuntimeError):
        evaluate(EvalConfig(**{**BASE, "envs": 3}, out=out))       # envs 0, 1 finished
    monkeypatch.undo()
    res = evaluate(EvalConfig(**{**BASE, "batch": 1, "envs": 5}, workers=2, out=out))
    assert res.summary["resumed_episodes"] == 4
    assert (out / "episodes.csv").read_bytes() == (tmp_path / "whole" / "episodes.csv").read_bytes()


def test_another_setting_refuses_the_journal_and_restart_discards_it(tmp_path, monkeypatch):
    out = tmp_path / "ev"
    _failing_at(monkeypatch, 2)
    with pytest.raises(RuntimeError):
        evaluate(EvalConfig(**BASE, envs=4, out=out))
    monkeypatch.undo()
    with pytest.raises(DanError, match="another policy or setting.*--restart"):
        evaluate(EvalConfig(**{**BASE, "seed": 4}, envs=4, out=out))
    assert journal_dir(out).is_dir()                                 # refused: kept as it was
    res = evaluate(EvalConfig(**{**BASE, "seed": 4}, envs=4, out=out), restart=True)
    assert res.summary["resumed_episodes"] == 0
    evaluate(EvalConfig(**{**BASE, "seed": 4}, envs=4, out=tmp_path / "fresh"))
    assert (out / "episodes.csv").read_bytes() == (tmp_path / "fresh" / "episodes.csv").read_bytes()


def test_a_damaged_part_is_refused_by_name(tmp_path, monkeypatch):
    out = tmp_path / "ev"
    _failing_at(monkeypatch, 2)
    with pytest.raises(RuntimeError):
        evaluate(EvalConfig(**BASE, envs=4, out=out))
    monkeypatch.undo()
    part = journal_dir(out) / "part-00000.json"
    doc = json.loads(part.read_text())
    doc["rows"][0]["steps"] = -1
    part.write_text(json.dumps(doc))
    with pytest.raises(DanError, match="part-00000.json is damaged"):
        evaluate(EvalConfig(**BASE, envs=4, out=out))
    part.unlink()
    os.symlink(tmp_path / "elsewhere.json", part)
    with pytest.raises(DanError, match="symbolic link"):
        evaluate(EvalConfig(**BASE, envs=4, out=out))


def test_a_second_eval_of_the_same_output_is_refused_while_the_first_runs(tmp_path):
    out = tmp_path / "ev"
    with open_journal(out, {"x": 1}, set()):
        with pytest.raises(DanError, match="another eval is writing"):
            evaluate(EvalConfig(**BASE, envs=2, out=out))


def test_the_identity_follows_the_weights_and_not_the_workers(tmp_path):
    w = tmp_path / "best.pt"
    w.write_bytes(b"weights")
    cfg = EvalConfig(run=tmp_path, task="B").to_json()
    a = identity(cfg, {"best.pt": w}, "0.1.0")
    assert identity({**cfg, "workers": 8, "batch": 3, "envs": 7}, {"best.pt": w}, "0.1.0") == a
    w.write_bytes(b"other weights")
    assert identity(cfg, {"best.pt": w}, "0.1.0") != a
    # a default the row takes from the code (B1's trial budget) is part of it, not only the files
    assert identity(cfg, {}, "0.1.0", {"sarsop_trials": 400}) != identity(cfg, {}, "0.1.0", {"sarsop_trials": 100})


def test_a_run_s_eval_resumes_and_other_weights_are_refused(tmp_path, monkeypatch):
    import shutil
    from pathlib import Path

    zoo = Path(__file__).resolve().parents[2] / "zoo"
    run = tmp_path / "A4"
    run.mkdir()
    for f in ("config.json", "best.pt", "metrics.csv"):
        shutil.copy(zoo / "A4" / f, run / f)
    cfg = dict(run=run, envs=4, batch=2)
    whole = evaluate(EvalConfig(**cfg, out=tmp_path / "whole"))
    _failing_at(monkeypatch, 2)
    with pytest.raises(RuntimeError):
        evaluate(EvalConfig(**cfg))
    monkeypatch.undo()
    assert journal_dir(run / "eval_test500").is_dir()
    shutil.copy(zoo / "A4__s1" / "best.pt", run / "best.pt")           # another model in the run
    with pytest.raises(DanError, match="another policy or setting"):
        evaluate(EvalConfig(**cfg))
    shutil.copy(zoo / "A4" / "best.pt", run / "best.pt")
    res = evaluate(EvalConfig(**cfg))
    assert res.summary["resumed_episodes"] == 2 and res.rows == whole.rows


def test_a_solving_row_evaluates_a_few_envs_a_batch(tmp_path):
    """B1 and C1 spend ~a minute of solver time per env: the journal keeps 5 envs a batch, not 50."""
    import shutil
    from pathlib import Path

    from dan.eval.config import DEFAULT_BATCH, SOLVING_BATCH
    from dan.training.archs import ARCHS

    zoo = Path(__file__).resolve().parents[2] / "zoo"
    run = tmp_path / "B1"
    shutil.copytree(zoo / "B3", run)
    cfg = json.loads((run / "config.json").read_text())
    cfg["spec"] = ARCHS["B1"].to_dict()
    (run / "config.json").write_text(json.dumps(cfg))
    assert EvalConfig(run=run).resolved().batch == SOLVING_BATCH < DEFAULT_BATCH
    assert EvalConfig(run=zoo / "B3").resolved().batch == DEFAULT_BATCH
    assert EvalConfig(run=run, batch=7).resolved().batch == 7
