"""The histogram filter: exact with the true models, the fast rollout equals the step loop,
gradients by float64 gradcheck, read-outs."""

import numpy as np
import pytest
import torch

from dan.expert import SetModel, belief_update
from dan.rng import make_rng
from dan.sim import sample_initial_belief
from dan.training.algorithms.filter import correct, hf_rollout, hf_step, predict, readout_bel, readout_ml

from .conftest import random_walk

N = 19


def _episodes(cases, per_world: int, L: int, seed: int = 0):
    """Per row: case, initial set mask (S,), states (L+1,), actions (L,)."""
    rng = make_rng([seed, 10])
    out = []
    for c in cases:
        for _ in range(per_world):
            mask, start = sample_initial_belief(rng, c.pomdp)
            states, actions = random_walk(c.pomdp, start, L, rng)
            out.append((c, mask, states, actions))
    return out


def _tensors(eps):
    """b0 (B,4,n,n), Z_seq (B,L+1,4,n,n), prev_actions (B,L+1) (-1 first), het kernels (B,A,4,n,n,4,3,3)."""
    b0 = torch.stack([torch.from_numpy(m / m.sum()).view(4, N, N) for _, m, _, _ in eps])
    obs = [c.pomdp.obs("all")[s] for c, _, s, _ in eps]
    Z = torch.stack([c.Z[torch.from_numpy(o)] for (c, _, _, _), o in zip(eps, obs)])
    prev = torch.stack([torch.from_numpy(np.concatenate(([-1], a))) for _, _, _, a in eps])
    K = torch.stack([c.K for c, _, _, _ in eps])
    return b0, Z, prev, K, obs


def test_filter_equals_exact_bayes_and_the_experts_set_belief(cases):
    eps = _episodes(cases, per_world=2, L=24)
    b0, Z, prev, K, obs = _tensors(eps)
    B, L1 = prev.shape
    rows = torch.arange(B)
    dense = {id(c): (c.pomdp.transition_dense(np.float64), c.pomdp.observation_dense("all", np.float64)) for c in cases}
    exact = [None] * B
    models = {id(c): SetModel.build(c.pomdp, "all", c.mdp) for c in cases}
    b, compared_sets = b0, 0
    for t in range(L1):
        b = hf_step(b, None if t == 0 else K[rows, prev[:, t]], Z[:, t])
        for i, (c, mask, states, actions) in enumerate(eps):
            # Exact Bayes filter of dan.expert on the dense tables.
            T, Zd = dense[id(c)]
            if t == 0:
                exact[i] = mask * Zd[:, obs[i][0]] / (mask * Zd[:, obs[i][0]]).sum()
            else:
                exact[i] = belief_update(T, Zd, exact[i], int(actions[t - 1]), int(obs[i][t]))
            np.testing.assert_allclose(b[i].flatten().numpy(), exact[i], atol=1e-12)
            # The expert's own set-belief (a multiset: members can merge), while the episode runs.
            if not c.pomdp.is_goal[states[t]]:
                m = models[id(c)]
                members = m.observe_first(np.flatnonzero(mask), int(obs[i][0]))
                for a, o in zip(actions[:t], obs[i][1:t + 1]):
                    members = m.update(members, int(a), int(o))
                counts = np.bincount(members, minlength=c.pomdp.n_states).astype(float)
                live = b[i].flatten().numpy() * ~c.pomdp.is_goal       # the episode has not ended
                np.testing.assert_allclose(live / live.sum(), counts / counts.sum(), atol=1e-12)
                compared_sets += 1
    assert compared_sets > B * L1 // 2
    # The same through the fast rollout with heterogeneous kernels.
    fast = hf_rollout(b0, K, Z, prev, first=True)
    torch.testing.assert_close(fast[:, -1], b, rtol=0, atol=1e-12)


