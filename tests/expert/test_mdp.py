"""Exact VI against breadth-first search, and QMDP by hand."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from dan.errors import DanError
from dan.expert import belief_update, qmdp_action_values, qmdp_policy_action, solve_mdp, value_iteration
from dan.sim import GAMMA, R_GOAL, R_STEP, NavPOMDP
from dan.worldgen import world_for


def _bfs_values(p: NavPOMDP) -> np.ndarray:
    """Shortest action counts to the goal by BFS on reversed edges, turned into discounted values."""
    S = p.n_states
    preds = [[] for _ in range(S)]
    for s in range(S):
        if p.valid[s] and not p.is_goal[s]:
            for a in range(3):
                preds[int(p.next_state[s, a])].append(s)
    dist = np.full(S, -1)
    queue = deque(np.flatnonzero(p.is_goal).tolist())
    dist[list(queue)] = 0
    while queue:
        u = queue.popleft()
        for v in preds[u]:
            if dist[v] < 0:
                dist[v] = dist[u] + 1
                queue.append(v)
    d = dist.astype(float)
    # d - 1 step rewards, then the goal reward on the d-th action.
    v = R_STEP * (1 - GAMMA ** (d - 1)) / (1 - GAMMA) + GAMMA ** (d - 1) * R_GOAL
    return np.where(dist > 0, v, 0.0), dist


def _small_map() -> NavPOMDP:
    occ = np.ones((7, 7), bool)
    occ[1, 1:6] = False
    occ[1:6, 5] = False
    occ[3, 1:6] = False
    occ[5, 2:6] = False
    return NavPOMDP.from_maps(occ, occ, (2, 5))


@pytest.mark.parametrize("make", [_small_map, lambda: NavPOMDP.from_world(world_for("test500", 0))])
def test_vi_equals_bfs(make):
    p = make()
    sol = solve_mdp(p)
    want, dist = _bfs_values(p)
    ok = p.valid & (dist >= 0)
    np.testing.assert_allclose(sol.V[ok], want[ok], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(sol.dist[ok], dist[ok])
    # The greedy action really is optimal and never stays.
    s = np.flatnonzero(p.start_states)
    assert np.all(sol.best[s] != 3)
    np.testing.assert_allclose(sol.Q[s, sol.best[s]], sol.V[s], atol=1e-9)


def test_value_iteration_rejects_bad_shapes():
    with pytest.raises(DanError, match="must both be"):
        value_iteration(np.zeros((3, 2), int), np.zeros((3, 3)), np.zeros(3, bool))


def test_qmdp_by_hand():
    # Three states, two actions; Q chosen by hand.
    Q = np.array([[1.0, 0.0], [0.0, 2.0], [3.0, 1.0]])
    b = np.array([0.5, 0.25, 0.25])
    np.testing.assert_allclose(qmdp_action_values(Q, b), [0.5 + 0.75, 0.5 + 0.25])
    assert qmdp_policy_action(Q, b) == 0
    assert qmdp_policy_action(Q, np.array([0.0, 1.0, 0.0])) == 1
    with pytest.raises(DanError, match="states"):
        qmdp_action_values(Q, np.ones(4) / 4)


def test_belief_update_by_hand():
    T = np.zeros((1, 3, 3))
    T[0] = [[0, 1, 0], [0, 0, 1], [1, 0, 0]]          # a cycle 0 -> 1 -> 2 -> 0
    Z = np.array([[0.9, 0.1], [0.5, 0.5], [0.1, 0.9]])
    b = belief_update(T, Z, np.array([0.5, 0.5, 0.0]), 0, 1)
    # prior (0, .5, .5); times Z[:, 1] = (0, .25, .45); normalised
    np.testing.assert_allclose(b, [0, 0.25 / 0.7, 0.45 / 0.7])
    with pytest.raises(DanError, match="probability 0"):
        belief_update(T, np.array([[1.0, 0], [1.0, 0], [1.0, 0]]), np.array([1.0, 0, 0]), 0, 1)
