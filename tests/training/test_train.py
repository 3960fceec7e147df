"""train(cfg): refusals before anything is written; kill -9 and --resume equals an uninterrupted run."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from dan.errors import DanError
from dan.training.checkpoint import load_checkpoint
from dan.training.config import TrainConfig
from dan.training.rundir import read_metrics
from dan.training.train import train

ROOT = Path(__file__).resolve().parents[2]


def _cfg(data, out, arch="B4", **kw):
    base = dict(arch=arch, regime="e2e", data=data, out=out, max_epochs=3, epoch_batches=2, batch_size=10,
                progress=False, update="trajectory")
    base.update(kw)
    return TrainConfig(**base)


def _refused(cfg, match, out):
    before = sorted(p.name for p in out.iterdir()) if out.exists() else None
    with pytest.raises(DanError, match=match) as e:
        train(cfg)
    assert "\n" not in str(e.value)
    assert (sorted(p.name for p in out.iterdir()) if out.exists() else None) == before, "nothing written"


def test_bad_inputs_are_refused_before_anything_is_written(toy_noimg_dataset, tmp_path):
    out = tmp_path / "run"
    _refused(_cfg(toy_noimg_dataset, out, arch="Z9"), "unknown architecture", out)
    _refused(_cfg(toy_noimg_dataset, out, regime="independent"), "trains with --regime e2e", out)
    _refused(_cfg(toy_noimg_dataset, out, arch="B3"), "trains with --regime independent", out)
    bad = tmp_path / "arch.json"
    bad.write_text(json.dumps({"base": "B4", "id": "mine", "colour": "red"}))
    _refused(_cfg(toy_noimg_dataset, out, arch=None, arch_file=bad), "unknown field 'colour'", out)
    _refused(_cfg(toy_noimg_dataset, out, arch="C5"), "has no images", out)
    _refused(_cfg(toy_noimg_dataset, out, envs=99), "has only 6 train environments", out)
    _refused(_cfg(tmp_path / "nowhere", out), "does not exist", out)
    _refused(_cfg(toy_noimg_dataset, out, resume=True), "holds no run", out)
    assert not out.exists()


def test_a_regenerated_or_rechecked_dataset_keeps_its_runs(toy_noimg_dataset, tmp_path):
    """Rerunning `danctl gen` on a finished dataset rewrites its manifest's stats (timings), not its
    data: a run trained on it still resumes. So does a run that recorded the manifest's raw sha256."""
    from dan.datasets import GenConfig, generate
    from dan.training.rundir import dataset_fingerprint, legacy_fingerprint

    data = tmp_path / "ds"
    shutil.copytree(toy_noimg_dataset, data)
    out = tmp_path / "run"
    train(_cfg(data, out, max_epochs=1, epoch_batches=1))
    fp, raw = dataset_fingerprint(data), legacy_fingerprint(data)
    generate(GenConfig(envs=6, val=2, test=1, traj_per_env=5, out=data, workers=1, images=False, shard_envs=3))
    assert legacy_fingerprint(data) != raw, "the rerun rewrote the manifest's stats"
    assert dataset_fingerprint(data) == fp
    assert train(_cfg(data, out, max_epochs=1, epoch_batches=1, resume=True))["already_complete"]
    rec = json.loads((out / "config.json").read_text())
    rec["identity"]["data_fingerprint"] = legacy_fingerprint(data)
    (out / "config.json").write_text(json.dumps(rec))
    assert train(_cfg(data, out, max_epochs=1, epoch_batches=1, resume=True))["already_complete"]
    rec["identity"]["data_fingerprint"] = "0" * 64
    (out / "config.json").write_text(json.dumps(rec))
    _refused(_cfg(data, out, max_epochs=1, epoch_batches=1, resume=True), "another configuration .*data_fingerprint", out)


def test_out_holding_another_run_and_damaged_checkpoints(toy_noimg_dataset, tmp_path):
    out = tmp_path / "run"
    train(_cfg(toy_noimg_dataset, out, max_epochs=1, epoch_batches=1))
    _refused(_cfg(toy_noimg_dataset, out, max_epochs=1, epoch_batches=1, seed=1), "holds another run", out)
    _refused(_cfg(toy_noimg_dataset, out, max_epochs=1, epoch_batches=1), "already holds this run; pass --resume", out)
    assert train(_cfg(toy_noimg_dataset, out, max_epochs=1, epoch_batches=1, resume=True))["already_complete"]
    last = out / "last.pt"
    good = last.read_bytes()
    last.write_bytes(good[: len(good) // 3])
    _refused(_cfg(toy_noimg_dataset, out, max_epochs=1, epoch_batches=1, resume=True), "damaged", out)
    other = tmp_path / "a4"
    train(_cfg(toy_noimg_dataset, other, arch="A4", max_epochs=1, epoch_batches=1))
    shutil.copy(other / "last.pt", last)  # a foreign checkpoint under the right name
    _refused(_cfg(toy_noimg_dataset, out, max_epochs=1, epoch_batches=1, resume=True), "architecture 'A4', not 'B4'", out)


_SCRIPT = """
import sys, torch
from pathlib import Path
from dan.training.config import TrainConfig
from dan.training.train import train
train(TrainConfig(arch="B4", regime="e2e", data=Path(sys.argv[1]), out=Path(sys.argv[2]), max_epochs=3,
                  epoch_batches=2, batch_size=10, progress=False, update="segment", resume=sys.argv[3] == "1"))
"""


def _run(data, out, resume=False):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([sys.executable, "-c", _SCRIPT, str(data), str(out), "1" if resume else "0"], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _rows(out):
    return [{k: v for k, v in r.items() if k not in ("wall_s", "epoch_s", "cpu_s")} for r in read_metrics(out)]


def test_kill_9_then_resume_equals_an_uninterrupted_run(toy_noimg_dataset, tmp_path):
    ref, cut = tmp_path / "ref", tmp_path / "cut"
    p = _run(toy_noimg_dataset, ref)
    q = _run(toy_noimg_dataset, cut)
    # Kill the second run mid-way: once stage 1 (three epochs) is on disk, i.e. inside stage 2's first
    # epoch (of three stages). Poll often and kill at once: a toy epoch takes ~0.1-0.4 s, and a later kill (the old 0.5 s
    # wait) could land after the last epoch on a fast machine.
    deadline = time.time() + 600
    while time.time() < deadline and q.poll() is None:
        if (cut / "metrics.csv").is_file() and len(read_metrics(cut)) >= 3:
            break
        time.sleep(0.01)
    assert q.poll() is None, "the run ended before it could be killed; make it longer"
    q.send_signal(signal.SIGKILL)
    q.wait()
    killed_at = len(read_metrics(cut))
    assert 3 <= killed_at < 9, killed_at
    assert p.wait() == 0, p.stderr.read().decode()[-2000:]
    r = _run(toy_noimg_dataset, cut, resume=True)
    assert r.wait() == 0, r.stderr.read().decode()[-2000:]
    assert _rows(ref) == _rows(cut) and len(_rows(ref)) == 9
    a, b = (load_checkpoint(d / "best.pt", arch="B4")["model"] for d in (ref, cut))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert "resume B4" in (cut / "train.log").read_text()