def test_predict_known_answers_and_hom_equals_broadcast_het():
    # A delta belief at (θ=E, x=5, y=7) moved by a forward kernel lands at x=6; one rotated by N at y=8.
    b = torch.zeros(2, 4, N, N, dtype=torch.float64)
    b[0, 0, 7, 5] = 1
    b[1, 1, 7, 5] = 1
    K = torch.zeros(2, 4, 4, 3, 3, dtype=torch.float64)
    for th, (dx, dy) in enumerate([(1, 0), (0, 1), (-1, 0), (0, -1)]):
        K[:, th, th, dy + 1, dx + 1] = 1
    out = predict(b, K)
    assert out[0, 0, 7, 6] == 1 and out[1, 1, 8, 5] == 1 and out.sum() == 2
    g = torch.Generator().manual_seed(0)
    Kr = torch.rand(3, 4, 36, generator=g, dtype=torch.float64).softmax(-1).view(3, 4, 4, 3, 3)
    br = torch.rand(3, 4, N, N, generator=g, dtype=torch.float64)
    het = Kr[:, :, None, None].expand(3, 4, N, N, 4, 3, 3)
    torch.testing.assert_close(predict(br, Kr), predict(br, het))


def test_correct_normalises_and_keeps_an_impossible_observation_finite():
    b = torch.rand(2, 4, N, N, dtype=torch.float64)
    z = torch.rand(2, 4, N, N, dtype=torch.float64)
    z[1] = 0
    out = correct(b, z)
    torch.testing.assert_close(out[0].sum(), torch.tensor(1.0, dtype=torch.float64))
    assert torch.all(out[1] == 0)


def _rand(shape, g, dtype=torch.float64):
    return torch.rand(shape, generator=g, dtype=dtype)


@pytest.mark.parametrize("kind", ["hom", "het", "callable"])
@pytest.mark.parametrize("first", [True, False, "rows"])
def test_rollout_equals_step_loop_values_and_gradients(kind, first):
    g = torch.Generator().manual_seed(1)
    B, L, A, n = 3, 5, 4, 6
    b0 = _rand((B, 4, n, n), g)
    b0 = (b0 / b0.sum((1, 2, 3), keepdim=True)).requires_grad_()
    Z = _rand((B, L, 4, n, n), g).requires_grad_()
    prev = torch.randint(0, A, (B, L), generator=g)
    first_arg = torch.tensor([True, False, True]) if first == "rows" else first
    if first_arg is True:
        prev[:, 0] = -1
    logits = torch.randn(A, 4, 36, generator=g, dtype=torch.float64, requires_grad=True)
    het_logits = torch.randn(B, A, 4, n, n, 36, generator=g, dtype=torch.float64, requires_grad=True)
    W = torch.randn(B, L, 4, n, n, generator=g, dtype=torch.float64)
    params = (b0, Z, logits if kind == "hom" else het_logits)

    def kernels():
        if kind == "hom":
            return logits.softmax(-1).view(A, 4, 4, 3, 3)
        return het_logits.softmax(-1).view(B, A, 4, n, n, 4, 3, 3)

    def loop():
        K = kernels()
        rows = torch.arange(B)
        b, out = b0, []
        for t in range(L):
            a = prev[:, t].clamp_min(0)
            Ka = None if (t == 0 and first_arg is True) else K[a] if kind == "hom" else K[rows, a]
            nb = hf_step(b, Ka, Z[:, t])
            if t == 0 and torch.is_tensor(first_arg):
                nb = torch.where(first_arg.view(B, 1, 1, 1), hf_step(b, None, Z[:, 0]), nb)
            b = nb
            out.append(b)
        return torch.stack(out, 1)

    def fast():
        K = kernels()
        if kind == "callable":
            rows = torch.arange(B)
            return hf_rollout(b0, lambda a: K[rows, a], Z, prev, first_arg)
        return hf_rollout(b0, K, Z, prev, first_arg)

    ref, got = loop(), fast()
    torch.testing.assert_close(got, ref, rtol=1e-12, atol=1e-14)
    g_ref = torch.autograd.grad((ref * W).sum(), params)
    g_got = torch.autograd.grad((got * W).sum(), params)
    for a, b in zip(g_got, g_ref):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def test_gradcheck_predict_correct():
    g = torch.Generator().manual_seed(2)
    B, n = 2, 4
    b = _rand((B, 4, n, n), g).requires_grad_()
    Kh = _rand((B, 4, 4, 3, 3), g).requires_grad_()
    Kt = _rand((B, 4, n, n, 4, 3, 3), g).requires_grad_()
    z = (_rand((B, 4, n, n), g) + 0.1).requires_grad_()
    assert torch.autograd.gradcheck(predict, (b, Kh), fast_mode=True)
    assert torch.autograd.gradcheck(predict, (b, Kt), fast_mode=True)
    assert torch.autograd.gradcheck(correct, (b, z), fast_mode=True)


