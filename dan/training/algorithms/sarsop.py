"""SARSOP rows (B1, C1): the point-based solver (``dan.expert.pointbased``) on one environment's learned model.

A thin converter from the DAN's model tensors (local kernels, per-state observation
probabilities, reward map) to the dense T (A, S, S), Z (S, O) and R (S, A) that
``dan.expert.pointbased.solve_pomdp`` takes, and the call itself with a per-environment time
limit. numpy only: this planner is **not differentiable** (no gradient reaches the models
through it; B1/C1 use independently trained models).

Kernel mass that would leave the grid is dropped and each row renormalised (the outer ring
is a wall, so a trained model puts almost none there); a row left with nothing (all of it
outside) becomes a self-loop. Learned models give every entry some probability, and the
solver's cost grows with the non-zeros of T ∘ Z, so (ours) each row keeps at most ``top_k``
entries (T: 6 successors of 36, Z: 4 observations of 8) and drops those below ``prune`` (but
always its largest), then is renormalised. A well-trained model loses almost nothing; an
untrained one is approximated. The time limit bounds everything (conversion, the solver's
setup of its initial bounds, the search); the stats record the limit and the time used.
"""

from __future__ import annotations

import time

import numpy as np

from dan.errors import DanError
from dan.expert.learned import BeliefPolicy, solve_world
from dan.expert.pointbased import PomdpSolution, solve_pomdp
from dan.sim import GAMMA, N_ACTIONS

# (ours) Under B1/C1's trial budget each PBVI sweep backs up at most as many nodes as the trials
# since the last one did (the time limit's balance, counted in work), not the whole tree: on B1's
# learned models a whole sweep grows with the tree and took most of the solve (docs/architectures.md).
SWEEP_WORK = "trials"


def _sparsify(P: np.ndarray, prune: float, top_k: int | None) -> np.ndarray:
    """Rows (last axis) normalised, cut to their ``top_k`` largest entries and those >= ``prune``
    (the largest always stays), renormalised. All-zero rows stay zero (the caller decides)."""
    total = P.sum(-1, keepdims=True)
    P = np.divide(P, total, out=np.zeros_like(P), where=total > 0)
    order = np.argsort(-P, axis=-1, kind="stable")
    rank = np.empty_like(order)
    np.put_along_axis(rank, order, np.arange(P.shape[-1]), axis=-1)
    keep = (rank == 0) | (P >= prune)
    if top_k is not None:
        keep &= rank < top_k
    P = np.where(keep & (P > 0), P, 0.0)
    total = P.sum(-1, keepdims=True)
    return np.divide(P, total, out=np.zeros_like(P), where=total > 0)


def kernels_to_dense(K: np.ndarray, prune: float = 1e-4, top_k: int | None = 6) -> np.ndarray:
    """T (A, S, S) float64, ``T[a, s, s'] = P(s' | s, a)``, from kernels (A, 4, n, n, 4, 3, 3)."""
    K = np.asarray(K, dtype=np.float64)
    if K.ndim != 7 or K.shape[1] != 4 or K.shape[4:] != (4, 3, 3) or K.shape[2] != K.shape[3]:
        raise DanError(f"kernels must be (A, 4, n, n, 4, 3, 3), got {K.shape}")
    A, _, n = K.shape[:3]
    S = 4 * n * n
    _, y, x, th2, i, j = np.meshgrid(*(np.arange(k) for k in (4, n, n, 4, 3, 3)), indexing="ij")
    y2, x2 = y + i - 1, x + j - 1
    inside = (y2 >= 0) & (y2 < n) & (x2 >= 0) & (x2 < n)
    dst = ((th2 * n + y2) * n + x2)[inside]
    Kin = np.where(inside, K, 0.0).reshape(A, S, 36)                 # mass leaving the grid dropped
    Kin = _sparsify(Kin, prune, top_k)
    T = np.zeros((A, S, S))
    flat = inside.reshape(S, 36)
    dst_all = np.zeros((S, 36), np.int64)
    dst_all[flat] = dst
    rows = np.broadcast_to(np.arange(S)[:, None], (S, 36))
    for a in range(A):
        np.add.at(T[a], (rows[flat], dst_all[flat]), Kin[a][flat])
    empty = T.sum(-1) == 0
    T[:, np.arange(S), np.arange(S)] += empty                            # nothing left: stay put
    return T


def observation_to_dense(Z: np.ndarray, prune: float = 1e-4, top_k: int | None = 4) -> np.ndarray:
    """Z (S, O) or (A, S, O) float64, ``Z[.., s', o] = P(o | s')``, from per-state observation
    probabilities laid out (O, 4, n, n) or (A, O, 4, n, n) (the bits observation model's
    categorical over the O observations at every state), or already flat (S, O) / (A, S, O)."""
    Z = np.asarray(Z, dtype=np.float64)
    if Z.ndim >= 4 and Z.shape[-3] == 4:
        Z = np.moveaxis(Z.reshape(Z.shape[:-3] + (-1,)), -2, -1)    # (..., O, S) -> (..., S, O)
    if Z.ndim not in (2, 3):
        raise DanError(f"observation model must be (O, 4, n, n), (A, O, 4, n, n), (S, O) or (A, S, O), got {Z.shape}")
    if np.any(Z.sum(-1) <= 0):
        raise DanError("observation model: a state gives every observation probability 0")
    return _sparsify(Z, prune, top_k)


def reward_to_dense(R: np.ndarray) -> np.ndarray:
    """R (S, A) float64 from a reward map (A, 4, n, n)."""
    R = np.asarray(R, dtype=np.float64)
    if R.ndim != 4 or R.shape[1] != 4:
        raise DanError(f"reward map must be (A, 4, n, n), got {R.shape}")
    return R.reshape(R.shape[0], -1).T.copy()


