"""The point-based solver's initial bounds, anytime: the blind policies' α-vectors (the first
lower bound) and the upper bound's corners, R_max / (1-γ), then the MDP's (QMDP's) values,
then the fast informed bound (FIB).

Each operator H below (fixed-action, MDP and FIB backups) is monotone, a γ-contraction and
shifts with constants (H(v + c) = Hv + γc). Hence, for any v and d = Hv - v,
    Hv + γ min(d) / (1-γ)  <=  v*  <=  Hv + γ max(d) / (1-γ)        (MacQueen's bounds)
whatever v was: a loop may stop at any iteration (``stop()``: the deadline) and certify its
iterate; it stops early, too, once the bracket is narrower than ``tol``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from dan.expert.pointbased.model import SparseModel

Stop = Callable[[], bool]


def blind_alpha(m: SparseModel, a: int, stop: Stop, tol: float) -> np.ndarray:
    """A valid α-vector for always taking a: the blind policy's value iterated from below, then
    shifted by MacQueen's lower bound, w = v + min(d) / (1-γ) with d = H_a v - v, up or down:
    H_a w - w = d - min(d) >= 0, so α <= R_a + γ T_a α holds exactly (what makes the greedy
    policy of an α set worth its bound). The shift up matters at γ ~ 1: the loop stops once d's
    span is small, which can be long before the iterate's level is (aloha.10: 126.7 at b0
    unshifted, 518.4 shifted, the blind policy's value)."""
    g, r = m.g, m.R[:, a]
    v = np.full(m.S, r.min() / (1 - g))
    for _ in range(100_000):
        nv = r + g * m.tv(a, v)
        d = nv - v
        v = nv
        if (d.max() - d.min()) * g / (1 - g) < tol or stop():
            break
    d = r + g * m.tv(a, v) - v
    return v + float(d.min()) / (1 - g)


def mdp_backup(m: SparseModel, V: np.ndarray) -> np.ndarray:
    tv = np.bincount(m.t_row, weights=m.t_p * V[m.t_col], minlength=m.A * m.S)
    return (m.R.T + m.g * tv.reshape(m.A, m.S)).max(0)


def fib_backup(m: SparseModel, Q: np.ndarray) -> np.ndarray:
    """Q(s,a) <- R(s,a) + γ Σ_o max_a' Σ_s' T(s'|s,a) Z(o|s',a) Q(s',a'), all (s, a) at once."""
    per = np.add.reduceat(m.e_w[:, None] * Q[m.e_col], m.g_start, axis=0) if len(m.g_start) else \
        np.zeros((0, m.A))
    back = np.bincount(m.g_row, weights=per.max(1), minlength=m.A * m.S).reshape(m.A, m.S)
    return m.R + m.g * back.T


def fib_upper(m: SparseModel, stop: Stop, tol: float, setup: dict, max_iter: int = 2000) -> np.ndarray:
    """Q_FIB (S, A), the upper bound's planes (their max over a, the sawtooth's corner values),
    anytime: R_max / (1-γ); then MDP value iteration (QMDP's bound) certified by MacQueen's upper
    bound; then FIB sweeps from it, each certified the same way and kept where it improves. Every
    stage's result is a valid upper bound, so the deadline may cut any of them; ``setup`` is told
    how far it got ("upper": rmax / mdp / mdp converged / fib / fib converged; iteration counts)."""
    g = m.g
    V, it, done = certified(g, lambda V: mdp_backup(m, V), np.full(m.S, m.R.max() / (1 - g)), stop, tol, 100_000)
    stage = "mdp converged" if done else ("mdp" if it else "rmax")
    setup.update(mdp_iterations=it)
    Q = (m.R + g * np.bincount(m.t_row, weights=m.t_p * V[m.t_col],
                               minlength=m.A * m.S).reshape(m.A, m.S).T)
    it = 0
    if done:
        Q, it, fib_done = certified(g, lambda Q: fib_backup(m, Q), Q, stop, tol, max_iter)
        stage = "fib converged" if fib_done else ("fib" if it else stage)
    setup.update(fib_iterations=it, upper=stage)
    return Q


def certified(g: float, backup: Callable[[np.ndarray], np.ndarray], X: np.ndarray, stop: Stop,
              tol: float, max_iter: int) -> tuple[np.ndarray, int, bool]:
    """Iterate an upper-bound ``backup`` from the upper bound ``X``, each iterate certified by
    MacQueen's bound (so it stays an upper bound wherever ``stop`` cuts it); returns (bound,
    iterations, converged to ``tol``)."""
    it = 0
    while it < max_iter and not stop():
        nX = backup(X)
        d = nX - X
        X = np.minimum(X, nX + g * d.max() / (1 - g))
        it += 1
        if (d.max() - d.min()) * g / (1 - g) < tol:
            return X, it, True
    return X, it, False


__all__ = ["blind_alpha", "fib_upper", "mdp_backup", "fib_backup", "certified"]
