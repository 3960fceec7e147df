"""Value iteration and the QMDP read-out against the exact expert, soft-max → max, gradcheck,
and a greedy policy built from them reaching the goal wherever the Task A expert does."""

import numpy as np
import pytest
import torch

from dan.expert import ExpertCache, expert_trajectory, qmdp_action_values
from dan.sim import MAX_STEPS
from dan.sim.kernels import terminal_map
from dan.training.algorithms.filter import hf_step
from dan.training.algorithms.planner import (VI_MAX_SWEEPS, Sweeps, expected_next, qmdp, value_iteration,
                                             value_iteration_reference)

N = 19


def _stack(cases, include_invalid=False):
    R = torch.stack([c.R for c in cases])
    K = torch.stack([c.K for c in cases])
    term = torch.stack([torch.from_numpy(terminal_map(c.pomdp, include_invalid)) for c in cases])
    return R, K, term


def _flat(Q):
    """(A, 4, n, n) -> (S, A) as dan.expert lays it out."""
    return Q.reshape(Q.shape[0], -1).T.numpy()


def test_expected_next_of_true_kernels_reads_the_successor(cases):
    g = torch.Generator().manual_seed(0)
    V = torch.randn(len(cases), 4, N, N, generator=g, dtype=torch.float64)
    _, K, _ = _stack(cases)
    E = expected_next(V, K)
    for i, c in enumerate(cases):
        np.testing.assert_array_equal(_flat(E[i]), V[i].flatten().numpy()[c.pomdp.next_state])


def test_expected_next_hom_equals_broadcast_het_and_per_row_hom():
    g = torch.Generator().manual_seed(1)
    Kh = torch.randn(4, 4, 36, generator=g, dtype=torch.float64).softmax(-1).view(4, 4, 4, 3, 3)
    V = torch.randn(3, 4, N, N, generator=g, dtype=torch.float64)
    het = Kh[None, :, :, None, None].expand(3, 4, 4, N, N, 4, 3, 3)
    ref = expected_next(V, het)
    torch.testing.assert_close(expected_next(V, Kh), ref)
    torch.testing.assert_close(expected_next(V, Kh.expand(3, 4, 4, 4, 3, 3)), ref)


@pytest.mark.parametrize("include_invalid", [True, False])
def test_max_vi_equals_the_exact_mdp_solution(cases, include_invalid):
    R, K, term = _stack(cases, include_invalid)
    H = max(c.mdp.iterations for c in cases) + 1
    Q = value_iteration(R, K, term, H)
    for i, c in enumerate(cases):
        np.testing.assert_allclose(_flat(Q[i]), c.mdp.Q, atol=1e-4, rtol=0)
    # Too few sweeps are not enough (the test can tell): far states still have Q = R + γ·0.
    assert np.abs(_flat(value_iteration(R, K, term, 10)[0]) - cases[0].mdp.Q).max() > 1
    # H=None runs to convergence.
    Qc = value_iteration(R, K, term, None)
    np.testing.assert_allclose(_flat(Qc[0]), cases[0].mdp.Q, atol=1e-3, rtol=0)
    assert VI_MAX_SWEEPS > H


def test_softmax_vi_approaches_max_vi(cases):
    R, K, term = _stack(cases[:2])
    Qmax = value_iteration(R, K, term, 150)
    errs = [(value_iteration(R, K, term, 150, backup="softmax", temperature=t) - Qmax).abs().max().item()
            for t in (1.0, 0.3, 0.1, 0.03, 0.01, 0.003)]
    assert all(a > b for a, b in zip(errs, errs[1:])), errs
    assert errs[-1] < 1e-6 and errs[0] > 1, errs
    # Boltzmann averaging never exceeds the max.
    assert (value_iteration(R, K, term, 150, backup="softmax", temperature=0.3) <= Qmax + 1e-9).all()


def test_qmdp_equals_the_experts_read_out(cases):
    R, K, term = _stack(cases[:2], include_invalid=True)
    Q = value_iteration(R, K, term, 150)
    g = torch.Generator().manual_seed(2)
    b = torch.rand(2, 5, 4, N, N, generator=g, dtype=torch.float64) ** 4
    b = b / b.sum((2, 3, 4), keepdim=True)
    q_seg = qmdp(b, Q)
    for i, c in enumerate(cases[:2]):
        want = qmdp_action_values(c.mdp.Q, b[i].flatten(1).numpy())        # (5, A)
        np.testing.assert_allclose(q_seg[i].numpy(), want, atol=1e-4 * 5, rtol=0)
        np.testing.assert_allclose(qmdp(b[:, 3], Q)[i].numpy(), want[3], atol=1e-4 * 5, rtol=0)