def solve_learned(T: np.ndarray, Z: np.ndarray, R: np.ndarray, b0: np.ndarray, time_limit: float,
                  gamma: float = GAMMA, **solver_options) -> tuple[PomdpSolution, dict]:
    """Run ``solve_pomdp`` on dense learned T (A, S, S), Z (S, O) or (A, S, O), R (S, A) from
    b0 (S,) for at most ``time_limit`` seconds. Returns the solution (α-vectors and actions;
    ``.action(belief)`` acts) and the stats a B1/C1 row records. Not differentiable."""
    if time_limit <= 0:
        raise DanError(f"SARSOP time limit must be positive, got {time_limit}")
    T = np.asarray(T, np.float64)
    if T.ndim != 3 or T.shape[0] != N_ACTIONS:
        raise DanError(f"T must be ({N_ACTIONS}, S, S), got {T.shape}")
    sol = solve_pomdp(T, Z, R, gamma, np.asarray(b0, np.float64), time_limit=time_limit, **solver_options)
    stats = {"time_limit": float(time_limit), "clock": sol.clock, "solve_time": sol.solve_time,
             "cpu_s": sol.cpu_time, "setup_s": sol.setup["cpu_s" if sol.clock == "cpu" else "wall_s"],
             "upper_init": sol.setup["upper"], "lower_bound": sol.lower_bound,
             "upper_bound": sol.upper_bound, "trials": sol.trials, "backups": sol.backups,
             "alphas": int(len(sol.alphas))}
    return sol, stats


def solve_kernels(K: np.ndarray, Z: np.ndarray, R: np.ndarray, b0: np.ndarray, time_limit: float,
                  gamma: float = GAMMA, prune: float = 1e-4, top_k: tuple[int | None, int | None] = (6, 4),
                  **solver_options) -> tuple[PomdpSolution, dict]:
    """:func:`solve_learned` on one environment's model tensors: kernels (A, 4, n, n, 4, 3, 3),
    observation probabilities (see :func:`observation_to_dense`), reward map (A, 4, n, n)."""
    return solve_learned(kernels_to_dense(K, prune, top_k[0]), observation_to_dense(Z, prune, top_k[1]), reward_to_dense(R),
                         b0, time_limit, gamma, **solver_options)





def absorbing(T: np.ndarray, R: np.ndarray, terminal: np.ndarray) -> np.ndarray:
    """Make the states ``terminal`` marks ((4, n, n) or (S,) bool) absorbing with reward 0 in
    dense T (A, S, S) and R (S, A), in place, as the domain and VI treat the goal. Returns their
    indices."""
    term = np.flatnonzero(np.asarray(terminal, bool).ravel())
    if np.asarray(terminal).size != R.shape[0]:
        raise DanError(f"terminal must mark {R.shape[0]} states, got {np.asarray(terminal).shape}")
    T[:, term, :] = 0.0
    T[:, term, term] = 1.0
    R[term] = 0.0
    return term


def solve_kernels_world(K: np.ndarray, Z: np.ndarray, R: np.ndarray, b0: np.ndarray, time_limit: float,
                        gamma: float = GAMMA, prune: float = 1e-4, top_k: tuple[int | None, int | None] = (6, 4),
                        terminal: np.ndarray | None = None, **solver_options) -> tuple[BeliefPolicy, dict]:
    """The B1/C1 path of ``dan.expert.learned`` on one environment's model tensors: the
    observe-first model (the robot sees o_0 before its first action, as the experts do), the
    solve from b0, and a :class:`BeliefPolicy` that filters with its own model (``reset(o0)``,
    ``act()``, ``update(a, o)``). Prefer this to :func:`solve_kernels`, whose plain solve from
    b0 does not know that the first observation comes before the first action. Not differentiable.

    ``time_limit`` (process CPU seconds unless ``clock="wall"``) bounds the whole call, the
    conversion of the tensors included; the stats (also ``policy.stats``) record the limit and
    the time used (``used_s``; ``convert_s``, ``setup_s`` of it).

    ``terminal`` (4, n, n) or (S,) bool marks the goal's states: they become absorbing with reward
    0, as in the domain (``dan.sim``) and in VI. A learned model never sees a step from the goal
    (episodes end there), so without this its T and R there are arbitrary, and the solver finds
    policies that collect the goal's reward again and again."""
    if not time_limit > 0:
        raise DanError(f"SARSOP time limit must be positive, got {time_limit}")
    tick = time.perf_counter if solver_options.get("clock") == "wall" else time.process_time
    t0 = tick()
    T, Zd, Rd = kernels_to_dense(K, prune, top_k[0]), observation_to_dense(Z, prune, top_k[1]), reward_to_dense(R)
    if terminal is not None:
        absorbing(T, Rd, terminal)
    policy = solve_world(T, Zd, Rd, b0, time_limit, gamma, spent=tick() - t0, **solver_options)
    return policy, policy.stats


def action_values(solution: PomdpSolution, belief: np.ndarray) -> np.ndarray:
    """(A,) or (B, A): for each action, the best α·b among that action's α-vectors (acting is
    the argmax, the same action as ``solution.action``; an action with no α-vector gets -inf)."""
    b = np.asarray(belief, np.float64)
    vals = b @ solution.alphas.T                                   # (..., K)
    out = np.full(vals.shape[:-1] + (N_ACTIONS,), -np.inf)
    for a in range(N_ACTIONS):
        mine = solution.alpha_actions == a
        if mine.any():
            out[..., a] = vals[..., mine].max(-1)
    return out
__all__ = ["SWEEP_WORK", "absorbing", "kernels_to_dense", "observation_to_dense", "reward_to_dense", "solve_learned", "solve_kernels",
           "solve_kernels_world", "action_values"]
