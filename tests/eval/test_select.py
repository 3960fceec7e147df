"""`danctl select` (dan.eval.select): a run trained with --snapshots gets the best.pt that succeeds
most in closed loop on val envs; the validation loss's choice is kept; bad input is one line."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import pytest
import torch

from dan.errors import DanError
from dan.eval.runs import open_run, table_row
from dan.eval.select import select
from dan.training.checkpoint import load_checkpoint, save_checkpoint

ZOO_A4 = Path(__file__).resolve().parents[2] / "zoo" / "A4" / "best.pt"


def _train(data, out, snapshots):
    from dan.training.config import TrainConfig
    from dan.training.train import train

    train(TrainConfig(arch="A4", data=data, out=out, max_epochs=3, epoch_batches=2, val_envs=1, progress=False,
                      snapshots=snapshots))
    return out


@pytest.fixture(scope="module")
def a4_snap(gen_dataset, tmp_path_factory):
    """A4 trained 3 epochs of 2 batches with --snapshots (and once without). Read only."""
    root = tmp_path_factory.mktemp("select")
    return _train(gen_dataset, root / "snap", True), _train(gen_dataset, root / "plain", False)


@pytest.fixture
def run(a4_snap, tmp_path):
    out = tmp_path / "A4__e2e__s0"
    shutil.copytree(a4_snap[0], out)
    return out


def _model(path):
    return load_checkpoint(path, kind="best")["model"]


def test_snapshots_are_every_epoch_s_model_and_change_no_weight(a4_snap):
    snap, plain = a4_snap
    assert sorted(p.name for p in (snap / "snapshots").iterdir()) == ["full-0001.pt", "full-0002.pt", "full-0003.pt"]
    a, b = _model(snap / "best.pt"), _model(plain / "best.pt")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert not (plain / "snapshots").exists()
    last = _model(snap / "snapshots" / "full-0003.pt")
    assert all(torch.equal(last[k], load_checkpoint(snap / "last.pt")["model"][k]) for k in last)


def test_the_most_successful_snapshot_becomes_best_pt_and_the_loss_s_choice_is_kept(run):
    # a strong model among the tiny run's snapshots: the shipped A4's weights, as epoch 2's
    strong = load_checkpoint(ZOO_A4, kind="best")["model"]
    save_checkpoint(run / "snapshots" / "full-0002.pt", {"model": strong, "stage": "full", "epoch": 2}, "A4",
                    kind="best")
    before = (run / "best.pt").read_bytes()
    s = select(run, envs=6)
    assert s["chosen"]["epoch"] == 2 and s["chosen"]["success_rate"] > 0.5
    losses = {int(r["epoch"]): float(r["val/loss"]) for r in csv.DictReader(open(run / "metrics.csv"))}
    assert s["loss_choice"]["epoch"] == min(losses, key=losses.get) != 2
    assert (run / "best_loss.pt").read_bytes() == before
    got = _model(run / "best.pt")
    assert all(torch.equal(got[k], strong[k]) for k in strong)
    rows = list(csv.DictReader(open(run / "select_val" / "candidates.csv")))
    assert [int(r["epoch"]) for r in rows] == [1, 2, 3] and all(r["episodes"] == "6" for r in rows)
    assert json.loads((run / "select_val" / "selection.json").read_text())["chosen"]["epoch"] == 2
    assert "chosen by success on 6 val envs" in table_row(open_run(run))["train_scale"]
    # chosen again from the same snapshots: best_loss.pt still the loss's choice
    assert select(run, envs=6, workers=2)["chosen"]["epoch"] == 2
    assert (run / "best_loss.pt").read_bytes() == before
    assert list(csv.DictReader(open(run / "select_val" / "candidates.csv"))) == rows


def test_refusals_write_nothing(run, tmp_path):
    best = (run / "best.pt").read_bytes()
    (run / "eval_test500").mkdir()
    with pytest.raises(DanError, match="eval_test500 holds the results"):
        select(run, envs=2)
    (run / "eval_test500").rmdir()
    with pytest.raises(DanError, match="test500 is for the final evaluation"):
        select(run, envs=2, split="test500")
    outside = tmp_path / "elsewhere.pt"
    shutil.copyfile(run / "snapshots" / "full-0001.pt", outside)
    for p in (run / "snapshots").iterdir():
        p.unlink()
    (run / "snapshots" / "full-0001.pt").symlink_to(outside)   # a link out of the run is no snapshot
    with pytest.raises(DanError, match="holds no snapshot"):
        select(run, envs=2)
    shutil.rmtree(run / "snapshots")
    with pytest.raises(DanError, match="train it with --snapshots"):
        select(run, envs=2)
    assert (run / "best.pt").read_bytes() == best
    assert not (run / "best_loss.pt").exists() and not (run / "select_val").exists()


def test_the_command_prints_one_line(run, danctl):
    code, out, err = danctl("select", "--run", run, "--envs", "2", "--no-progress")
    assert code == 0, err
    assert out.startswith(f"selected {run}: full epoch ") and "val loss's choice, epoch 3" in out
    code, _, err = danctl("select", "--run", run / "nope", "--envs", "2")
    assert code == 2 and err.strip().startswith("danctl: error: run directory")
