"""The earlier point-based solver (commit 542cb06, dan/expert/pointbased.py),
kept verbatim below this note (its module docstring replaced by it) as the baseline that
benchmarks/expert.py times beside the new one. Not part of the package; never import it from dan."""


from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from dan.errors import DanError
from dan.expert.pomdp_io import validate_model


@dataclass
class PomdpSolution:
    """Bounds at b0 and the lower-bound policy (α-vectors, each with its action)."""

    lower_bound: float
    upper_bound: float
    alphas: np.ndarray        # (K, S)
    alpha_actions: np.ndarray  # (K,)
    solve_time: float
    trials: int
    backups: int

    def action(self, belief: np.ndarray) -> int:
        """The lower-bound policy's action at ``belief``."""
        return int(self.alpha_actions[np.argmax(self.alphas @ np.asarray(belief, float))])

    def value(self, belief: np.ndarray) -> float:
        return float(np.max(self.alphas @ np.asarray(belief, float)))


class _Solver:
    def __init__(self, T: np.ndarray, Z: np.ndarray, R: np.ndarray, gamma: float):
        self.A, self.S, _ = T.shape
        self.O = Z.shape[2]
        self.R, self.g = R, gamma
        # Per action: T entries (for MDP sweeps) and T ∘ Z entries (for beliefs and backups).
        self.t_ent, self.tz_ent = [], []
        for a in range(self.A):
            r, c = np.nonzero(T[a])
            p = T[a][r, c]
            self.t_ent.append((r, c, p))
            zr, zo = np.nonzero(Z[a][c])                      # entry index, observation
            self.tz_ent.append((r[zr], c[zr], zo, p[zr] * Z[a][c[zr], zo]))
        S, A = self.S, self.A
        self.alphas = np.array([self._blind(a) for a in range(A)])
        self.alpha_act = np.arange(A)
        self.corner = self._fib()
        self.p_idx: list[np.ndarray] = []
        self.p_val: list[np.ndarray] = []
        self.pvals = np.zeros(0)
        self.pcorner = np.zeros(0)
        self.pidx: dict[bytes, int] = {}
        self._flat = None
        self.backups = 0

    # --- sparse products ---------------------------------------------------------------
    def _tv(self, a: int, v: np.ndarray) -> np.ndarray:
        """(T_a v)(s) = sum_s' T(s'|s,a) v(s'); v may be (S,) or (S, k)."""
        r, c, p = self.t_ent[a]
        if v.ndim == 1:
            return np.bincount(r, weights=p * v[c], minlength=self.S)
        return np.stack([np.bincount(r, weights=p * v[c, j], minlength=self.S) for j in range(v.shape[1])], 1)

    def _blind(self, a: int) -> np.ndarray:
        """Value of always taking a (a valid α-vector), by iteration from below."""
        v = np.full(self.S, self.R[:, a].min() / (1 - self.g))
        for _ in range(100_000):
            nv = self.R[:, a] + self.g * self._tv(a, v)
            if np.abs(nv - v).max() < 1e-10:
                break
            v = nv
        # One more backup from below keeps it a lower bound of the blind policy's value.
        return np.minimum(v, self.R[:, a] + self.g * self._tv(a, v))

    def _fib(self, max_iter: int = 2000, tol: float = 1e-7) -> np.ndarray:
        """Corner values: MDP VI (QMDP) to convergence, then FIB sweeps from above. Every
        iterate from an upper bound stays one, so stopping early is safe."""
        V = np.full(self.S, self.R.max() / (1 - self.g))
        for _ in range(100_000):
            nV = np.max([self.R[:, a] + self.g * self._tv(a, V) for a in range(self.A)], axis=0)
            if np.abs(nV - V).max() < tol:
                V = nV
                break
            V = nV
        Q = np.stack([self.R[:, a] + self.g * self._tv(a, V) for a in range(self.A)], 1)
        for _ in range(max_iter):
            nq = np.empty_like(Q)
            for a in range(self.A):
                r, c, o, w = self.tz_ent[a]
                key = r * self.O + o
                per = np.stack([np.bincount(key, weights=w * Q[c, a2], minlength=self.S * self.O)
                                for a2 in range(self.A)], 1).reshape(self.S, self.O, self.A)
                nq[:, a] = self.R[:, a] + self.g * per.max(2).sum(1)
            nq = np.minimum(nq, Q)
            done = np.abs(nq - Q).max() < tol
            Q = nq
            if done:
                break
        return Q.max(1)

    # --- bounds ------------------------------------------------------------------------
    def lower(self, b: np.ndarray) -> float:
        return float((self.alphas @ b).max())

    def _points(self):
        if self._flat is None and self.p_idx:
            sizes = np.array([len(x) for x in self.p_idx])
            self._flat = (np.concatenate(self.p_idx), np.concatenate(self.p_val),
                          np.concatenate(([0], np.cumsum(sizes)[:-1])))
        return self._flat

    def upper_many(self, B: np.ndarray) -> np.ndarray:
        """Sawtooth upper bound of each row of B (n, S)."""
        base = B @ self.corner
        pts = self._points()
        if pts is None:
            return base
        idx, val, ptr = pts
        ratio = np.minimum.reduceat(B[:, idx] / val, ptr, axis=1)        # (n, M)
        return np.minimum(base, (base[:, None] + (self.pvals - self.pcorner)[None, :] * ratio).min(1))

    def upper(self, b: np.ndarray) -> float:
        return float(self.upper_many(b[None, :])[0])

    def successors(self, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """P[a, o] and next beliefs NB[a, o] (A, O, S) (rows of impossible o are zero)."""
        P = np.zeros((self.A, self.O))
        NB = np.zeros((self.A, self.O, self.S))
        for a in range(self.A):
            r, c, o, w = self.tz_ent[a]
            joint = np.bincount(o * self.S + c, weights=b[r] * w, minlength=self.O * self.S).reshape(self.O, self.S)
            P[a] = joint.sum(1)
            NB[a] = joint / np.maximum(P[a][:, None], 1e-300)
        return P, NB

    def q_upper(self, b: np.ndarray, P: np.ndarray, NB: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Upper-bound action values at b and the upper bounds of the next beliefs (A, O)."""
        live = P > 0
        un = np.zeros((self.A, self.O))
        un[live] = self.upper_many(NB[live])
        return b @ self.R + self.g * (P * un).sum(1), un

    def backup(self, b: np.ndarray, P: np.ndarray, NB: np.ndarray) -> None:
        qu, _ = self.q_upper(b, P, NB)
        u = float(qu.max())
        if u < self.upper(b) - 1e-12:
            key = np.round(b, 12).tobytes()
            row = self.pidx.get(key)
            if row is None:
                nz = np.flatnonzero(b > 0)
                self.pidx[key] = len(self.p_idx)
                self.p_idx.append(nz)
                self.p_val.append(b[nz])
                self.pvals = np.append(self.pvals, u)
                self.pcorner = np.append(self.pcorner, float(self.corner @ b))
                self._flat = None
            else:
                self.pvals[row] = min(self.pvals[row], u)
        self._alpha_backup(b, NB)
        self.backups += 1

    def _alpha_backup(self, b: np.ndarray, NB: np.ndarray) -> None:
        """Lower bound: point-based α-vector backup at b, all observations of an action in one
        pass; the new vector is kept only if it raises L(b)."""
        best = self.alphas[np.argmax(self.alphas @ NB.reshape(-1, self.S).T, axis=0)].reshape(self.A, self.O, self.S)
        best_v, best_alpha, best_a = -np.inf, None, 0
        for a in range(self.A):
            r, c, o, w = self.tz_ent[a]
            alpha = self.R[:, a] + self.g * np.bincount(r, weights=w * best[a, o, c], minlength=self.S)
            v = float(alpha @ b)
            if v > best_v:
                best_v, best_alpha, best_a = v, alpha, a
        if best_v > self.lower(b) + 1e-12:
            self.alphas = np.vstack([self.alphas, best_alpha])
            self.alpha_act = np.append(self.alpha_act, best_a)

    def explore(self, b: np.ndarray, eps: float, depth: int, max_depth: int, path: list) -> None:
        if depth >= max_depth or self.upper(b) - self.lower(b) <= eps * self.g ** (-depth):
            return
        P, NB = self.successors(b)
        qu, un = self.q_upper(b, P, NB)
        a = int(np.argmax(qu))
        ln = (self.alphas @ NB[a].T).max(0)
        excess = np.where(P[a] > 0, P[a] * (un[a] - ln - eps * self.g ** (-(depth + 1))), -np.inf)
        o = int(np.argmax(excess))
        if excess[o] > 0:
            self.explore(NB[a, o], eps, depth + 1, max_depth, path)
        self.backup(b, P, NB)
        path.append(b)

    def sweep(self, beliefs: list[np.ndarray]) -> None:
        """Point-based α-backups at the given beliefs, in order (PBVI-style value propagation
        over all collected beliefs, not just one trial); successor beliefs via T∘Z entries."""
        for b in beliefs:
            _, NB = self.successors(b)
            self._alpha_backup(b, NB)

    def prune(self, keep_at: np.ndarray) -> None:
        """Drop α-vectors that are best at none of the given beliefs (the bound stays valid)."""
        if len(self.alphas) < 200:
            return
        keep = np.union1d(np.unique(np.argmax(keep_at @ self.alphas.T, axis=1)), np.arange(self.A))
        self.alphas, self.alpha_act = self.alphas[keep], self.alpha_act[keep]


def solve_pomdp(T: np.ndarray, Z: np.ndarray, R: np.ndarray, gamma: float, b0: np.ndarray,
                time_limit: float = 10.0, epsilon: float = 1e-3, max_depth: int = 60,
                sweeps: int = 3, sweep_points: int = 400) -> PomdpSolution:
    """HSVI2 on a finite POMDP. T (A, S, S) = P(s'|s,a); Z (A, S, O) = P(o|s',a), or (S, O)
    shared by all actions; R (S, A); b0 (S,). Stops at gap <= ``epsilon`` or ``time_limit`` s."""
    T = np.asarray(T, float)
    Z = np.asarray(Z, float)
    if Z.ndim == 2:
        Z = np.broadcast_to(Z, (T.shape[0],) + Z.shape).copy()
    R, b0 = np.asarray(R, float), np.asarray(b0, float)
    validate_model(T, Z, R, gamma, b0)
    if gamma >= 1:
        raise DanError("the point-based solver needs a discount below 1")
    if time_limit <= 0:
        raise DanError(f"time_limit must be positive, got {time_limit}")
    t0 = time.perf_counter()
    sv = _Solver(T, Z, R, gamma)
    trials, seen = 0, []
    while time.perf_counter() - t0 < time_limit:
        if sv.upper(b0) - sv.lower(b0) <= epsilon:
            break
        path: list[np.ndarray] = []
        sv.explore(b0, epsilon, 0, max_depth, path)
        for _ in range(sweeps):
            for b in path:
                if time.perf_counter() - t0 >= time_limit:
                    break
                sv.backup(b, *sv.successors(b))
        seen.extend(path)
        trials += 1
        if trials % 10 == 0:
            # Lower-bound sweep over every belief collected so far, deepest (latest) first.
            uniq = {np.round(b, 12).tobytes(): b for b in seen}
            sv.sweep(list(uniq.values())[::-1][:sweep_points])
            sv.prune(np.array(seen[-400:] + [b0]))
    return PomdpSolution(lower_bound=sv.lower(b0), upper_bound=sv.upper(b0), alphas=sv.alphas,
                         alpha_actions=sv.alpha_act, solve_time=time.perf_counter() - t0, trials=trials,
                         backups=sv.backups)
