"""Data-parallel e2e training under torchrun (2 CPU processes, gloo) equals one process at the
same global batch, within float tolerance; the batch split, the refusals."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from dan.errors import DanError
from dan.training.checkpoint import load_checkpoint
from dan.training.config import TrainConfig
from dan.training.distributed import Dist, balanced_shares
from dan.training.rundir import read_metrics
from dan.training.train import train

ROOT = Path(__file__).resolve().parents[2]


def _args(data, out, update: str, epoch_batches: int, max_epochs: int = 1) -> list[str]:
    return ["train", "--arch", "B4", "--data", str(data), "-o", str(out), "--update", update,
            "--epoch-batches", str(epoch_batches), "--max-epochs", str(max_epochs), "--no-progress", "--seed", "3"]


def _run(args: list[str], nproc: int) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("WORLD_SIZE", None)
    launch = ["-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={nproc}"] if nproc > 1 else []
    return subprocess.run([sys.executable, *launch, "-m", "dan.cli.main", *args], env=env, capture_output=True,
                          text=True, timeout=900)


def _weights(out: Path, arch: str = "B4") -> dict[str, torch.Tensor]:
    return load_checkpoint(out / "last.pt", arch=arch)["model"]


def _checkpoint_rows(out: Path, arch="B4") -> list[dict]:
    return load_checkpoint(out / "last.pt", arch=getattr(arch, "id", arch))["rows"]


def _rows(out: Path) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in ("wall_s", "epoch_s")} for r in read_metrics(out)]


def _compare(one: Path, two: Path, r2: subprocess.CompletedProcess, same_log: bool = True, arch="B4") -> None:
    a, b = _weights(one, getattr(arch, "id", arch)), _weights(two, getattr(arch, "id", arch))
    start = _start_weights(arch)
    assert max((a[k] - start[k]).abs().max().item() for k in a) > 1e-2, "training moved the weights"
    diff = max((a[k] - b[k]).abs().max().item() for k in a)
    assert diff < 1e-4, f"2 processes differ from 1 by {diff:.2e}"
    ra, rb = _rows(one), _rows(two)
    assert [(r["stage"], r["epoch"], r["step"], r["event"], r["lr"]) for r in ra] == \
           [(r["stage"], r["epoch"], r["step"], r["event"], r["lr"]) for r in rb]
    # metrics.csv rounds to 6 significant digits, so two equal losses can print one step apart:
    # compare the unrounded values the checkpoint keeps, at the float32 error of a mean over the
    # validation set summed in another order (the ranks' partial sums).
    ca, cb = _checkpoint_rows(one, arch), _checkpoint_rows(two, arch)
    assert [r["stage"] for r in ca] == [r["stage"] for r in ra] and len(ca) == len(cb)
    for x, y in zip(ca, cb):
        assert x["val/loss"] == pytest.approx(y["val/loss"], rel=64 * torch.finfo(torch.float32).eps)
    assert len(r2.stdout.strip().splitlines()) == 1, "one summary line (rank 0's)"
    if same_log:  # rank 0 alone logs
        assert len((two / "train.log").read_text().splitlines()) == len((one / "train.log").read_text().splitlines())


def _start_weights(arch="B4") -> dict[str, torch.Tensor]:
    from dan.rng import seed_everything
    from dan.training.dan import build

    seed_everything(3)
    return build(arch, seed=3).state_dict()


@pytest.mark.parametrize("update,epoch_batches", [("trajectory", 2), pytest.param("segment", 1, marks=pytest.mark.slow)])
def test_two_process_torchrun_equals_one_process(toy_noimg_dataset, tmp_path, update, epoch_batches):
    """B4's three curriculum stages, one epoch each, the global batch all 30 trajectories (15 a rank)."""
    one, two = tmp_path / "one", tmp_path / "two"
    r1 = _run(_args(toy_noimg_dataset, one, update, epoch_batches), 1)
    assert r1.returncode == 0, r1.stderr[-3000:]
    r2 = _run(_args(toy_noimg_dataset, two, update, epoch_batches), 2)
    assert r2.returncode == 0, r2.stderr[-3000:]
    assert '"world_size": 2' in (two / "config.json").read_text()
    _compare(one, two, r2, same_log=False)


# A row with a C phase in the e2e regime (D5/D6 train theirs in the independent regime, refused
# under DDP; D7/D8 copy theirs): B4 with an LSTM controller trained alone first, fully observed.
B4C = {"base": "B4", "id": "B4C", "control": "lstm", "pretrained": "C", "control_training": "fully_observed"}


