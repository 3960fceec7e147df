"""The unstructured baselines' N x L x D search: each point trained shortly, the best by validation
loss retrained with the DAN schedule, the scale recorded, resumable, bad input refused."""

from __future__ import annotations

import json

import pytest
import torch

from dan.errors import DanError
from dan.training.checkpoint import load_checkpoint
from dan.training.config import TrainConfig
from dan.training.harness import Run
from dan.training.rundir import read_metrics
from dan.training.train import train

GRID = "3:16,32:32"  # two points: N = 3, L in {16, 32}, D = 32


def _cfg(data, out, **kw):
    base = dict(arch="U-B", regime="e2e", data=data, out=out, max_epochs=2, epoch_batches=2, batch_size=10,
                progress=False, update="trajectory", search_epochs=1, search_grid=GRID)
    base.update(kw)
    return TrainConfig(**base)


def _rows(out):
    return [{k: v for k, v in r.items() if k not in ("wall_s", "epoch_s", "cpu_s")} for r in read_metrics(out)]


def test_search_trains_each_point_briefly_then_retrains_the_best(toy_noimg_dataset, tmp_path):
    out = tmp_path / "U-B"
    s = train(_cfg(toy_noimg_dataset, out))
    doc = json.loads((out / "search.json").read_text())
    assert doc["grid"] == {"n_conv": [3], "lstm": [16, 32], "hidden": [32]} and doc["points"] == 2
    assert doc["epochs"] == 1 and doc["envs"] == 6 and doc["epoch_batches"] == 2
    losses = [r["best_val_loss"] for r in doc["results"]]
    assert [(r["lstm"], r["epochs"]) for r in doc["results"]] == [(16, 1), (32, 1)]
    for r in doc["results"]:  # each point is an ordinary run of one (shorter) epoch
        rows = read_metrics(out / r["dir"])
        assert len(rows) == 1 and float(rows[0]["val/loss"]) == pytest.approx(r["best_val_loss"], rel=1e-5)
    best = doc["results"][losses.index(min(losses))]
    assert doc["chosen"]["lstm"] == best["lstm"] == s["search"]["lstm"]
    rec = json.loads((out / "config.json").read_text())
    assert rec["spec"]["unstructured"]["lstm"] == best["lstm"], "config.json describes the chosen network"
    assert rec["search"]["results"] == doc["results"] and rec["search"]["epochs"] == 1
    assert len(read_metrics(out)) == 2, "the chosen point retrained with the full schedule (here --max-epochs 2)"
    from dan.eval.runs import load_policy, open_run
    net = load_policy(open_run(out, task="B"))
    assert net.models["unstructured"].lstm_size == best["lstm"]
    assert train(_cfg(toy_noimg_dataset, out, resume=True))["already_complete"]
    with pytest.raises(DanError, match=r"another configuration \(search.grid.lstm"):
        train(_cfg(toy_noimg_dataset, out, resume=True, search_grid="3:16:32"))


@pytest.mark.parametrize("cut", [3, 5])  # inside the second point; inside the final retraining
def test_search_interrupted_and_resumed_equals_uninterrupted(toy_noimg_dataset, tmp_path, monkeypatch, cut):
    kw = dict(search_epochs=2, epoch_batches=1)
    train(_cfg(toy_noimg_dataset, tmp_path / "ref", **kw))
    end_epoch, calls = Run.end_epoch, []

    def crash_after(self, *a, **k):
        event = end_epoch(self, *a, **k)  # the checkpoint is written, then the process "dies"
        calls.append(1)
        if len(calls) == cut:
            raise KeyboardInterrupt
        return event

    monkeypatch.setattr(Run, "end_epoch", crash_after)
    with pytest.raises(KeyboardInterrupt):
        train(_cfg(toy_noimg_dataset, tmp_path / "cut", **kw))
    monkeypatch.setattr(Run, "end_epoch", end_epoch)
    train(_cfg(toy_noimg_dataset, tmp_path / "cut", resume=True, **kw))
    ref, cut_ = (json.loads((tmp_path / d / "search.json").read_text()) for d in ("ref", "cut"))
    strip = lambda d: [{k: v for k, v in r.items() if k not in ("wall_s", "cpu_s")} for r in d["results"]]  # noqa: E731
    assert strip(ref) == strip(cut_) and ref["chosen"] == cut_["chosen"]
    assert _rows(tmp_path / "ref") == _rows(tmp_path / "cut")
    a, b = (load_checkpoint(tmp_path / d / "best.pt", arch="U-B")["model"] for d in ("ref", "cut"))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_search_bad_input_is_refused_before_anything_is_written(toy_noimg_dataset, tmp_path):
    out = tmp_path / "run"
    for kw, match in ((dict(search_envs=99), "--search-envs 99: .* has only 6 train environments"),
                      (dict(search_grid="3:16"), "--search-grid takes N:L:D"),
                      (dict(search_grid="3:0:32"), "--search-grid takes N:L:D"),
                      (dict(search_epochs=-1), "--search-epochs must be an integer >= 0"),
                      (dict(envs=99), "has only 6 train environments")):
        with pytest.raises(DanError, match=match) as e:
            train(_cfg(toy_noimg_dataset, out, **kw))
        assert "\n" not in str(e.value) and not out.exists()


def test_no_search_trains_the_spec_point(toy_noimg_dataset, tmp_path):
    out = tmp_path / "run"
    train(_cfg(toy_noimg_dataset, out, search_epochs=0, max_epochs=1, epoch_batches=1))
    assert not (out / "search").exists() and not (out / "search.json").exists()
    assert json.loads((out / "config.json").read_text())["spec"]["unstructured"]["lstm"] == 128