def test_gradcheck_expected_next_and_softmax_vi():
    g = torch.Generator().manual_seed(3)
    B, n = 2, 4
    V = torch.randn(B, 4, n, n, generator=g, dtype=torch.float64, requires_grad=True)
    Kh = torch.rand(4, 4, 4, 3, 3, generator=g, dtype=torch.float64, requires_grad=True)
    Kt = torch.rand(B, 4, 4, n, n, 4, 3, 3, generator=g, dtype=torch.float64, requires_grad=True)
    R = torch.randn(B, 4, 4, n, n, generator=g, dtype=torch.float64, requires_grad=True)
    term = torch.zeros(B, 4, n, n, dtype=torch.bool)
    term[:, :, 1, 2] = True
    assert torch.autograd.gradcheck(expected_next, (V, Kh), fast_mode=True)
    assert torch.autograd.gradcheck(expected_next, (V, Kt), fast_mode=True)
    for K in (Kh, Kt):
        f = lambda R, K: value_iteration(R, K / K.sum((-3, -2, -1), keepdim=True), term, 6, backup="softmax",
                                         temperature=0.5)
        assert torch.autograd.gradcheck(f, (R, K), fast_mode=True)


def test_greedy_policy_from_true_q_and_filter_reaches_the_goal_wherever_the_expert_does(cases):
    """Task A: the state is observed, so the filter's belief is one-hot at it (Z = indicator of
    the observed state); acting greedily on qmdp(belief, Q) must succeed wherever the expert
    does, in as many steps. Filter + QMDP on a sample of starts; Q's greedy action at the
    state from every start."""
    R, K, term = _stack(cases)
    Q = value_iteration(R, K, term, max(c.mdp.iterations for c in cases) + 1)
    rng = np.random.default_rng(0)
    for i, c in enumerate(cases):
        p = c.pomdp
        every = np.flatnonzero(p.start_states)
        cache = ExpertCache(c.world)
        one = np.eye(p.n_states, dtype=bool)
        for starts, use_filter in ((rng.choice(every, 24, replace=False), True), (every, False)):
            expert = [expert_trajectory(c.world, "A", one[s], int(s), cache=cache)
                      for s in starts]
            done, steps = _greedy_rollout(p, c.K, Q[i], starts, use_filter)
            for j, e in enumerate(expert):
                assert bool(done[j]) == e.success
                assert int(steps[j]) == e.length == c.mdp.dist[starts[j]]
            assert np.mean([e.success for e in expert]) == 1.0


def _greedy_rollout(p, K, Q, starts, use_filter):
    M = len(starts)
    s = torch.from_numpy(starts)
    nxt, goal = torch.from_numpy(p.next_state), torch.from_numpy(p.is_goal)
    b = torch.full((M, 4, N, N), 1.0 / p.n_states, dtype=torch.float64)     # any b0 that holds the start
    steps = torch.zeros(M, dtype=torch.long)
    done = goal[s]
    a = None
    for t in range(MAX_STEPS):
        Zs = torch.nn.functional.one_hot(s, p.n_states).double().view(M, 4, N, N)
        if use_filter:
            b = hf_step(b, None if a is None else K[a], Zs)
        else:
            b = Zs
        a = torch.where(done, 3, qmdp(b, Q.expand(M, -1, -1, -1, -1)).argmax(1))
        s = torch.where(done, s, nxt[s, a])
        steps += (~done).long()
        done = done | goal[s]
        if done.all():
            break
    return done, steps


