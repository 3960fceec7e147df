"""Task A: exact value iteration on the fully observed navigation MDP, and QMDP on top of it.

The MDP is deterministic with a terminal goal, so synchronous value iteration on the sparse
(S, A) successor table reaches its exact fixed point (bit for bit) after about as many sweeps
as the longest shortest path; we iterate until two sweeps are equal instead of using a
tolerance. QMDP (Littman et al. 1995) scores action a at belief b by sum_s b(s) Q(s, a): it is
exact once the state is known and an upper bound on the POMDP value, but it never acts to gain
information, so from a wide belief it tends to stop and wait.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dan.errors import DanError
from dan.sim import GAMMA, R_GOAL, R_STEP, STAY, NavPOMDP

# Two Q values closer than this are the same action value (ties are broken by action index).
TIE_TOL = 1e-9


@dataclass(frozen=True, eq=False)
class MDPSolution:
    """Optimal values of one map's MDP. ``dist`` counts actions to the goal (-1: unreachable)."""

    V: np.ndarray            # (S,) float64, 0 at the goal and in invalid states
    Q: np.ndarray            # (S, A) float64
    dist: np.ndarray         # (S,) int64 shortest number of actions to the goal
    best: np.ndarray         # (S,) int64 greedy action, lowest index among optimal ones (never stay)
    optimal: np.ndarray      # (S, A) bool: the action is optimal (stay excluded)
    iterations: int


def value_iteration(next_state: np.ndarray, reward: np.ndarray, terminal: np.ndarray,
                    gamma: float = GAMMA, max_iter: int = 100_000) -> tuple[np.ndarray, np.ndarray, int]:
    """Exact VI for a deterministic MDP: (V (S,), Q (S, A), sweeps). ``terminal`` states keep V = 0."""
    if next_state.shape != reward.shape or next_state.ndim != 2:
        raise DanError(f"next_state {next_state.shape} and reward {reward.shape} must both be (S, A)")
    if terminal.shape != (next_state.shape[0],):
        raise DanError(f"terminal must be ({next_state.shape[0]},), got {terminal.shape}")
    V = np.zeros(next_state.shape[0])
    for it in range(1, max_iter + 1):
        Q = reward + gamma * V[next_state]
        V_new = np.where(terminal, 0.0, Q.max(1))
        if np.array_equal(V_new, V):
            return V, Q, it
        V = V_new
    raise DanError(f"value iteration did not converge in {max_iter} sweeps")


def solve_mdp(pomdp: NavPOMDP, gamma: float = GAMMA) -> MDPSolution:
    """The optimal MDP solution of ``pomdp``'s map (its ``next_state``/``reward`` tables)."""
    terminal = pomdp.is_goal | ~pomdp.valid
    V, Q, it = value_iteration(pomdp.next_state, pomdp.reward, terminal, gamma)
    # Read off V when it is the pure step-cost form (exact; 15x cheaper than a search), else the
    # definition, NavPOMDP.goal_distance (tests check both agree).
    dist = _distances_from_values(V, pomdp, gamma)
    if dist is None:
        dist = pomdp.goal_distance
    optimal = Q >= V[:, None] - TIE_TOL
    optimal[:, STAY] = False
    optimal[terminal] = False
    best = np.where(optimal.any(1), np.argmax(optimal, 1), STAY)
    return MDPSolution(V=V, Q=Q, dist=dist, best=best, optimal=optimal, iterations=it)


def _distances_from_values(V: np.ndarray, pomdp: NavPOMDP, gamma: float) -> np.ndarray | None:
    """Shortest action counts read off V = c + (R_GOAL - c) γ^(d-1), c = R_STEP / (1 - γ)
    (the optimal path never collides); None if some state does not fit (e.g. unreachable)."""
    c = R_STEP / (1 - gamma)
    live = pomdp.valid & ~pomdp.is_goal
    with np.errstate(divide="ignore", invalid="ignore"):
        d = 1 + np.round(np.log((V - c) / (R_GOAL - c)) / np.log(gamma))
    d = np.where(live & np.isfinite(d), d, 0)
    fits = np.abs(c + (R_GOAL - c) * gamma ** (d - 1) - V) <= 1e-9
    if not (fits | ~live).all():
        return None
    return np.where(live, d, np.where(pomdp.is_goal, 0, -1)).astype(np.int64)


def qmdp_action_values(Q: np.ndarray, belief: np.ndarray) -> np.ndarray:
    """sum_s b(s) Q(s, a) for a belief (S,) or a batch (B, S); ``Q`` is (S, A)."""
    belief = np.asarray(belief, dtype=np.float64)
    if belief.shape[-1] != Q.shape[0]:
        raise DanError(f"belief has {belief.shape[-1]} states but Q has {Q.shape[0]}")
    return belief @ Q


def belief_update(T: np.ndarray, Z: np.ndarray, belief: np.ndarray, action: int, obs: int) -> np.ndarray:
    """Exact Bayes filter b'(s') ∝ Z[a, s', o] sum_s T[a, s, s'] b(s); T (A, S, S), Z (A, S, O) or (S, O)."""
    Z_a = Z[action] if Z.ndim == 3 else Z
    prior = np.asarray(belief, dtype=np.float64) @ T[action]
    post = prior * Z_a[:, obs]
    total = post.sum()
    if total <= 0:
        raise DanError(f"observation {obs} has probability 0 after action {action} from this belief")
    return post / total


def qmdp_policy_action(Q: np.ndarray, belief: np.ndarray) -> int:
    """The QMDP action: argmax of the action values, lowest index among ties."""
    q = qmdp_action_values(Q, belief)
    return int(np.flatnonzero(q >= q.max() - TIE_TOL)[0])


__all__ = ["MDPSolution", "value_iteration", "solve_mdp", "qmdp_action_values", "belief_update",
           "qmdp_policy_action", "TIE_TOL"]
