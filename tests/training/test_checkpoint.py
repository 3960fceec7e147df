"""Checkpoints: atomic writes, validation of damaged/foreign files, no code execution, RNG state."""

from __future__ import annotations

import os
import pickle
import random

import numpy as np
import pytest
import torch

from dan.errors import DanError
from dan.training.checkpoint import load_checkpoint, rng_state, save_checkpoint, set_rng_state


def _model():
    torch.manual_seed(0)
    return torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.ReLU(), torch.nn.Linear(4, 2))


def test_roundtrip_model_optimizer_and_plain_state(tmp_path):
    m = _model()
    opt = torch.optim.RMSprop(m.parameters(), lr=1e-3, alpha=0.9)
    m(torch.randn(5, 3)).sum().backward()
    opt.step()
    p = tmp_path / "last.pt"
    save_checkpoint(p, {"model": m.state_dict(), "optimizer": opt.state_dict(), "epoch": 3,
                        "rows": [{"stage": "s1", "val/loss": 0.5}]}, arch="B4")
    d = load_checkpoint(p, arch="B4", model=_model(), kind="last")
    m2 = _model()
    m2.load_state_dict(d["model"])
    assert all(torch.equal(a, b) for a, b in zip(m.state_dict().values(), m2.state_dict().values()))
    opt2 = torch.optim.RMSprop(m2.parameters(), lr=1e-3, alpha=0.9)
    opt2.load_state_dict(d["optimizer"])
    assert d["epoch"] == 3 and d["rows"][0]["val/loss"] == 0.5
    assert [x.name for x in tmp_path.iterdir()] == ["last.pt"], "no temp file left"


def test_overwrite_is_atomic_a_failed_write_keeps_the_old_file(tmp_path, monkeypatch):
    p = tmp_path / "last.pt"
    save_checkpoint(p, {"model": _model().state_dict(), "epoch": 1}, arch="A4")
    before = p.read_bytes()

    def crash(*a, **k):
        raise KeyboardInterrupt  # e.g. Ctrl-C in the middle of torch.save

    monkeypatch.setattr(torch, "save", crash)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(p, {"model": _model().state_dict(), "epoch": 2}, arch="A4")
    assert p.read_bytes() == before
    assert [x.name for x in tmp_path.iterdir()] == ["last.pt"]


def test_truncated_file_is_a_one_line_error(tmp_path):
    p = tmp_path / "last.pt"
    save_checkpoint(p, {"model": _model().state_dict()}, arch="A4")
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(DanError, match="damaged") as e:
        load_checkpoint(p)
    assert "\n" not in str(e.value)


def test_garbage_and_missing_files(tmp_path):
    p = tmp_path / "x.pt"
    p.write_bytes(b"not a checkpoint at all")
    with pytest.raises(DanError, match="damaged or not a checkpoint"):
        load_checkpoint(p)
    with pytest.raises(DanError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.pt")


def test_foreign_tensor_file_wrong_arch_and_wrong_shapes(tmp_path):
    p = tmp_path / "foreign.pt"
    torch.save({"weight": torch.zeros(3)}, p)
    with pytest.raises(DanError, match="no 'danctl-checkpoint' format tag"):
        load_checkpoint(p)
    q = tmp_path / "b4.pt"
    save_checkpoint(q, {"model": _model().state_dict()}, arch="B4")
    with pytest.raises(DanError, match="architecture 'B4', not 'A4'"):
        load_checkpoint(q, arch="A4")
    other = torch.nn.Sequential(torch.nn.Linear(3, 5), torch.nn.ReLU(), torch.nn.Linear(5, 2))
    with pytest.raises(DanError, match="has shape"):
        load_checkpoint(q, model=other)
    with pytest.raises(DanError, match="does not fit"):
        load_checkpoint(q, model=torch.nn.Linear(3, 2))
    with pytest.raises(DanError, match="expected 'best'"):
        load_checkpoint(q, kind="best")


class _Payload:
    """Unpickling this runs code: it creates the marker file."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.makedirs, (self.marker,))


@pytest.mark.parametrize("how", ["torch", "pickle"])
def test_a_checkpoint_crafted_to_run_code_does_not_run_it(tmp_path, how):
    marker = tmp_path / "pwned"
    p = tmp_path / "evil.pt"
    payload = {"format": "danctl-checkpoint", "version": 1, "arch": "A4", "model": _Payload(marker)}
    if how == "torch":
        torch.save(payload, p)
    else:
        p.write_bytes(pickle.dumps(payload, protocol=2))  # the legacy format torch.load still reads
    # The payload really does run code under a plain unpickler (the test can fail).
    pickle.loads(pickle.dumps(_Payload(tmp_path / "control")))
    assert (tmp_path / "control").exists()
    with pytest.raises(DanError, match="refused to unpickle"):
        load_checkpoint(p)
    assert not marker.exists()


def test_rng_state_restores_every_stream(tmp_path):
    g = np.random.default_rng(5)
    torch.manual_seed(1)
    random.seed(2)
    np.random.seed(3)
    st = rng_state(g)
    p = tmp_path / "r.pt"
    save_checkpoint(p, {"rng": st}, arch="A4")
    want = (torch.rand(3), random.random(), np.random.rand(), g.random())
    set_rng_state(load_checkpoint(p)["rng"], g)
    got = (torch.rand(3), random.random(), np.random.rand(), g.random())
    assert torch.equal(want[0], got[0]) and want[1:] == got[1:]
