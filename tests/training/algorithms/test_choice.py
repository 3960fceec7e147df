"""Which path each fused kernel takes (``dan.training.algorithms.choice``): forced by
DANCTL_NATIVE, measured once and then read from the cache beside the build, recorded in a run's
config.json and log; DANCTL_NATIVE_MARCH's builds (their own cache keys) equal the torch path."""

from __future__ import annotations

import json
import platform
import shutil
from pathlib import Path

import pytest
import torch

from dan.errors import DanError
from dan.training.algorithms import choice, fused, native
from dan.training.algorithms import filter as fl
from dan.training.algorithms import planner as pl

has_cc = pytest.mark.skipif(not (shutil.which("cc") or shutil.which("gcc")), reason="no C compiler here")
F32 = torch.float32


@pytest.fixture
def fresh(tmp_path, monkeypatch):
    """A private cache and no decision made yet in this process (as in a new one)."""
    monkeypatch.setenv("DANCTL_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(native, "_LIBS", {})
    monkeypatch.setattr(choice, "_MEASURED", {})
    return tmp_path


def _vi_case(U=2, n=7):
    g = torch.Generator().manual_seed(1)
    R = torch.randn(U, 4, 4, n, n, generator=g)
    K = torch.randn(16, 36, generator=g).softmax(-1).view(4, 4, 4, 3, 3)
    return R, K, torch.zeros(U, 4, n, n, dtype=torch.bool)


def _spy(monkeypatch, name):
    calls = []
    real = getattr(native, name)
    monkeypatch.setattr(native, name, lambda *a, **k: calls.append(1) or real(*a, **k))
    return calls


@has_cc
def test_danctl_native_forces_the_path(fresh, monkeypatch):
    x = torch.zeros(2)
    monkeypatch.setenv("DANCTL_NATIVE", "1")
    d = choice.decisions()
    assert {v["path"] for v in d.values()} == {"c"} and set(d) == set(choice.KERNELS)
    assert "DANCTL_NATIVE=1" in d["vi_hom"]["why"] and choice.use("vi_hom", x)
    assert not choice.use("vi_hom", x.double())                 # float64 (gradcheck) stays on torch
    assert choice.decisions("cuda")["hf"]["path"] == "torch"
    monkeypatch.setenv("DANCTL_NATIVE", "0")
    monkeypatch.setattr(native, "_LIBS", {})
    d = choice.decisions()
    assert {v["path"] for v in d.values()} == {"torch"} and "DANCTL_NATIVE=0" in d["hf"]["why"]
    assert not choice.use("hf", x)
    R, K, term = _vi_case()
    calls = _spy(monkeypatch, "vi_forward")
    pl.value_iteration(R, K, term, 3, backup="softmax")
    assert calls == []
    monkeypatch.setenv("DANCTL_NATIVE", "sometimes")
    with pytest.raises(DanError, match="DANCTL_NATIVE"):
        choice.decisions()


@has_cc
def test_a_measured_decision_is_cached_beside_the_build_and_reused(fresh, monkeypatch):
    monkeypatch.delenv("DANCTL_NATIVE", raising=False)
    made = []

    def fake_measure():                                         # the C homogeneous VI "lost" on this machine
        made.append(1)
        return {k: {"path": "torch" if k == "vi_hom" else "c", "why": "c measured 0.50x torch" if k == "vi_hom"
                    else "c measured 3.00x torch", "c_ms": 1.0, "torch_ms": 1.0} for k in choice.KERNELS}

    monkeypatch.setattr(choice, "measure", fake_measure)
    d = choice.decisions()
    assert made == [1] and d["vi_hom"] == fake_measure()["vi_hom"] | {"cached": False}
    made.clear()
    so = native.build().artifact()
    files = list(so.parent.glob(f"{so.stem}.paths-*.json"))
    assert len(files) == 1 and json.loads(files[0].read_text())["kernels"]["vi_hom"]["path"] == "torch"
    monkeypatch.setattr(choice, "_MEASURED", {})               # a later process: read, not measured
    d = choice.decisions()
    assert made == [] and d["vi_hom"]["path"] == "torch" and d["vi_hom"]["cached"] and d["hf"]["path"] == "c"
    R, K, term = _vi_case()
    calls = _spy(monkeypatch, "vi_forward")
    pl.value_iteration(R, K, term, 3, backup="softmax")
    assert calls == []                                         # the torch path ran
    assert choice.use("hf", torch.zeros(1)) and not choice.use("vi_hom", torch.zeros(1))
    with choice.forced("c"):
        pl.value_iteration(R, K, term, 3, backup="softmax")
    assert calls == [1]
    files[0].write_text("{not json")                           # damaged: measured again
    monkeypatch.setattr(choice, "_MEASURED", {})
    choice.decisions()
    assert made == [1]


@has_cc
def test_the_measurement_is_short_leaves_the_random_state_and_works_without_gradients(fresh, monkeypatch):
    monkeypatch.delenv("DANCTL_NATIVE", raising=False)
    torch.manual_seed(3)
    state = torch.get_rng_state()
    with torch.inference_mode():                               # first use may come in an evaluation
        d = choice.decisions()
    assert torch.equal(torch.get_rng_state(), state)
    assert set(d) == set(choice.KERNELS)
    for v in d.values():
        assert v["path"] in ("c", "torch") and v["why"].startswith("c measured") and v["c_ms"] > 0 and not v["cached"]
        assert (v["path"] == "c") == (v["torch_ms"] > 0 and float(v["why"].split()[2][:-1]) > 1.0)


@has_cc
def test_the_march_knob_changes_the_build_and_its_cache_key(fresh, monkeypatch):
    monkeypatch.setenv("DANCTL_NATIVE", "1")                 # the build itself (DANCTL_NATIVE=0 builds nothing)
    keys = {}
    for m in ("native", "x86-64-v3", "x86-64-v2"):
        monkeypatch.setenv("DANCTL_NATIVE_MARCH", m)
        assert native.march() == m and f"-march={m}" in native.build().flags
        keys[m] = native.build().artifact().name
        assert choice._cache_file().name.startswith(Path(keys[m]).stem)
    assert len(set(keys.values())) == 3
    monkeypatch.delenv("DANCTL_NATIVE_MARCH")
    assert native.march() == "native" and native.build().artifact().name == keys["native"]
    monkeypatch.setenv("DANCTL_NATIVE_MARCH", "x86-64-v3 -O0")
    with pytest.raises(DanError, match="DANCTL_NATIVE_MARCH"):
        native.build()


def test_a_run_records_each_kernel_s_path_in_config_json_and_its_log(toy_noimg_dataset, fresh, monkeypatch):
    from dan.training.config import TrainConfig
    from dan.training.train import train
    monkeypatch.setenv("DANCTL_NATIVE", "0")
    out = fresh / "run"
    train(TrainConfig(arch="B4", regime="e2e", data=toy_noimg_dataset, out=out, max_epochs=1, epoch_batches=1,
                      batch_size=10, progress=False, update="trajectory"))
    rec = json.loads((out / "config.json").read_text())
    assert set(rec["kernels"]) == set(choice.KERNELS)
    assert rec["kernels"]["vi_hom"]["path"] == "torch" and "DANCTL_NATIVE=0" in rec["kernels"]["vi_hom"]["why"]
    assert "kernels: hf torch (no C kernels: disabled by DANCTL_NATIVE=0)" in (out / "train.log").read_text()


# --- the named -march builds against the torch path -------------------------------------------

# Rounding bounds (float32, unit roundoff u = 2^-24): a value computed through r roundings is
# within r·u·s of the exact one, s the magnitude of the terms it is made of; two float32 paths
# then differ by at most twice that. r counts along the longest chain of dependent operations (a
# sum of m products: 2m roundings), s is the quantity's largest magnitude (beliefs and their
# sums are non-negative; the gradients come from random output gradients, no systematic
# cancellation). Worst-case bounds, not fitted to the observed differences.
U32 = 2.0 ** -24
_NEEDS = {"x86-64-v2": {"ssse3", "sse4_1", "sse4_2", "popcnt", "cx16"},
          "x86-64-v3": {"avx", "avx2", "fma", "bmi1", "bmi2", "f16c", "movbe"}}


def _cpu_runs(march: str) -> bool:
    if platform.machine() not in ("x86_64", "AMD64"):
        return False
    try:
        flags = {f for ln in Path("/proc/cpuinfo").read_text().splitlines() if ln.startswith("flags")
                 for f in ln.split(":", 1)[1].split()}
    except OSError:
        return False
    return _NEEDS["x86-64-v2"] <= flags and (march == "x86-64-v2" or _NEEDS[march] <= flags)


def _within(got, want, roundings):
    tol = 2 * roundings * U32 * float(want.abs().max())
    err = float((got - want).abs().max())
    assert err <= tol, f"max |difference| {err:.3g} > bound {tol:.3g} ({roundings} roundings)"


def _both(fn, monkeypatch, spy):
    calls = _spy(monkeypatch, spy)
    with choice.forced("c"):
        c = fn()
    assert calls, f"the C path ({spy}) did not run"
    with choice.forced("torch"):
        t = fn()
    assert len(calls) == 1
    return c, t


@has_cc
@pytest.mark.parametrize("march", ["x86-64-v2", "x86-64-v3"])
def test_kernels_of_a_named_march_build_equal_the_torch_path(march, fresh, monkeypatch):
    if not _cpu_runs(march):
        pytest.skip(f"this CPU cannot run {march} code")
    monkeypatch.setenv("DANCTL_NATIVE", "1")                 # C against torch: the C build is the subject
    monkeypatch.setenv("DANCTL_NATIVE_MARCH", march)
    assert native.library() is not None, native.reason()
    assert f"-march={march}" in native.build().flags
    g = torch.Generator().manual_seed(7)
    n, B, L, H = 19, 5, 5, 12
    S = 4 * n * n
    K = torch.randn(16, 36, generator=g).mul(2).softmax(-1).view(4, 4, 4, 3, 3)
    b0 = torch.rand(B, 4, n, n, generator=g)
    b0 /= b0.sum((1, 2, 3), keepdim=True)
    Z = torch.rand(B, L, 4, n, n, generator=g) + 1e-3
    act = torch.randint(0, 4, (B, L), generator=g)
    skip0 = torch.arange(B) % 2 == 0
    gout = torch.randn(B, L, 4, n, n, generator=g)

    # Filter: per step a 36-term prediction, the correction, an S-term normaliser and the division.
    step = 2 * 36 + 1 + S + 1

    def hf():
        Kl, Zl = K.clone().requires_grad_(), Z.clone().requires_grad_()
        out = fl.hf_rollout(b0, Kl, Zl, act, first=skip0)
        return (out.detach(), *torch.autograd.grad(out, (Kl, Zl), gout))

    (c_b, c_gK, c_gZ), (t_b, t_gK, t_gZ) = _both(hf, monkeypatch, "hf_forward")
    _within(c_b, t_b, L * step)
    _within(c_gZ, t_gZ, 2 * L * step)                          # the forward's chain, then back through it
    _within(c_gK, t_gK, 2 * L * step + 2 * B * L * n * n)      # and a sum over every row, step and cell

    # Filter + QMDP read-out over T steps, BPTT cut every 4: values are S-term dot products.
    T, M = 8, 6
    P = torch.rand(M, 4, n, n, generator=g) + 1e-3
    zidx = torch.randint(0, M, (B, T), generator=g)
    Q = torch.randn(2, 4, 4, n, n, generator=g)
    qidx, lengths = torch.arange(B) % 2, torch.tensor([T, T - 3, T, 1, T - 1])
    act_t = torch.randint(0, 4, (B, T), generator=g)
    gv = torch.randn(B, T, 4, generator=g)

    def hfq():
        Kl, Pl, Ql = (x.clone().requires_grad_() for x in (K, P, Q))
        v = fused.hf_qmdp_trajectories(b0, Kl, Pl, zidx, Ql, qidx, act_t, lengths, cut=4)
        return (v.detach(), *torch.autograd.grad(v, (Kl, Pl, Ql), gv))

    (c_v, *c_g), (t_v, *t_g) = _both(hfq, monkeypatch, "hfq_forward")
    chain = T * step + 2 * S
    _within(c_v, t_v, chain)
    for got, want, terms in zip(c_g, t_g, (B * T * n * n, B * T, B * T * 4), strict=True):   # gK, gP, gQ
        _within(got, want, 2 * chain + 2 * terms)

    # VI: per sweep the soft-max backup (max, 4 exponentials — the C polynomial within 4 u — and
    # their sums, ~20 roundings), a 36-term expectation, Q = R + γ·live·E.
    sweep = 20 + 2 * 36 + 3
    Uv = 3
    R = torch.randn(Uv, 4, 4, n, n, generator=g)
    terminal = torch.zeros(Uv, 4, n, n, dtype=torch.bool)
    terminal[:, :, n // 2, n // 3] = True
    gQ = torch.randn(Uv, 4, 4, n, n, generator=g)
    Kh = (torch.randn(Uv, 4, 4, 36, n, n, generator=g).mul(2).softmax(3).view(Uv, 4, 4, 4, 3, 3, n, n)
          .permute(0, 1, 2, 6, 7, 3, 4, 5))
    for kern, spy, k_terms in ((K, "vi_forward", Uv * H * n * n), (Kh, "vi_het_forward", H)):
        def vi():
            Rl, Kl = R.clone().requires_grad_(), kern.clone().requires_grad_()
            q = pl.value_iteration(Rl, Kl, terminal, H, backup="softmax", temperature=0.1)
            return (q.detach(), *torch.autograd.grad(q, (Rl, Kl), gQ))

        (c_q, c_gR, c_gK), (t_q, t_gR, t_gK) = _both(vi, monkeypatch, spy)
        _within(c_q, t_q, H * sweep)
        _within(c_gR, t_gR, 2 * H * sweep)
        _within(c_gK, t_gK, 2 * H * sweep + 2 * k_terms)
