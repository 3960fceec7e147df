"""The B1/C1 adapter: dense tables from model tensors, the point-based solver on them, and
acting by its α-vectors with its own belief (on a small real world, so the solve is short)."""

import numpy as np
import pytest

from dan.errors import DanError
from dan.expert import belief_update
from dan.sim import GAMMA, NavPOMDP
from dan.sim.kernels import terminal_map, true_kernels, true_reward_map
from dan.expert.learned import rollout
from dan.training.algorithms.sarsop import (action_values, kernels_to_dense, observation_to_dense, reward_to_dense,
                                            solve_kernels, solve_kernels_world, solve_learned)
from dan.worldgen import WorldConfig, world_for


@pytest.fixture(scope="module")
def small():
    world = world_for("train", 1, config=WorldConfig(size=9, furniture_min=1, furniture_max=2))
    p = NavPOMDP.from_world(world)
    Zm = np.stack([p.obs("all").reshape(4, 9, 9) == o for o in range(8)]).astype(float)   # (O, 4, n, n)
    return p, Zm


def test_dense_tables_equal_the_pomdp(small):
    p, Zm = small
    np.testing.assert_array_equal(kernels_to_dense(true_kernels(p)), p.transition_dense(np.float64))
    np.testing.assert_array_equal(observation_to_dense(Zm), p.observation_dense("all", np.float64))
    np.testing.assert_array_equal(reward_to_dense(true_reward_map(p)), p.reward)


def test_learned_kernels_become_row_stochastic_and_pruned(small):
    p, _ = small
    rng = np.random.default_rng(0)
    logits = rng.normal(size=(4, 4, 9, 9, 36)) + 8 * true_kernels(p).reshape(4, 4, 9, 9, 36)
    K = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
    T = kernels_to_dense(K.reshape(4, 4, 9, 9, 4, 3, 3), prune=1e-3, top_k=None)
    np.testing.assert_allclose(T.sum(-1), 1.0, atol=1e-12)
    assert (T[T > 0] >= 1e-3).all() and (T > 0).sum(-1).max() <= 36
    # The true successor keeps most of the mass.
    assert (T[np.arange(4)[:, None], np.arange(p.n_states)[None], p.next_state.T] > 0.5).all()


def test_soft_models_become_sparse_and_rows_never_empty(small):
    p, Zm = small
    uniform = np.full((4, 4, 9, 9, 4, 3, 3), 1 / 36)
    T = kernels_to_dense(uniform)
    np.testing.assert_allclose(T.sum(-1), 1.0, atol=1e-12)
    assert (T > 0).sum(-1).max() == 6
    # All mass outside the grid (a corner cell pushing south-west): the row becomes a self-loop.
    K = true_kernels(p).copy()
    K[:, 0, 0, 0] = 0
    K[:, 0, 0, 0, 0, 0, 0] = 1.0                  # θ'=0, dy=-1, dx=-1 from cell (0, 0)
    T = kernels_to_dense(K)
    assert (T[:, 0, 0] == 1).all()
    Z = observation_to_dense(np.full((8, 4, 9, 9), 1 / 8))
    assert (Z > 0).sum(-1).max() == 4 and np.allclose(Z.sum(-1), 1)


def test_solve_and_act_by_alpha_vectors_with_its_own_belief(small):
    p, Zm = small
    T, Z = kernels_to_dense(true_kernels(p)), observation_to_dense(Zm)
    b0 = p.start_states / p.start_states.sum()
    sol, stats = solve_kernels(true_kernels(p), Zm, true_reward_map(p), b0, time_limit=3.0)
    assert stats["time_limit"] == 3.0 and stats["lower_bound"] <= stats["upper_bound"] + 1e-9
    assert stats["lower_bound"] > 0
    # The α-vector policy, run with exact belief updates from every start of b0, earns at least
    # its lower bound on average (the domain is deterministic, so the average is exact).
    obs = p.obs("all")
    returns = []
    for s in np.flatnonzero(p.start_states):
        b = b0 * Z[:, obs[s]]
        b = b / b.sum()
        ret, disc = 0.0, 1.0
        for _ in range(1000):
            q = action_values(sol, b)
            a = sol.action(b)
            assert q[a] == q.max()                  # the same decision (up to ties)
            ret += disc * p.reward[s, a]
            disc *= GAMMA
            s = int(p.next_state[s, a])
            if p.is_goal[s]:
                break
            b = belief_update(T, Z, b, a, int(obs[s]))
        returns.append(ret)
    assert np.mean(returns) >= stats["lower_bound"] - 1e-6
    assert action_values(sol, np.stack([b0, b0])).shape == (2, 4)


