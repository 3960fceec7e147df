"""The fused whole-trajectory filter + QMDP read-out (``dan.training.algorithms.fused``) against
its segment-by-segment reference: the same values and gradients, rows ending at different
steps, the belief's gradient cut at every segment start, vanished beliefs."""

from __future__ import annotations

import pytest
import torch

from dan.training.algorithms import fused, native

needs_native = pytest.mark.skipif(native.library() is None, reason=f"native kernels unavailable: {native.reason()}")


def _case(n: int, T: int, seed: int, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    B, A, U, M = 6, 4, 3, 9
    K = torch.randn(16, 36, generator=g, dtype=dtype).mul(2).softmax(-1).view(A, 4, 4, 3, 3)
    P = torch.rand(M, 4, n, n, generator=g, dtype=dtype) + 1e-3
    P[4] = 0.0                                               # an observation impossible everywhere
    Q = torch.randn(U, A, 4, n, n, generator=g, dtype=dtype)
    b0 = torch.rand(B, 4, n, n, generator=g, dtype=dtype)
    b0[0] = 0
    b0[0, 2, n // 2, 1] = 1.0                                # a certain start next to the border
    b0 = b0 / b0.sum((1, 2, 3), keepdim=True)
    z_index = torch.randint(0, M, (B, T), generator=g)
    z_index[z_index == 4] = 3
    z_index[1, 3] = 4                                        # row 1's belief vanishes at step 3
    q_index = torch.tensor([0, 2, 2, 1, 0, 2])[:B]           # rows share Q, one Q unused by some
    prev = torch.randint(0, A, (B, T), generator=g)
    prev[:, 0] = -1
    lengths = torch.tensor([T, T - 1, 5, 1, T - 3, 4])[:B].clamp(1, T)
    gv = torch.randn(B, T, A, generator=g, dtype=dtype)
    return b0, K, P, z_index, Q, q_index, prev, lengths, gv


def _run(fn, case, cut, need=(True, True, True)):
    b0, K, P, z_index, Q, q_index, prev, lengths, gv = case
    leaves = [x.clone().requires_grad_(r) for x, r in zip((K, P, Q), need)]
    v = fn(b0, leaves[0], leaves[1], z_index, leaves[2], q_index, prev, lengths, cut)
    want = [x for x in leaves if x.requires_grad]
    return v.detach(), torch.autograd.grad((v * gv).sum(), want)


def _close(got, want, rtol=2e-5):
    torch.testing.assert_close(got, want, rtol=rtol, atol=rtol * float(want.abs().max()) + 1e-30)


@needs_native
@pytest.mark.parametrize("n,T,cut", [(7, 13, 4), (7, 9, 1), (19, 12, 4), (7, 10, 20)])
def test_fused_trajectories_equal_the_segment_by_segment_reference(n, T, cut, monkeypatch):
    case = _case(n, T, seed=n + T + cut)
    calls = []
    real = native.hfq_forward
    monkeypatch.setattr(native, "hfq_forward", lambda *a, **k: calls.append(1) or real(*a, **k))
    v, grads = _run(fused.hf_qmdp_trajectories, case, cut)
    assert calls == [1], "the fused kernel did not run (once)"
    ref_v, ref_grads = _run(lambda b0, K, P, zi, Q, qi, prev, L, c: fused.reference(b0, K, P, zi, Q, qi,
                                                                                   prev.clamp_min(0), L, c),
                            case, cut)
    _close(v, ref_v)
    lengths = case[7]
    for b, L in enumerate(lengths.tolist()):
        assert float(v[b, L:].abs().sum()) == 0.0                 # nothing at or past a row's length
    assert float(v[1, 3:].abs().max()) == 0.0                     # vanished: zero values from then on
    for got, want in zip(grads, ref_grads, strict=True):
        assert torch.isfinite(got).all()
        _close(got, want, rtol=1e-4)


@needs_native
def test_the_belief_gradient_is_cut_at_each_segment_start():
    """A loss on the last step only: with cut = T every step's kernel use gets gradient; with
    cut = 2 only the last segment's, so the gradients differ, and P planes seen only before the
    last segment get none."""
    n, T = 7, 8
    b0, K, P, z_index, Q, q_index, prev, lengths, _ = _case(n, T, seed=3)
    lengths = torch.full_like(lengths, T)
    z_index[:, :6] = 0
    z_index[:, 6:] = 1
    gv = torch.zeros(len(lengths), T, 4)
    gv[:, -1] = 1.0
    case = (b0, K, P, z_index, Q, q_index, prev, lengths, gv)
    _, (gK_all, gP_all, _) = _run(fused.hf_qmdp_trajectories, case, T)
    _, (gK_cut, gP_cut, _) = _run(fused.hf_qmdp_trajectories, case, 2)
    assert float(gP_all[0].abs().max()) > 0 and float(gP_cut[0].abs().max()) == 0.0
    assert float(gP_cut[1].abs().max()) > 0
    assert not torch.allclose(gK_all, gK_cut)


@needs_native
def test_without_gradients_the_fused_forward_keeps_nothing_and_gives_the_same_values():
    case = _case(19, 11, seed=1)
    b0, K, P, z_index, Q, q_index, prev, lengths, _ = case
    with torch.no_grad():
        v = fused.hf_qmdp_trajectories(b0, K, P, z_index, Q, q_index, prev, lengths, 4)
    ref, _ = _run(fused.hf_qmdp_trajectories, case, 4)
    assert torch.equal(v, ref)
    # Only some inputs need gradients: the others' are not computed, the rest unchanged.
    _, (gQ,) = _run(fused.hf_qmdp_trajectories, case, 4, need=(False, False, True))
    _, (_, _, gQ_all) = _run(fused.hf_qmdp_trajectories, case, 4)
    torch.testing.assert_close(gQ, gQ_all)


def test_float64_takes_the_reference_and_b0_must_be_data():
    case = _case(7, 6, seed=2, dtype=torch.float64)
    b0, K, P, z_index, Q, q_index, prev, lengths, _ = case
    assert not fused.available(b0, K, P, Q)
    P = P.clone()
    P[4] = 0.5                      # no vanishing belief here: a vanished one is a kink (gradient 0)
    Kp, Pp, Qp = (x.clone().requires_grad_() for x in (K, P, Q))
    # One segment (cut = T): truncated BPTT's gradient is the true one only without a cut.
    assert torch.autograd.gradcheck(lambda K_, P_, Q_: fused.hf_qmdp_trajectories(
        b0, K_, P_, z_index, Q_, q_index, prev, lengths, 6), (Kp, Pp, Qp), eps=1e-6, atol=1e-5)
    with pytest.raises(ValueError, match="b0 is data"):
        fused.hf_qmdp_trajectories(b0.clone().requires_grad_(), K, P, z_index, Q, q_index, prev, lengths, 3)
    with pytest.raises(ValueError, match="cut must be >= 1"):
        fused.hf_qmdp_trajectories(b0, K, P, z_index, Q, q_index, prev, lengths, 0)
