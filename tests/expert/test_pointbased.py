"""The generic point-based solver and the Cassandra .pomdp reader/writer."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dan.errors import DanError
from dan.expert.pointbased import solve_pomdp
from dan.expert.pomdp_io import PomdpModel, read_pomdp, write_pomdp

SHARED = Path(__file__).resolve().parents[3] / "shared" / "pomdp"
needs_shared = pytest.mark.skipif(not (SHARED / "Tiger.pomdp").exists(), reason="../shared/pomdp absent")


def _tiger() -> PomdpModel:
    T = np.stack([np.eye(2), np.full((2, 2), 0.5), np.full((2, 2), 0.5)])
    Z = np.stack([np.array([[0.85, 0.15], [0.15, 0.85]]), np.full((2, 2), 0.5), np.full((2, 2), 0.5)])
    R = np.array([[-1.0, -100.0, 10.0], [-1.0, 10.0, -100.0]])
    return PomdpModel(T=T, Z=Z, R=R, gamma=0.95, b0=np.array([0.5, 0.5]))


def _exact_two_state(m: PomdpModel, iters: int = 400) -> float:
    """Exact value iteration over α-vectors for a 2-state POMDP, pruning to the upper envelope
    (each surviving vector is the maximum somewhere on a fine grid of p = b(s1))."""
    grid = np.linspace(0, 1, 401)
    B = np.stack([1 - grid, grid], 1)
    alphas = np.zeros((1, 2))
    A, O = m.T.shape[0], m.Z.shape[2]
    for _ in range(iters):
        new = []
        for a in range(A):
            # g[o][k] = sum_s' T(s'|s,a) Z(o|s',a) alpha_k(s')
            g = [alphas @ (m.T[a] * m.Z[a][:, o][None, :]).T for o in range(O)]
            cross = m.R[:, a][None, :]
            for o in range(O):
                cross = (cross[:, None, :] + m.gamma * g[o][None, :, :]).reshape(-1, 2)
                cross = cross[np.unique(np.argmax(B @ cross.T, 1))]
            new.append(cross)
        alphas = np.concatenate(new)
        alphas = alphas[np.unique(np.argmax(B @ alphas.T, 1))]
    return float(np.max(alphas @ m.b0))


def test_tiger_matches_exact_solution():
    m = _tiger()
    exact = _exact_two_state(m)
    assert exact == pytest.approx(19.37, abs=0.01)          # the published Tiger value
    sol = solve_pomdp(m.T, m.Z, m.R, m.gamma, m.b0, time_limit=20, epsilon=1e-3)
    assert sol.lower_bound - 1e-6 <= exact <= sol.upper_bound + 1e-6
    assert sol.upper_bound - sol.lower_bound <= 2e-3
    assert sol.action(m.b0) == 0                            # listen first


def test_fully_observable_pomdp_matches_mdp_value():
    """With identity observations the POMDP value is sum_b0 max_a [R + γ T V*] of the MDP's V*."""
    rng = np.random.default_rng(0)
    S, A = 5, 3
    T = rng.dirichlet(np.ones(S) * 0.5, size=(A, S))
    R = rng.normal(size=(S, A))
    Z = np.broadcast_to(np.eye(S), (A, S, S)).copy()
    b0 = rng.dirichlet(np.ones(S))
    V = np.zeros(S)
    for _ in range(3000):
        V = (R + 0.9 * np.einsum("ast,t->sa", T, V)).max(1)
    exact = max(float(b0 @ (R[:, a] + 0.9 * T[a] @ V)) for a in range(A))
    sol = solve_pomdp(T, Z, R, 0.9, b0, time_limit=20, epsilon=1e-4)
    assert sol.lower_bound - 1e-6 <= exact <= sol.upper_bound + 1e-6
    assert sol.upper_bound - sol.lower_bound <= 1e-3


def test_bad_models():
    m = _tiger()
    with pytest.raises(DanError, match="sums to"):
        solve_pomdp(m.T * 0.5, m.Z, m.R, 0.95, m.b0)
    with pytest.raises(DanError, match="R must be"):
        solve_pomdp(m.T, m.Z, m.R.T, 0.95, m.b0)
    with pytest.raises(DanError, match="initial belief"):
        solve_pomdp(m.T, m.Z, m.R, 0.95, np.array([0.7, 0.7]))


def test_generic_solver_brackets_the_set_belief_optimum_on_a_tiny_map():
    """Cross-check of the two solvers: the exported tiny navigation POMDP's value is γ x ours."""
    from dan.expert import SetModel
    from dan.expert.solve import nav_pomdp_model
    from dan.sim import GAMMA, NavPOMDP
    from test_setbelief import _exact_optimum

    occ = np.ones((7, 7), bool)
    occ[1, 1:6] = occ[3, 1:6] = occ[5, 1:6] = False
    occ[1:6, 1] = occ[1:6, 5] = False
    occ[2, 3] = False
    p = NavPOMDP.from_maps(occ, occ, (5, 5))
    members = np.flatnonzero(p.start_states)
    opt = GAMMA * _exact_optimum(SetModel.build(p), members)
    model = nav_pomdp_model(p, p.start_states)
    sol = solve_pomdp(model.T, model.Z, model.R, model.gamma, model.b0, time_limit=3)
    assert sol.lower_bound - 1e-6 <= opt <= sol.upper_bound + 1e-6
    print(f"tiny nav map: generic [{sol.lower_bound:.3f}, {sol.upper_bound:.3f}] vs exact {opt:.3f}")