def test_observe_first_world_policy_from_kernels(small):
    """Through dan.expert.learned's observe-first path: the policy run in the true world from
    every start of b0 earns at least its reported lower bound on average."""
    p, Zm = small
    b0 = p.start_states / p.start_states.sum()
    policy, stats = solve_kernels_world(true_kernels(p), Zm, true_reward_map(p), b0, time_limit=3.0)
    assert stats["lower_bound"] <= stats["upper_bound"] + 1e-9 and stats["lower_bound"] > 0
    runs = [rollout(policy, p, int(s), max_steps=1000) for s in np.flatnonzero(p.start_states)]
    assert np.mean([r.discounted_return for r in runs]) >= stats["lower_bound"] - 1e-6
    assert np.mean([r.success for r in runs]) > 0.5


def test_bad_input_is_one_line(small):
    p, Zm = small
    with pytest.raises(DanError, match="time limit"):
        solve_learned(p.transition_dense(np.float64), Zm, p.reward, p.start_states / p.start_states.sum(), 0)
    with pytest.raises(DanError, match="kernels must be"):
        kernels_to_dense(np.zeros((4, 4, 9, 9, 36)))


def test_the_goal_is_terminal_for_a_learned_model(small):
    """A learned model has never seen a step from the goal (episodes end there): here its T
    leaves the goal and its R pays the goal's reward again. Marked terminal (as DAN._solve_sarsop
    does), the goal is absorbing with reward 0 again and the bounds are the true model's; not
    marked, the solver farms the goal and promises far more than the world gives."""
    p, Zm = small
    b0 = p.start_states / p.start_states.sum()
    K, R = true_kernels(p), true_reward_map(p)
    goal = terminal_map(p)
    bad_K, bad_R = K.copy(), R.copy()
    bad_K[:, goal] = 1 / 36                                  # from the goal anywhere around it
    bad_R[:, goal] = 20.0
    truth, _ = solve_kernels_world(K, Zm, R, b0, time_limit=3.0)
    fixed, stats = solve_kernels_world(bad_K, Zm, bad_R, b0, time_limit=3.0, terminal=goal)
    farmed, _ = solve_kernels_world(bad_K, Zm, bad_R, b0, time_limit=3.0)
    assert fixed.lower_bound == pytest.approx(truth.lower_bound, abs=0.05)
    assert farmed.lower_bound > truth.upper_bound + 20       # measured: 63 vs 17 after 3 s
    with pytest.raises(DanError, match="terminal must mark"):
        solve_kernels_world(K, Zm, R, b0, time_limit=1.0, terminal=np.zeros(5, bool))


def test_a_trial_budget_makes_the_plan_a_function_of_the_model_alone(small):
    """B1/C1 solve under ``sarsop_trials``: the same noisy learned model gives the same α-vectors
    and the same actions however fast the machine (here: however much CPU each solve may take),
    with exactly the budget's trials; a time limit alone does not promise that."""
    p, Zm = small
    rng = np.random.default_rng(1)
    logits = rng.normal(size=(4, 4, 9, 9, 36)) + 4 * true_kernels(p).reshape(4, 4, 9, 9, 36)
    K = (np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)).reshape(4, 4, 9, 9, 4, 3, 3)
    b0 = p.start_states / p.start_states.sum()
    a, sa = solve_kernels_world(K, Zm, true_reward_map(p), b0, time_limit=600.0, max_trials=12)
    b, sb = solve_kernels_world(K, Zm, true_reward_map(p), b0, time_limit=300.0, max_trials=12)
    assert sa["trials"] == sb["trials"] == 12 and not sa["time_bound_hit"]
    np.testing.assert_array_equal(a.solution.alphas, b.solution.alphas)
    np.testing.assert_array_equal(a.solution.alpha_actions, b.solution.alpha_actions)
    runs = [[rollout(pol, p, int(s), max_steps=60) for s in np.flatnonzero(p.start_states)] for pol in (a, b)]
    assert runs[0] == runs[1]
