"""The navigation POMDP's exact tables as the local tensors the DAN algorithms consume.

Layout (see ``dan.training.algorithms``): a local transition kernel gives, for a source state
(θ, y, x) and action a, the distribution over the 36 successors (θ', y + dy, x + dx),
dy, dx ∈ {-1, 0, 1}, stored as ``[θ', dy + 1, dx + 1]`` (world frame, dy along y). Every move of
the domain is local (forward goes one cell, turns and stay keep the cell), so the exact
kernels are one-hot. These are the labels of the independent regime (T, R) and the oracles
of the algorithm tests.
"""

from __future__ import annotations

import numpy as np

from dan.sim.pomdp import N_ACTIONS, NavPOMDP, state_xyt


def true_kernels(pomdp: NavPOMDP) -> np.ndarray:
    """(A, 4, n, n, 4, 3, 3) float64 one-hot kernels ``[a, θ, y, x, θ', dy+1, dx+1]`` of
    ``pomdp.next_state`` (collisions, goal and invalid states are self-loops there)."""
    n, S = pomdp.n, pomdp.n_states
    x, y, t = state_xyt(np.arange(S), n)
    x2, y2, t2 = state_xyt(pomdp.next_state.T, n)           # (A, S)
    dx, dy = x2 - x, y2 - y
    if np.abs(dx).max() > 1 or np.abs(dy).max() > 1:
        raise AssertionError("a transition leaves the 3x3 neighbourhood")  # impossible by construction
    K = np.zeros((N_ACTIONS, S, 4, 3, 3))
    a = np.arange(N_ACTIONS)[:, None]
    K[a, np.arange(S)[None, :], t2, dy + 1, dx + 1] = 1.0
    return K.reshape(N_ACTIONS, 4, n, n, 4, 3, 3)


def true_reward_map(pomdp: NavPOMDP) -> np.ndarray:
    """(A, 4, n, n) float64: ``pomdp.reward`` [s, a] as ``[a, θ, y, x]``."""
    return pomdp.reward.T.reshape(N_ACTIONS, 4, pomdp.n, pomdp.n).copy()


def terminal_map(pomdp: NavPOMDP, include_invalid: bool = False) -> np.ndarray:
    """(4, n, n) bool: the goal states; with ``include_invalid`` also the states in occupied
    cells (the exact expert's terminal set, ``dan.expert.solve_mdp``)."""
    term = pomdp.is_goal | ~pomdp.valid if include_invalid else pomdp.is_goal
    return term.reshape(4, pomdp.n, pomdp.n).copy()


__all__ = ["true_kernels", "true_reward_map", "terminal_map"]
