"""Reusing another row's trained part (D7 <- D5's C): every bad reused run is one line, nothing written."""

from __future__ import annotations

import json
import pickle
import shutil

import pytest

from dan.errors import DanError
from dan.training.checkpoint import load_checkpoint, save_checkpoint
from dan.training.config import TrainConfig
from dan.training.train import train


def _cfg(data, out, arch, regime, vis, **kw):
    base = dict(arch=arch, regime=regime, data=data, out=out, max_epochs=1, epoch_batches=1, batch_size=5,
                ind_batch_size=32, progress=False, update="trajectory", vision_dir=vis)
    base.update(kw)
    return TrainConfig(**base)


@pytest.fixture(scope="module")
def runs(toy_image_dataset, tmp_path_factory):
    """Finished D5 and D6 runs (one epoch per phase) in runs/, and the shared vision CNN."""
    root = tmp_path_factory.mktemp("reuse")
    for arch in ("D5", "D6"):
        train(_cfg(toy_image_dataset, root / "runs" / f"{arch}__independent__s0", arch, "independent", root / "vision"))
    return root


def _refused(cfg, match, out):
    before = sorted(p.name for p in out.parent.iterdir())
    with pytest.raises(DanError, match=match) as e:
        train(cfg)
    assert "\n" not in str(e.value)
    assert not out.exists() and sorted(p.name for p in out.parent.iterdir()) == before, "nothing written"


def test_bad_reused_runs_are_refused_in_one_line(runs, toy_image_dataset, tmp_path):
    d5, d6, vis = runs / "runs" / "D5__independent__s0", runs / "runs" / "D6__independent__s0", runs / "vision"
    out = tmp_path / "D7__e2e__s0"
    cfg = lambda **kw: _cfg(toy_image_dataset, out, "D7", "e2e", vis, **kw)  # noqa: E731
    _refused(cfg(), "D7 reuses C from D5: .* holds no run .*or pass --reuse D5=DIR", out)
    _refused(cfg(reuse=(f"D5={d6}",)), "is a run of 'D6', not D5", out)
    _refused(cfg(reuse=(f"D5={d5}", f"D6={d6}")), "D7 reuses nothing from D6", out)
    _refused(cfg(reuse=("D5",)), "--reuse takes ROW=DIR", out)
    # A D7 variant that takes C* (behind fixed filter) where it says its C is fully observed.
    arch = tmp_path / "d7x.json"
    arch.write_text(json.dumps({"base": "D7", "id": "D7x", "reused": [["C", "D6"]]}))
    _refused(_cfg(toy_image_dataset, out, None, "e2e", vis, arch_file=arch, reuse=(f"D6={d6}",)),
             "controller has control_training 'behind_fixed', D7x needs 'fully_observed'", out)

    def tampered(name, edit):
        bad = tmp_path / name
        shutil.copytree(d5, bad)
        edit(bad)
        return (f"D5={bad}",)

    def unfinished(p):  # best.pt of a stage, as while D5 is still training
        ck = load_checkpoint(p / "best.pt", arch="D5")
        save_checkpoint(p / "best.pt", {"model": ck["model"], "stage": "C", "epoch": 1}, "D5", kind="best")

    def other_data(p):
        rec = json.loads((p / "config.json").read_text())
        rec["data"]["fingerprint"] = "0" * 64
        (p / "config.json").write_text(json.dumps(rec))

    _refused(cfg(reuse=tampered("unfinished", unfinished)), "is not finished", out)
    _refused(cfg(reuse=tampered("other", other_data)), "trained on another dataset", out)
    _refused(cfg(reuse=tampered("nobest", lambda p: (p / "best.pt").unlink())), "has no best.pt", out)
    _refused(cfg(reuse=tampered("cut", lambda p: (p / "best.pt").write_bytes((p / "best.pt").read_bytes()[:999]))),
             "damaged", out)
    pwned = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            import os
            return os.system, (f"touch {pwned}",)

    evil = tampered("evil", lambda p: (p / "best.pt").write_bytes(pickle.dumps({"model": Evil()})))
    _refused(cfg(reuse=evil), r"best.pt is (damaged|not a danctl checkpoint)", out)
    assert not pwned.exists(), "a crafted checkpoint ran code"


def test_resume_refuses_a_reused_run_that_changed(runs, toy_image_dataset, tmp_path):
    d5, vis = runs / "runs" / "D5__independent__s0", runs / "vision"
    mine = tmp_path / "D5"
    shutil.copytree(d5, mine)
    out = tmp_path / "D7"
    cfg = _cfg(toy_image_dataset, out, "D7", "e2e", vis, reuse=(f"D5={mine}",))
    train(cfg)
    assert train(TrainConfig(**{**cfg.__dict__, "resume": True}))["already_complete"]
    ck = load_checkpoint(mine / "best.pt", arch="D5")   # D5 retrained: another controller
    ck["model"]["models.controller.out.bias"] += 1.0
    save_checkpoint(mine / "best.pt", {"model": ck["model"], "stage": "final", "epoch": -1}, "D5", kind="best")
    with pytest.raises(DanError, match=r"holds a run of another configuration \(reused.C:"):
        train(TrainConfig(**{**cfg.__dict__, "resume": True}))
