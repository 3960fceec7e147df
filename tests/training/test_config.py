"""TrainConfig: the paper's defaults, validation, derived values, JSON round trip, device."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from dan.errors import DanError
from dan.training.config import TrainConfig, config_identity, derived, resolve_device


def test_spec_defaults():
    c = TrainConfig(arch="B4")
    c.validate()
    assert (c.rmsprop_decay, c.patience, c.later_patience, c.decays, c.decay) == (0.9, 15, 5, 5, 0.8)
    d = derived(c, "B4", "B")
    assert (d.lr, d.batch_size, d.bptt, d.out) == (1e-3, 100, 4, Path("runs/B4__e2e__s0"))
    d = derived(dataclasses.replace(c, seed=3, regime="independent"), "D10", "D")
    assert (d.lr, d.bptt, d.run_name) == (5e-4, 8, "D10__independent__s3")
    u = derived(c, "U-B", "B", unstructured=True)
    assert (u.lr, u.batch_size, u.bptt) == (5e-4, 64, 8)
    o = derived(dataclasses.replace(c, lr=0.1, batch_size=7, bptt=2, out=Path("x")), "B4", "B")
    assert (o.lr, o.batch_size, o.bptt, o.out) == (0.1, 7, 2, Path("x"))


def test_every_field_is_documented():
    src = Path("dan/training/config.py").read_text()
    for f in dataclasses.fields(TrainConfig):
        line = next(ln for ln in src.splitlines() if ln.strip().startswith(f"{f.name}:"))
        assert "#" in line, f"field {f.name} has no one-line doc"


@pytest.mark.parametrize("kw,msg", [
    ({}, "exactly one of --arch"),
    ({"arch": "B4", "arch_file": Path("x.json")}, "exactly one of --arch"),
    ({"arch": "B4", "regime": "joint"}, "unknown regime"),
    ({"arch": "B4", "device": "tpu"}, "unknown device"),
    ({"arch": "B4", "seed": -1}, "--seed"),
    ({"arch": "B4", "max_epochs": 0}, "--max-epochs"),
    ({"arch": "B4", "envs": 0}, "--envs"),
    ({"arch": "B4", "workers": -2}, "--workers"),
    ({"arch": "B4", "lr": -1.0}, "--lr"),
    ({"arch": "B4", "decay": 1.5}, r"decay \(--config FILE\)"),   # no flag: a field of --config FILE
    ({"arch": "B4", "update": "epoch"}, "unknown update"),
    ({"arch": "B4", "clip_norm": 0}, r"clip_norm \(--config FILE\)"),
])
def test_validate_refuses_bad_values(kw, msg):
    with pytest.raises(DanError, match=msg) as e:
        TrainConfig(**kw).validate()
    assert "\n" not in str(e.value)


def test_json_roundtrip_and_unknown_fields():
    c = TrainConfig(arch="A4", data=Path("/d"), out=Path("/o"), envs=5)
    assert TrainConfig.from_json(c.to_json()) == c
    with pytest.raises(DanError, match="unknown train config fields bogus"):
        TrainConfig.from_json({**c.to_json(), "bogus": 1})


def test_identity_ignores_speed_and_bookkeeping_only():
    a = TrainConfig(arch="A4")
    assert config_identity(a) == config_identity(dataclasses.replace(a, device="cpu", threads=2, resume=True,
                                                                     max_epochs=3))
    assert config_identity(a) != config_identity(dataclasses.replace(a, workers=2))
    assert config_identity(a) != config_identity(dataclasses.replace(a, seed=1))


def test_resolve_device():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(DanError, match="no CUDA device"):
            resolve_device("cuda")
    with pytest.raises(DanError, match="unknown device"):
        resolve_device("gpu")