def test_controller_phase_under_two_process_torchrun_equals_one_process(toy_noimg_dataset, tmp_path):
    """The C phase (then B4's three stages, C frozen), one epoch of 2 batches each, data parallel:
    the weights and every phase's metrics (validation summed over the ranks) equal one process's.
    (Not caught here: a loss normalised by the rank's own steps; RMSProp's first steps on the
    controller, whose output layer starts at zero, are about lr * sign(grad).)"""
    import json

    from dan.training.archs import load_arch_file

    arch_file = tmp_path / "b4c.json"
    arch_file.write_text(json.dumps(B4C))
    one, two = tmp_path / "one", tmp_path / "two"

    def args(out):
        a = _args(toy_noimg_dataset, out, "trajectory", 2)
        return [*a[:1], "--arch-file", str(arch_file), *a[3:]]
    r1 = _run(args(one), 1)
    assert r1.returncode == 0, r1.stderr[-3000:]
    r2 = _run(args(two), 2)
    assert r2.returncode == 0, r2.stderr[-3000:]
    spec = load_arch_file(arch_file)
    _compare(one, two, r2, same_log=False, arch=spec)
    assert [r["stage"] for r in read_metrics(one)][0] == "C"
    a, b, start = _weights(one, "B4C"), _weights(two, "B4C"), _start_weights(spec)
    ctrl = [k for k in a if "controller" in k]
    moved = max((a[k] - start[k]).abs().max().item() for k in ctrl)
    diff = max((a[k] - b[k]).abs().max().item() for k in ctrl)
    assert ctrl and moved > 1e-3, f"the C phase moved the controller by {moved:.2e}"
    assert diff < 1e-5, f"the controller: 2 processes differ from 1 by {diff:.2e} (moved {moved:.2e})"


def _batch(B: int) -> dict:
    return {"mask": torch.ones(B, 8, dtype=torch.bool), "action": torch.arange(B * 8).view(B, 8),
            "map": torch.zeros(B, 19, 19)}


def test_shard_deals_whole_environments_balanced_by_length_and_masks_an_empty_one():
    # 6 environments of 2 trajectories; contiguous halves would give 3 long ones to rank 0.
    env = torch.tensor([0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5])
    length = torch.tensor([9, 9, 8, 8, 7, 7, 2, 2, 1, 1, 1, 1])
    b = {"mask": torch.arange(10).view(1, 10) < length.view(-1, 1), "action": torch.arange(12 * 10).view(12, 10),
         "env": env, "length": length}
    rows = balanced_shares(b, 2)
    assert sorted(torch.cat(rows).tolist()) == list(range(12))
    assert all(r.tolist() == sorted(r.tolist()) for r in rows)                     # order kept within a share
    for r in rows:                                                                 # whole environments, 3 each
        envs = env[r].tolist()
        assert len(set(envs)) == 3 and all(envs.count(e) == 2 for e in set(envs))
    loads = [int(length[r].sum()) for r in rows]
    assert sorted(loads) == [24, 32], loads        # the best split of 3 + 3 environments; contiguous: 48 vs 8
    shares = [Dist(rank=r, world=2).shard(b) for r in range(2)]
    assert [s["action"][:, 0].tolist() for s in shares] == [(rows[r] * 10).tolist() for r in range(2)]
    assert balanced_shares(b, 2)[0].tolist() == rows[0].tolist()                 # deterministic
    b = _batch(5)                                                                  # no env: each row its own group
    small = [Dist(rank=r, world=3).shard(_batch(2)) for r in range(3)]
    assert [int(s["mask"].sum()) for s in small] == [8, 8, 0]  # rank 2: a copy with no real steps
    assert small[2]["action"].shape == (1, 8)
    assert Dist().shard(b) is b


def test_ddp_refusals_are_one_line(toy_noimg_dataset, tmp_path, monkeypatch):
    for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        monkeypatch.delenv(k, raising=False)
    cfg = dict(arch="B4", regime="e2e", data=toy_noimg_dataset, out=tmp_path / "run", max_epochs=1, progress=False)
    with pytest.raises(DanError, match=r"--ddp: start the processes with torchrun \(torchrun --nproc-per-node N"):
        train(TrainConfig(**cfg, ddp=True))
    for arch in ("B3", "D5"):  # D5/D6 train C / C* in the independent regime: one process
        with pytest.raises(DanError, match="data-parallel training .* is for --regime e2e"):
            train(TrainConfig(**{**cfg, "arch": arch, "regime": "independent"}, ddp=True))
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
def test_killed_torchrun_then_resume_equals_one_uninterrupted_process(toy_noimg_dataset, tmp_path):
    """kill -9 of the whole torchrun job after its first checkpoint, then the same command with
    --resume: the weights and metrics are those of one process run without a break."""
    import signal
    import time

    one, two = tmp_path / "one", tmp_path / "two"
    def args(out):
        return _args(toy_noimg_dataset, out, "trajectory", 1, max_epochs=2)
    r1 = _run(args(one), 1)
    assert r1.returncode == 0, r1.stderr[-3000:]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node=2", "-m", "dan.cli.main",
           *args(two)]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 600
    while proc.poll() is None and time.time() < deadline:
        if (two / "metrics.csv").is_file() and len(read_metrics(two)) >= 1:
            break
        time.sleep(0.1)
    assert proc.poll() is None, "the job ended before it could be killed"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert 1 <= len(read_metrics(two)) < 4
    r2 = _run([*args(two), "--resume"], 2)
    assert r2.returncode == 0, r2.stderr[-3000:]
    assert "resume B4" in (two / "train.log").read_text()
    _compare(one, two, r2, same_log=False)
