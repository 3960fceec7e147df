"""The learned models: shapes, normalisation, the egocentric rotation against the true kernels,
locality of the map networks, the observation model's bit semantics, vision heads, controllers."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dan.sim import FORWARD, LEFT, RIGHT, STAY, NavPOMDP, pack_bits
from dan.sim.kernels import true_kernels
from dan.training.models import (HeterogeneousTransition, HomogeneousTransition, LSTMController, ObservationModel,
                                 RewardModel, UnstructuredNet, VisionCNN, bits_distribution)
from dan.worldgen import world_for


@pytest.fixture(scope="module")
def pomdp() -> NavPOMDP:
    return NavPOMDP.from_world(world_for("train", 0))


def _maps(k=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    m = torch.rand(k, 19, 19, generator=g) < 0.3
    m[:, 0] = m[:, -1] = m[:, :, 0] = m[:, :, -1] = True
    return m


def test_homogeneous_kernels_rotate_the_egocentric_moves_into_the_true_ones(pomdp):
    T = HomogeneousTransition()
    K = T.kernels()
    assert K.shape == (4, 4, 4, 3, 3)
    assert torch.allclose(K.sum((-3, -2, -1)), torch.ones(4, 4))
    # Egocentric truth (robot heading east): forward = one cell ahead, left/right = heading ±1, stay.
    ego = torch.full((4, 4, 3, 3), -50.0)
    ego[FORWARD, 0, 1, 2] = ego[LEFT, 1, 1, 1] = ego[RIGHT, 3, 1, 1] = ego[STAY, 0, 1, 1] = 50.0
    with torch.no_grad():
        T.logits.copy_(ego)
    K = T.kernels().double()
    true = torch.from_numpy(true_kernels(pomdp))                          # (A, 4, n, n, 4, 3, 3)
    # Every state whose front cell is free moves as the homogeneous kernel says, for all 4 headings.
    free = ~pomdp.occ_all
    checked = 0
    for t in range(4):
        dx, dy = [(1, 0), (0, 1), (-1, 0), (0, -1)][t]
        for y in range(1, 18):
            for x in range(1, 18):
                if free[y, x] and free[y + dy, x + dx] and (x, y) != pomdp.goal and (x + dx, y + dy) != pomdp.goal:
                    assert torch.allclose(K[:, t], true[:, t, y, x], atol=1e-12), (t, x, y)
                    checked += 1
    assert checked > 100


def test_homogeneous_rotation_is_a_permutation_per_heading():
    T = HomogeneousTransition(init_scale=1.0)
    p = T.egocentric().flatten(1)
    K = T.kernels().flatten(2)
    for t in range(4):
        assert torch.allclose(K[:, t].sort(-1).values, p.sort(-1).values)


def test_heterogeneous_kernels_are_normalised_and_local():
    T = HeterogeneousTransition()
    m = _maps()
    K = T(m)
    assert K.shape == (3, 4, 4, 19, 19, 4, 3, 3)
    assert torch.allclose(K.sum((-3, -2, -1)), torch.ones(3, 4, 4, 19, 19), atol=1e-5)
    m2 = m.clone()
    m2[:, 9, 9] = ~m2[:, 9, 9]                      # one cell flipped: only its 3x3 neighbourhood changes
    diff = (T(m2) - K).abs().amax((1, 2, 5, 6, 7))  # (B, n, n)
    changed = diff > 1e-7
    assert changed[:, 8:11, 8:11].any()
    changed[:, 8:11, 8:11] = False
    assert not changed.any()


def test_reward_model_reads_the_goal_channel_locally():
    R = RewardModel()
    m = _maps(2)
    g = torch.tensor([[5, 5], [12, 7]])
    out = R(m, g)
    assert out.shape == (2, 4, 4, 19, 19)
    g2 = g.clone()
    g2[:, 0] += 2
    d = (R(m, g2) - out).abs().amax((1, 2)) > 0      # (B, n, n)
    for b in range(2):
        ys, xs = torch.nonzero(d[b], as_tuple=True)
        x0, y0 = int(g[b, 0]), int(g[b, 1])
        assert len(ys) and all(abs(int(y) - y0) <= 1 and (x0 - 1 <= int(x) <= x0 + 3) for y, x in zip(ys, xs))


def test_bits_distribution_packs_like_the_simulator():
    bits = torch.tensor([[1.0, 0.0, 1.0], [0.0, 1.0, 1.0]])
    q = bits_distribution(bits)
    assert torch.equal(q.argmax(-1), torch.from_numpy(pack_bits(bits.numpy().astype(int))))
    assert torch.allclose(q.sum(-1), torch.ones(2)) and torch.allclose(q.max(-1).values, torch.ones(2))
    soft = bits_distribution(torch.tensor([[0.5, 0.5, 0.5]]))
    assert torch.allclose(soft, torch.full((1, 8), 1 / 8))


def test_observation_model_bits_is_a_categorical_and_hard_bits_pick_it():
    Zm = ObservationModel("bits")
    m = _maps(2)
    M = Zm.map_features(m)
    assert M.shape == (2, 4, 19, 19, 8)
    assert torch.allclose(M.exp().sum(-1), torch.ones(2, 4, 19, 19), atol=1e-5)
    bits = torch.tensor([[1.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    o = pack_bits(bits.numpy().astype(int))
    Z = Zm.likelihood(M, bits)
    assert Z.shape == (2, 4, 19, 19) and (Z > 0).all()
    for b in range(2):
        assert torch.allclose(Z[b], M[b, ..., int(o[b])].exp(), atol=2e-6)
    # A segment at once equals step by step; log_prob reads the same table.
    seq = torch.stack([bits, bits.flip(0)], 1)
    Zs = Zm.likelihood(M, seq)
    assert torch.allclose(Zs[:, 0], Z) and torch.allclose(Zs[:, 1], Zm.likelihood(M, bits.flip(0)))
    s = torch.tensor([100, 999])
    assert torch.allclose(Zm.log_prob(M, s, torch.from_numpy(o)), M.flatten(1, 3)[torch.arange(2), s, torch.from_numpy(o)])
    # Differentiable in soft bits (e2e vision).
    p = torch.full((2, 3), 0.3, requires_grad=True)
    Zm.likelihood(M.detach(), p).sum().backward()
    assert p.grad.abs().sum() > 0


@pytest.mark.parametrize("soft,kept", [(False, False), (False, True), (True, False), (True, True)])
def test_likelihood_of_rows_from_per_map_features_equals_the_gathered_contraction(soft, kept):
    """Rows point at distinct maps; hard bits take the gather (exact values), soft bits the
    contraction: both equal likelihood(M[rows], obs) with the same gradient into the map net.
    ``kept``: the table of P(o | s) computed once by the caller (as a DAN does per batch) and
    passed in."""
    torch.manual_seed(3)
    Zm = ObservationModel("bits")
    with torch.no_grad():
        for p in Zm.parameters():
            p.add_(0.5 * torch.randn_like(p))
    m = _maps(3)
    rows = torch.tensor([2, 0, 0, 1, 2, 2])
    obs = torch.randint(0, 2, (6, 5, 3)).float()
    if soft:
        obs = obs.clamp(0.1, 0.8)
    W = torch.randn(6, 5, 4, 19, 19)
    out = []
    for fast in (True, False):
        Zm.zero_grad()
        M = Zm.map_features(m)
        table = Zm.table(M) if kept else None
        Z = Zm.likelihood_rows(M, rows, obs, table) if fast else Zm.likelihood(M[rows], obs)
        (Z * W).sum().backward()
        out.append((Z.detach(), [p.grad.clone() for p in Zm.parameters()]))
        if fast:
            torch.testing.assert_close(Zm.likelihood_rows(M.detach(), rows, obs[:, 0]), Z.detach()[:, 0])  # one step
    (Zf, gf), (Zr, gr) = out
    if soft:
        torch.testing.assert_close(Zf, Zr)
    else:
        assert torch.equal(Zf, Zr)               # one-hot q: Σ_o P(o|s) q(o) is P(o*|s) exactly
    for a, b in zip(gf, gr):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6 * float(b.abs().max()))


def test_observation_model_features_gives_positive_scores():
    Zf = ObservationModel("features", feature_dim=16)
    M = Zf.map_features(_maps(2))
    assert M.shape == (2, 4, 19, 19, 16)
    Z = Zf.likelihood(M, torch.randn(2, 5, 16) * 10)
    assert Z.shape == (2, 5, 4, 19, 19) and (Z > 0).all() and torch.isfinite(Z).all()


def test_vision_heads_share_all_but_the_last_layer():
    v = VisionCNN(("walls", "all"))
    img = torch.randint(0, 256, (3, 2, 40, 80, 3), dtype=torch.uint8)
    out = v(img)
    assert out.shape == (3, 2, 2, 3) and v.flat == 200
    p = v.bits(img[:, 0])
    assert p.shape == (3, 2, 3) and ((p > 0) & (p < 1)).all()
    assert torch.allclose(out[:, 0], v(img[:, 0]), atol=1e-6)
    names = {n for n, _ in v.named_parameters()}
    assert {n for n in names if n.startswith("fc.")} == {"fc.walls.weight", "fc.walls.bias", "fc.all.weight", "fc.all.bias"}
    assert len(v.conv_parameters()) == 6
    f = v.with_new_heads(16, torch.Generator().manual_seed(1))
    assert f(img[:, 0]).shape == (3, 2, 16)
    assert all(torch.equal(a, b) for a, b in zip(f.conv.parameters(), v.conv.parameters()))
    assert f.conv[0].weight.data_ptr() != v.conv[0].weight.data_ptr()          # a copy, not shared
    with pytest.raises(ValueError):
        VisionCNN(("front",))


def test_lstm_controller_starts_as_identity_and_rolls_out_like_steps():
    c = LSTMController(3)
    B, L = 2, 5
    obs, q = torch.rand(B, L, 3), torch.randn(B, L, 4)
    last = torch.tensor([[-1, 0, 1, 2, 3], [-1, 3, 3, 0, 0]])
    out, _ = c.rollout(obs, q, last, c.initial_state(B))
    assert torch.equal(out, q)                        # zero-initialised output layer
    torch.nn.init.normal_(c.out.weight)
    out, hc_seq = c.rollout(obs, q, last, c.initial_state(B))
    hc, steps = c.initial_state(B), []
    for t in range(L):
        o, hc = c(obs[:, t], q[:, t], last[:, t], hc)
        steps.append(o)
    assert torch.allclose(torch.stack(steps, 1), out, atol=1e-6)
    assert torch.allclose(hc[0], hc_seq[0], atol=1e-6)
    assert not torch.allclose(out, q)


@pytest.mark.parametrize("kind,obs_dim", [("state", 3), ("bits", 3), ("features", 32)])
def test_unstructured_net_shapes(kind, obs_dim):
    net = UnstructuredNet(kind, obs_dim, n_conv=3, lstm=32, hidden=64, channels=16)
    B, L = 2, 3
    m, g = _maps(B), torch.tensor([[3, 3], [5, 9]])
    b0 = torch.full((B, 4, 19, 19), 1 / 1444)
    state = torch.tensor([40, 800]) if kind == "state" else None
    feat = net.encode_map(m, g, b0, state)
    assert feat.shape == (B, 8 * 361)
    obs = None if kind == "state" else torch.rand(B, L, obs_dim)
    logits, (h, c) = net.rollout(feat.unsqueeze(1).expand(-1, L, -1), obs, torch.tensor([[-1, 0, 1]] * B),
                                 net.initial_state(B))
    assert logits.shape == (B, L, 4) and h.shape == (B, 32)
    if kind == "state":
        with pytest.raises(ValueError):
            net.encode_map(m, g, b0)


def test_models_are_deterministic_under_a_seed():
    torch.manual_seed(3)
    a = HeterogeneousTransition().state_dict()
    torch.manual_seed(3)
    b = HeterogeneousTransition().state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert np.isclose(float(HomogeneousTransition().kernels().detach().sum()), 16.0)


def test_the_likelihood_floor_keeps_a_surprised_filter_finite_in_float32():
    """A learned Z that calls the observation all but impossible everywhere (P = e^-87, just above
    float32's smallest normal) would make the filter divide by ~1e-38 and its backward overflow;
    with the floor the gradients stay finite (the B4 full-scale skips)."""
    from dan.training.algorithms.filter import hf_rollout
    from dan.training.models.observation import LIKELIHOOD_FLOOR
    Zm = ObservationModel("bits")
    M = torch.full((1, 4, 19, 19, 8), -87.0)
    M[..., 0] = 0.0
    M.requires_grad_()
    Z = Zm.likelihood(M, torch.ones(1, 3, 3))                    # bits (1, 1, 1): o = 7 at 3 steps
    assert Z.shape == (1, 3, 4, 19, 19) and bool((Z >= LIKELIHOOD_FLOOR).all())
    b0 = torch.zeros(1, 4, 19, 19)
    b0[0, 0, 9, 9] = 1.0
    K = torch.zeros(4, 4, 4, 3, 3)
    K[:, range(4), range(4), 1, 1] = 0.5                          # stay with mass 1/2 ...
    K[:, range(4), range(4), 1, 2] = 0.5                          # ... or one cell east
    out = hf_rollout(b0, K, Z, torch.zeros(1, 3, dtype=torch.long), first=True)
    W = torch.randn(out.shape, generator=torch.Generator().manual_seed(0)) * 1e3
    (g,) = torch.autograd.grad((out * W).sum(), M)
    assert bool(torch.isfinite(g).all()) and g.abs().sum() > 0


def _unblocked_moves(p) -> list[tuple[int, int, int, int]]:
    """(a, θ, y, x) of every action from every free, non-goal state where no move is blocked."""
    import numpy as np

    out = []
    for s in np.flatnonzero(p.valid & ~p.is_goal):
        if not p.collision[s].any():
            t, y, x = np.unravel_index(s, (4, p.n, p.n))
            out += [(a, t, y, x) for a in range(4)]
    return out


def test_the_motion_start_of_a_homogeneous_T_is_the_simulators_free_space_motion():
    """T(init="motion") puts 0.9 on the successor the simulator's move reaches wherever nothing
    blocks it (every heading and action, rotated into the world frame), the rest spread evenly."""
    import numpy as np

    from dan.sim import NavPOMDP, episode
    from dan.sim.kernels import true_kernels
    from dan.training.models.transition import HomogeneousTransition

    K = HomogeneousTransition(init="motion").kernels().detach().numpy()      # (A, 4, 4, 3, 3)
    p = NavPOMDP.from_world(episode("test500", 0, 0).world)
    true = true_kernels(p)                                                   # (A, 4, n, n, 4, 3, 3)
    moves = _unblocked_moves(p)
    for a, t, y, x in moves:
        want = true[a, t, y, x].reshape(-1)
        got = K[a, t].reshape(-1)
        assert got.argmax() == want.argmax() and got.max() == pytest.approx(0.9, abs=1e-6)
        assert np.allclose(np.delete(got, got.argmax()), 0.1 / 35, atol=1e-7)
    assert len(moves) > 400
    assert HomogeneousTransition().kernels().detach().numpy() == pytest.approx(1 / 36)   # the uniform start


def test_the_motion_start_of_a_heterogeneous_T_is_the_free_space_motion_in_every_cell():
    """HeterogeneousTransition(init="motion") puts ~0.9 on the simulator's successor of every
    unblocked move, in every cell of a real map (the kernel net's output bias; its weights still
    add small map-dependent noise)."""
    import numpy as np

    from dan.sim import NavPOMDP, episode
    from dan.sim.kernels import true_kernels
    from dan.training.models.transition import HeterogeneousTransition

    p = NavPOMDP.from_world(episode("test500", 0, 0).world)
    torch.manual_seed(0)
    K = HeterogeneousTransition(init="motion")(torch.as_tensor(p.occ_all, dtype=torch.float32)[None])
    K = K[0].detach().numpy()                                                # (A, 4, n, n, 4, 3, 3)
    true = true_kernels(p)
    moves = _unblocked_moves(p)
    for a, t, y, x in moves:
        got, want = K[a, t, y, x].reshape(-1), true[a, t, y, x].reshape(-1)
        assert got.argmax() == want.argmax() and got.max() == pytest.approx(0.9, abs=0.06)
    assert len(moves) > 400
    uniform = HeterogeneousTransition()(torch.as_tensor(p.occ_all, dtype=torch.float32)[None])
    assert float(uniform.max()) < 0.1                                        # the default start
