"""What `danctl train` shows while it runs: one printed line per epoch (stage, epoch, train/val
loss and accuracy, lr, seconds), TensorBoard events whenever tensorboard is installed, and
Weights & Biases offline where wandb is installed."""

from __future__ import annotations

import importlib.util
import re

import pytest

from dan.errors import DanError
from dan.training.config import TrainConfig, config_identity
from dan.training.rundir import read_metrics

LINE = re.compile(r"^(\S+) epoch (\d+): train loss (\S+) acc (\S+) \| val loss (\d+\.\d{4}) acc (\S+) "
                  r"\| lr (\S+) \| (\d+\.\d) s")


def _train(gen_dataset, out, **kw):
    from dan.training.train import train
    return train(TrainConfig(arch="B3", regime="independent", data=gen_dataset, out=out, max_epochs=1,
                             epoch_batches=1, val_envs=1, progress=False, **kw))


def test_one_line_per_epoch_and_tensorboard_events(gen_dataset, tmp_path, capfd):
    out = tmp_path / "B3"
    _train(gen_dataset, out)
    err = capfd.readouterr().err
    lines = [m for m in map(LINE.match, err.splitlines()) if m]
    rows = read_metrics(out)
    assert len(lines) == len(rows) >= 2                  # one per epoch of every model trained
    for m, r in zip(lines, rows):
        assert (m.group(1), m.group(2)) == (r["stage"], r["epoch"])
        assert float(m.group(5)) == pytest.approx(float(r["val/loss"]), abs=1e-4)
    if importlib.util.find_spec("tensorboard") is not None:
        assert list((out / "tb").glob("events.out.tfevents.*"))


def test_wandb_is_bookkeeping_not_identity():
    a, b = TrainConfig(arch="B3", wandb=False), TrainConfig(arch="B3", wandb=True)
    assert config_identity(a) == config_identity(b)     # --resume with or without --wandb


@pytest.mark.skipif(importlib.util.find_spec("wandb") is not None, reason="wandb is installed here")
def test_wandb_without_the_package_is_a_one_line_error(gen_dataset, tmp_path):
    with pytest.raises(DanError, match=r"pip install 'danctl\[wandb\]'"):
        _train(gen_dataset, tmp_path / "w", wandb=True)


@pytest.mark.skipif(importlib.util.find_spec("wandb") is None, reason="wandb is not installed here "
                                                                    "(optional: pip install 'danctl[wandb]')")
def test_wandb_logs_offline_under_the_run(gen_dataset, tmp_path, monkeypatch):
    monkeypatch.delenv("WANDB_MODE", raising=False)
    out = tmp_path / "w"
    _train(gen_dataset, out, wandb=True)
    assert list((out / "wandb").glob("offline-run-*"))