@pytest.mark.parametrize("kind", ["hom", "het"])
@pytest.mark.parametrize("backup", ["max", "softmax"])
@pytest.mark.parametrize("chunk", [None, 1, 3])
def test_fast_vi_equals_the_reference_values_and_gradients(kind, backup, chunk, monkeypatch):
    """Also with the per-sweep buffers split into chunks of 1 and of 3 sweeps (8 sweeps: a part-filled
    last chunk), as larger grids and batches split them."""
    g = torch.Generator().manual_seed(4)
    B, n, H = 3, 7, 9
    if chunk is not None:
        monkeypatch.setattr(Sweeps, "CHUNK_BYTES", chunk * B * 4 * 4 * n * n * 8)   # float64 D_h per sweep
    R = torch.randn(B, 4, 4, n, n, generator=g, dtype=torch.float64, requires_grad=True)
    shape = (4, 4, 36) if kind == "hom" else (B, 4, 4, n, n, 36)
    logits = torch.randn(shape, generator=g, dtype=torch.float64, requires_grad=True)
    term = torch.rand(B, 4, n, n, generator=g) < 0.1
    W = torch.randn(B, 4, 4, n, n, generator=g, dtype=torch.float64)
    out = []
    for f in (value_iteration, value_iteration_reference):
        K = logits.softmax(-1).view(shape[:-1] + (4, 3, 3))
        Q = f(R, K, term, H, backup=backup, temperature=0.3)
        # Through a permuted view, so the output's gradient arrives non-contiguous.
        loss = (Q.transpose(1, 2) * W).sum()
        out.append((Q, torch.autograd.grad(loss, (R, logits))))
    (Qf, gf), (Qr, gr) = out
    torch.testing.assert_close(Qf, Qr, rtol=1e-12, atol=1e-12)
    for a, b in zip(gf, gr):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def test_fast_vi_to_convergence_equals_the_reference_with_chunked_buffers(monkeypatch):
    """H=None stops at a sweep not known in advance (the last kept sweep is dropped when it
    converges): the same values and gradients as the reference, buffers in chunks of 4 sweeps."""
    g = torch.Generator().manual_seed(6)
    B, n = 2, 5
    monkeypatch.setattr(Sweeps, "CHUNK_BYTES", 4 * B * 4 * 4 * n * n * 8)
    R = torch.randn(B, 4, 4, n, n, generator=g, dtype=torch.float64, requires_grad=True)
    logits = torch.randn(4, 4, 36, generator=g, dtype=torch.float64, requires_grad=True)
    term = torch.rand(B, 4, n, n, generator=g) < 0.1
    W = torch.randn(B, 4, 4, n, n, generator=g, dtype=torch.float64)
    out = []
    for f in (value_iteration, value_iteration_reference):
        Q = f(R, logits.softmax(-1).view(4, 4, 4, 3, 3), term, None, gamma=0.7)
        out.append((Q, torch.autograd.grad((Q * W).sum(), (R, logits))))
    (Qf, gf), (Qr, gr) = out
    torch.testing.assert_close(Qf, Qr, rtol=1e-12, atol=1e-12)
    for a, b in zip(gf, gr):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def test_terminal_states_keep_v_zero_and_q_equal_r_against_a_dense_reference():
    """Random homogeneous kernels (mass moves out of terminal states too) and random R on a
    5 x 5 grid, against a dense numpy VI that applies the rule literally."""
    g = torch.Generator().manual_seed(5)
    n, H, gamma, tau = 5, 7, 0.9, 0.5
    K = torch.rand(4, 4, 36, generator=g, dtype=torch.float64).softmax(-1).view(4, 4, 4, 3, 3)
    R = torch.randn(1, 4, 4, n, n, generator=g, dtype=torch.float64)
    term = torch.rand(1, 4, n, n, generator=g) < 0.2
    S = 4 * n * n
    T = np.zeros((4, S, S))                                        # dense, mass leaving the grid dropped
    for a in range(4):
        for th in range(4):
            for y in range(n):
                for x in range(n):
                    for th2 in range(4):
                        for dy in (-1, 0, 1):
                            for dx in (-1, 0, 1):
                                if 0 <= y + dy < n and 0 <= x + dx < n:
                                    T[a, (th * n + y) * n + x, (th2 * n + y + dy) * n + x + dx] += \
                                        K[a, th, th2, dy + 1, dx + 1].item()
    r = R[0].reshape(4, S).T.numpy()
    live = ~term[0].flatten().numpy()
    for backup in ("max", "softmax"):
        Q = r.copy()
        for _ in range(H - 1):
            if backup == "max":
                V = Q.max(1)
            else:
                p = np.exp((Q - Q.max(1, keepdims=True)) / tau)
                V = (p / p.sum(1, keepdims=True) * Q).sum(1)
            V = np.where(live, V, 0.0)
            Q = r + gamma * np.where(live[:, None], np.einsum("ast,t->sa", T, V), 0.0)
        got = value_iteration(R, K, term, H, gamma, backup=backup, temperature=tau)[0].reshape(4, S).T.numpy()
        np.testing.assert_allclose(got, Q, atol=1e-12)
        np.testing.assert_array_equal(got[~live], r[~live])
