"""Training runs under eval: a real (tiny) trained B4 row evaluates, draws its models, and a bad
run directory is one line that writes nothing."""

from __future__ import annotations

import json
import shutil

import cv2
import pytest

from dan.errors import DanError
from dan.eval.evaluate import EvalConfig, evaluate
from dan.eval.runs import open_run
from tests.eval.test_evaluate import main_in_process

pytest.importorskip("dan.training.train", reason="the training stage (danctl train) is not on this branch yet")


@pytest.fixture(scope="session")
def b4_run(gen_dataset, tmp_path_factory):
    """B4 trained for 2 batches on the fixture dataset by danctl train's library call."""
    from dan.training.config import TrainConfig
    from dan.training.train import train
    out = tmp_path_factory.mktemp("runs") / "B4__e2e__s0"
    train(TrainConfig(arch="B4", regime="e2e", data=gen_dataset, out=out, max_epochs=1, epoch_batches=2, val_envs=1,
                      progress=False))
    return out


def test_trained_row_evaluates_deterministically(b4_run, tmp_path):
    a = evaluate(EvalConfig(run=b4_run, envs=3, episodes_per_env=2, out=tmp_path / "a"))
    b = evaluate(EvalConfig(run=b4_run, envs=3, episodes_per_env=2, batch=1, out=tmp_path / "b"))
    assert a.rows == b.rows and len(a.rows) == 6
    row = a.summary["row"]
    assert (row["id"], row["task"], row["regime"], row["reference"]) == ("B4", "B", "e2e", False)
    assert "envs" in row["train_scale"]


def test_show_run_draws_the_models(b4_run, tmp_path, monkeypatch, capsys):
    out = tmp_path / "model.png"
    code, err = main_in_process(monkeypatch, capsys, "show", "run", str(b4_run), "-o", str(out), "--index", "1")
    assert code == 0, err
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 500 and img.shape[1] > 1000


def test_bad_runs(b4_run, tmp_path, monkeypatch, capsys):
    no_model = tmp_path / "no_model"
    shutil.copytree(b4_run, no_model)
    (no_model / "best.pt").unlink()
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    damaged = tmp_path / "damaged"
    shutil.copytree(b4_run, damaged)
    (damaged / "config.json").write_text(json.dumps({"nothing": 1}))
    for path, needle in ((tmp_path / "nope", "does not exist"), (foreign, "not a training run"),
                         (damaged, "damaged"), (no_model, "no trained model")):
        with pytest.raises(DanError, match=needle):
            open_run(path)
        code, err = main_in_process(monkeypatch, capsys, "eval", "--run", str(path), "--envs", "2",
                                    "--out", str(tmp_path / "ev"))
        assert code == 2 and needle in err and err.count("\n") == 1
    code, err = main_in_process(monkeypatch, capsys, "eval", "--run", str(b4_run), "--task", "A",
                                "--out", str(tmp_path / "ev"))
    assert code == 2 and "B4 is a Task B row" in err and "cannot run Task A" in err
    assert not (tmp_path / "ev").exists()