def test_readouts():
    b = torch.zeros(2, 4, N, N)
    b[0, 2, 3, 4] = 0.6
    b[0, 1, 1, 1] = 0.4
    b[1, 3, 0, 0] = b[1, 0, 5, 5] = 0.5          # a tie: the lower state index wins
    ml = readout_ml(b)
    assert ml.sum() == 2 and ml[0, 2, 3, 4] == 1 and ml[1, 0, 5, 5] == 1
    assert readout_bel(b) is b


def test_gradcheck_fast_rollout():
    g = torch.Generator().manual_seed(3)
    B, L, n = 2, 3, 4
    b0 = _rand((B, 4, n, n), g).requires_grad_()
    K = _rand((4, 4, 4, 3, 3), g).requires_grad_()
    Z = (_rand((B, L, 4, n, n), g) + 0.1).requires_grad_()
    prev = torch.tensor([[-1, 2, 0], [1, 0, 3]])
    first = torch.tensor([True, False])
    assert torch.autograd.gradcheck(lambda b0, K, Z: hf_rollout(b0, K, Z, prev, first), (b0, K, Z), fast_mode=True)


@pytest.mark.parametrize("path", ["c", "torch"])       # the suite prefers C: the torch backward too
@pytest.mark.parametrize("kind", ["hom", "het"])
def test_a_vanished_belief_is_zero_and_passes_no_gradient_on_both_paths(kind, path):
    """Row 1's observation is impossible everywhere (Z = 0): its belief becomes zero from that step
    on, its gradients are zero, not inf/NaN (float32, as training runs), and row 0 is untouched:
    the fast homogeneous rollout and the step loop agree."""
    g = torch.Generator().manual_seed(3)
    B, L, A, n = 2, 4, 4, 6
    b0 = torch.rand((B, 4, n, n), generator=g)
    b0 = (b0 / b0.sum((1, 2, 3), keepdim=True)).requires_grad_()
    Z = torch.rand((B, L, 4, n, n), generator=g)
    Z[1, 2] = 0.0
    Z.requires_grad_()
    prev = torch.randint(0, A, (B, L), generator=g)
    logits = torch.randn((A, 4, 36) if kind == "hom" else (B, A, 4, n, n, 36), generator=g, requires_grad=True)
    K = logits.softmax(-1).view(*logits.shape[:-1], 4, 3, 3)
    from dan.training.algorithms import choice
    with choice.forced(path):
        out = hf_rollout(b0, K, Z, prev, False)
    rows = torch.arange(B)
    b, ref = b0, []
    for t in range(L):
        a = prev[:, t]
        b = hf_step(b, K[a] if kind == "hom" else K[rows, a], Z[:, t])
        ref.append(b)
    ref = torch.stack(ref, 1)
    assert torch.all(out[1, 2:] == 0) and torch.all(ref[1, 2:] == 0)
    torch.testing.assert_close(out[0].sum((1, 2, 3)), torch.ones(L))
    W = torch.randn(out.shape, generator=g)
    with choice.forced(path):
        g_fast = torch.autograd.grad((out * W).sum(), (b0, Z, logits), retain_graph=True)
    g_loop = torch.autograd.grad((ref * W).sum(), (b0, Z, logits))
    assert all(bool(torch.isfinite(x).all()) for x in g_fast + g_loop)
    assert torch.all(g_fast[1][1, 2:] == 0)  # nothing flows through row 1's zero belief
    for a, c in zip(g_fast, g_loop):
        torch.testing.assert_close(a, c, rtol=1e-4, atol=1e-6)
