"""Dense value iteration, filter and QMDP: known answers, float64 gradcheck, and agreement with
the grid planner on the same model (once dan.training.algorithms.planner is present)."""

import pytest
import torch

from dan.training.algorithms import tabular

from dan.training.algorithms.tabular import (backup_tabular, expected_next_tabular, filter_step_tabular,
                                             predict_tabular, qmdp_tabular, readout_ml_tabular,
                                             value_iteration_tabular)

D = torch.float64


def corridor(S=4):
    """States 0..S-1 in a row, actions 0 right / 1 left (the ends block), S-1 the terminal goal,
    R = -1 per step."""
    T = torch.zeros(2, S, S, dtype=D)
    for s in range(S):
        T[0, s, min(s + 1, S - 1)] = 1
        T[1, s, max(s - 1, 0)] = 1
    R = torch.full((S, 2), -1.0, dtype=D)
    R[S - 1] = 0
    term = torch.zeros(S, dtype=torch.bool)
    term[S - 1] = True
    return T, R, term


def random_model(g, S=5, A=3, batch=()):
    T = torch.randn(*batch, A, S, S, generator=g, dtype=D).softmax(-1)
    R = torch.randn(*batch, S, A, generator=g, dtype=D)
    return T, R


def test_corridor_known_values():
    T, R, term = corridor()
    g = 0.9
    V = value_iteration_tabular(R, T, term, None, g).max(-1).values
    assert torch.allclose(V, torch.tensor([-(1 + g + g * g), -(1 + g), -1.0, 0.0], dtype=D))
    Q = value_iteration_tabular(R, T, term, None, g)
    assert Q[0].argmax() == 0 and torch.allclose(Q[0, 1], torch.tensor(-1 + g * V[0]))
    # H sweeps see H steps ahead: Q_1 = R, Q_2(0, right) = -1 + γ·(-1).
    assert torch.equal(value_iteration_tabular(R, T, term, 1, g), R)
    assert torch.allclose(value_iteration_tabular(R, T, term, 2, g)[0, 0], torch.tensor(-1 - g, dtype=D))
    # Terminal: Q = R there, whatever T says.
    assert torch.equal(value_iteration_tabular(R, T, term, 5, g)[3], R[3])


def test_softmax_backup_is_boltzmann_average_and_tends_to_max():
    g = torch.Generator().manual_seed(0)
    Q = torch.randn(7, 4, generator=g, dtype=D)
    p = torch.softmax(Q / 0.5, -1)
    assert torch.allclose(backup_tabular(Q, "softmax", 0.5), (p * Q).sum(-1))
    assert (backup_tabular(Q, "softmax", 0.5) <= Q.max(-1).values + 1e-12).all()
    assert torch.allclose(backup_tabular(Q, "softmax", 1e-4), Q.max(-1).values)
    T, R = random_model(g)
    hard = value_iteration_tabular(R, T, None, 6, 0.9)
    assert torch.allclose(value_iteration_tabular(R, T, None, 6, 0.9, "softmax", 1e-4), hard, atol=1e-8)


def test_expected_next_is_the_matrix_product():
    g = torch.Generator().manual_seed(1)
    T, _ = random_model(g)
    V = torch.randn(5, generator=g, dtype=D)
    E = expected_next_tabular(V, T)
    assert E.shape == (5, 3)
    assert torch.allclose(E[2, 1], (T[1, 2] * V).sum())


def test_batched_equals_one_by_one():
    g = torch.Generator().manual_seed(2)
    T, R = random_model(g, batch=(3,))
    term = torch.zeros(3, 5, dtype=torch.bool)
    term[1, 4] = True
    Q = value_iteration_tabular(R, T, term, 4, 0.95, "softmax", 0.3)
    for i in range(3):
        assert torch.allclose(Q[i], value_iteration_tabular(R[i], T[i], term[i], 4, 0.95, "softmax", 0.3))
    b = torch.rand(3, 5, generator=g, dtype=D)
    Z = torch.rand(3, 5, generator=g, dtype=D)
    out = filter_step_tabular(b, T[:, 0], Z)
    for i in range(3):
        assert torch.allclose(out[i], filter_step_tabular(b[i], T[i, 0], Z[i]))


