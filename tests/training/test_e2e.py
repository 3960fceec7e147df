"""The e2e regime: the loss falls for one row of each task, the curriculum moves through its
stages, both update schedules, Task D's weighting."""

from __future__ import annotations

import pytest
import torch

from dan.training.config import TrainConfig
from dan.training.e2e import imitation
from dan.training.rundir import read_metrics
from dan.training.train import train


def _cfg(data, out, arch, **kw):
    base = dict(arch=arch, regime="e2e", data=data, out=out, max_epochs=3, epoch_batches=3, batch_size=10,
                progress=False, update="trajectory", ind_batch_size=32)
    base.update(kw)
    return TrainConfig(**base)


def _by_stage(rows):
    out: dict[str, list] = {}
    for r in rows:
        out.setdefault(r["stage"], []).append(r)
    return out


def test_A_and_B_rows_loss_falls_and_B_moves_through_its_curriculum(toy_noimg_dataset, tmp_path):
    for arch, stages in (("A4", ["full"]), ("B4", ["certain", "subsets"])):
        s = train(_cfg(toy_noimg_dataset, tmp_path / arch, arch, max_epochs=4, lr=3e-3))
        rows = read_metrics(tmp_path / arch)
        assert list(_by_stage(rows)) == stages and [r["stage"] for r in rows] == sorted(
            [r["stage"] for r in rows], key=stages.index), "stages in order, each once"
        for st, rs in _by_stage(rows).items():
            first, last = float(rs[0]["train/loss"]), float(rs[-1]["train/loss"])
            assert last < first, f"{arch} {st}: train loss {first} -> {last}"
        assert s["epochs"] == 4 * len(stages) and s["last_stage"] == stages[-1]


def test_segment_schedule_updates_once_per_segment(toy_noimg_dataset, tmp_path):
    seg = train(_cfg(toy_noimg_dataset, tmp_path / "seg", "B4", max_epochs=1, epoch_batches=1, update="segment"))
    traj = train(_cfg(toy_noimg_dataset, tmp_path / "traj", "B4", max_epochs=1, epoch_batches=1, update="trajectory"))
    assert traj["updates"] == 2  # one per batch, one batch in each of the 2 stages
    assert seg["updates"] > 2 * traj["updates"]


@pytest.mark.slow  # ~5 min on the shared 2-core machine (vision on images)
def test_C_and_D_rows_pretrain_vision_once_and_train_all_three_stages(toy_image_dataset, tmp_path):
    vis = tmp_path / "vision"
    for arch in ("C5", "D10"):
        cfg = _cfg(toy_image_dataset, tmp_path / arch, arch, max_epochs=2, epoch_batches=2, batch_size=5,
                   vision_dir=vis / arch[0])
        train(cfg)
        rows = read_metrics(tmp_path / arch)
        assert list(_by_stage(rows)) == ["certain", "subsets", "vision"]
        assert (vis / arch[0] / "best.pt").is_file() and (vis / arch[0] / "complete").is_file()
    mtime = (vis / "D" / "best.pt").stat().st_mtime_ns
    train(_cfg(toy_image_dataset, tmp_path / "D9", "D9", max_epochs=1, epoch_batches=1, batch_size=5,
               vision_dir=vis / "D"))
    assert (vis / "D" / "best.pt").stat().st_mtime_ns == mtime, "the shared CNN is reused, not retrained"
    assert "reusing the pre-trained CNN" in (tmp_path / "D9" / "train.log").read_text()


def test_task_D_weights_unexpected_steps_ten_times():
    values = torch.zeros(1, 3, 4)
    seg = {"mask": torch.tensor([[True, True, False]]), "action": torch.tensor([[0, 1, 2]]),
           "unexpected": torch.tensor([[False, True, True]])}
    plain, n, _ = imitation(values, seg, None)
    weighted, n2, _ = imitation(values, seg, 10.0)
    ln4 = torch.log(torch.tensor(4.0))
    assert n == n2 == 2 and torch.isclose(plain, 2 * ln4) and torch.isclose(weighted, 11 * ln4)