def test_filter_from_a_delta_belief():
    T, _, _ = corridor()
    T = 0.7 * T + 0.3 * torch.eye(4, dtype=D)          # moves fail with p 0.3
    b = torch.tensor([1.0, 0, 0, 0], dtype=D)
    b1 = filter_step_tabular(b, T[0])
    assert torch.allclose(b1, torch.tensor([0.3, 0.7, 0, 0], dtype=D))
    assert torch.allclose(predict_tabular(b, T[0]), T[0, 0])
    # Correction: multiply and normalise; None skips the predict (the first step).
    Z = torch.tensor([0.0, 1.0, 1.0, 1.0], dtype=D)
    assert torch.allclose(filter_step_tabular(b1, T[0], Z), torch.tensor([0, 0.42, 0.49, 0], dtype=D) / 0.91)
    assert torch.allclose(filter_step_tabular(b1, None, torch.ones(4, dtype=D)), b1)
    # Impossible everywhere: zero, not NaN.
    assert torch.equal(filter_step_tabular(b, None, torch.zeros(4, dtype=D)), torch.zeros(4, dtype=D))


def test_qmdp_and_ml_readout():
    g = torch.Generator().manual_seed(3)
    Q = torch.randn(5, 3, generator=g, dtype=D)
    b = torch.softmax(torch.randn(5, generator=g, dtype=D), -1)
    assert torch.allclose(qmdp_tabular(b, Q), (b[:, None] * Q).sum(0))
    assert torch.equal(qmdp_tabular(torch.eye(5, dtype=D)[2], Q), Q[2])
    ml = readout_ml_tabular(torch.tensor([0.2, 0.4, 0.4], dtype=D))
    assert torch.equal(ml, torch.tensor([0.0, 1.0, 0.0], dtype=D))  # lowest index among ties


def test_gradcheck_value_iteration_and_filter():
    g = torch.Generator().manual_seed(4)
    T, R = random_model(g, S=4, A=3)
    L = T.log().requires_grad_(True)
    R = R.requires_grad_(True)
    term = torch.tensor([False, False, True, False])
    for backup in ("softmax", "max"):   # random values: no ties, so the max is differentiable here
        assert torch.autograd.gradcheck(
            lambda L, R: value_iteration_tabular(R, L.softmax(-1), term, 3, 0.9, backup, 0.5), (L, R))
    b = torch.softmax(torch.randn(4, generator=g, dtype=D), -1).requires_grad_(True)
    Z = torch.rand(4, generator=g, dtype=D).add(0.1).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda b, L, Z: filter_step_tabular(b, L.softmax(-1)[1], Z), (b, L, Z))
    Q = torch.randn(4, 3, generator=g, dtype=D, requires_grad=True)
    assert torch.autograd.gradcheck(qmdp_tabular, (b, Q))


@pytest.mark.parametrize("kwargs,needle", [
    (dict(H=0), "H must be"), (dict(backup="mean"), "unknown backup"),
    (dict(backup="softmax", temperature=0.0), "temperature"),
])
def test_bad_arguments(kwargs, needle):
    T, R, term = corridor()
    args = dict(H=3, gamma=0.9) | kwargs
    with pytest.raises(ValueError, match=needle):
        value_iteration_tabular(R, T, term, **args)
    with pytest.raises(ValueError, match="must be"):
        value_iteration_tabular(R[:3], T, term, 3)


def test_agrees_with_the_grid_planner():
    """The same model as local kernels (planner.py) and as a dense matrix gives the same Q."""
    planner = pytest.importorskip("dan.training.algorithms.planner")
    assert tabular.SOFTMAX_TEMPERATURE == planner.SOFTMAX_TEMPERATURE
    g = torch.Generator().manual_seed(5)
    n, A = 5, 4
    S = 4 * n * n
    K = torch.randn(A, 4, 4, 3, 3, generator=g, dtype=D).flatten(-3).softmax(-1).view(A, 4, 4, 3, 3)
    # T[a, s, s'] = expected_next(one-hot V at s')[a, s]; mass off the grid is dropped by both.
    E = planner.expected_next(torch.eye(S, dtype=D).view(S, 4, n, n), K)        # (S', A, 4, n, n)
    T = E.flatten(2).permute(1, 2, 0)                                            # (A, S, S')
    R = torch.randn(1, A, 4, n, n, generator=g, dtype=D)
    term = torch.zeros(1, 4, n, n, dtype=torch.bool)
    term[0, :, 2, 2] = True
    for backup in ("max", "softmax"):
        Qg = planner.value_iteration(R, K, term, 5, 0.95, backup, 0.2)
        Qt = value_iteration_tabular(R.flatten(2)[0].T, T, term.flatten(1)[0], 5, 0.95, backup, 0.2)
        assert torch.allclose(Qg.flatten(2)[0].T, Qt, atol=1e-10)
