"""A generic point-based POMDP solver for finite POMDPs with stochastic T and Z (rows B1/C1 run
it on learned models; ``.pomdp`` files let us compare it with other solvers).

Method: HSVI2 (Smith & Simmons 2005), the heuristic-search member of the PBVI/SARSOP family.
The lower bound is a set of α-vectors (max_i α_i · b), started from the blind policy's value
and improved by point-based backups; the upper bound is the sawtooth interpolation over belief
points, its corners started from the fast informed bound (FIB, tighter than QMDP). Trials
descend from b0 greedily in the upper bound, towards the observation with the largest weighted
excess gap, and back up both bounds on the way up; the search stops when the gap at b0 is below
``epsilon`` or time runs out. Both bounds are valid at every moment, so an interrupted solve
still reports a correct bracket.
"""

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
    def __init__(self, T, Z, R, gamma):
        self.T, self.Z, self.R, self.g = T, Z, R, gamma
        self.A, self.S, _ = T.shape
        self.O = Z.shape[2]
        # TZ[a, s, s', o] is too big in general: keep T and Z apart, products on demand.
        self.TZt = [[T[a] * Z[a][:, o][None, :] for o in range(self.O)] for a in range(self.A)] \
            if self.A * self.O * self.S * self.S <= 3e7 else None
        # Lower bound: the best blind (always-a) policy, as one constant-free vector per action.
        self.alphas = np.array([self._blind(a) for a in range(self.A)])
        self.alpha_act = np.arange(self.A)
        self.corner = self._fib()
        self.pts, self.pvals = np.zeros((0, self.S)), np.zeros(0)
        self.pidx: dict[bytes, int] = {}

    def _tz(self, a: int, o: int) -> np.ndarray:
        return self.TZt[a][o] if self.TZt is not None else self.T[a] * self.Z[a][:, o][None, :]

    def _blind(self, a: int) -> np.ndarray:
        # alpha = R[:, a] + γ T_a alpha, solved by iteration (a contraction); start from the worst
        lo = self.R[:, a].min() / (1 - self.g) if self.g < 1 else self.R[:, a].min() * 1e4
        v = np.full(self.S, lo)
        for _ in range(10_000):
            nv = self.R[:, a] + self.g * self.T[a] @ v
            if np.abs(nv - v).max() < 1e-10:
                break
            v = nv
        return np.minimum(v, self.R[:, a] + self.g * self.T[a] @ v)

    def _fib(self) -> np.ndarray:
        # FIB: Q(s,a) = R(s,a) + γ sum_o max_a' sum_s' T(s'|s,a) Z(o|s',a) Q(s',a')
        hi = self.R.max() / (1 - self.g) if self.g < 1 else self.R.max() * 1e4
        Q = np.full((self.S, self.A), hi)
        for _ in range(5000):
            nq = np.empty_like(Q)
            for a in range(self.A):
                acc = self.R[:, a].copy()
                for o in range(self.O):
                    acc += self.g * (self._tz(a, o) @ Q).max(1)
                nq[:, a] = acc
            if np.abs(nq - Q).max() < 1e-9:
                Q = nq
                break
            Q = nq
        return Q.max(1)

    # --- bounds ------------------------------------------------------------------------
    def lower(self, b: np.ndarray) -> float:
        return float((self.alphas @ b).max())

    def upper(self, b: np.ndarray) -> float:
        base = float(self.corner @ b)
        if not len(self.pts):
            return base
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            ratio = np.where(self.pts > 0, b[None, :] / self.pts, np.inf).min(1)
        return min(base, float((base + (self.pvals - self.pts @ self.corner) * ratio).min()))

    def successors(self, b: np.ndarray):
        """For each action: observation probabilities (O,) and next beliefs (O, S)."""
        out = []
        for a in range(self.A):
            pred = b @ self.T[a]
            joint = pred[None, :] * self.Z[a].T            # (O, S)
            p = joint.sum(1)
            nb = np.where(p[:, None] > 0, joint / np.maximum(p[:, None], 1e-300), 0.0)
            out.append((p, nb))
        return out

    def backup(self, b: np.ndarray, succ) -> None:
        # Upper: Bellman backup of the sawtooth value at b.
        qu = [float(self.R[:, a] @ b) + self.g * sum(p[o] * self.upper(nb[o]) for o in range(self.O) if p[o] > 0)
              for a, (p, nb) in enumerate(succ)]
        u = max(qu)
        if u < self.upper(b) - 1e-12:
            key = np.round(b, 12).tobytes()
            row = self.pidx.get(key)
            if row is None:
                self.pidx[key] = len(self.pts)
                self.pts = np.vstack([self.pts, b])
                self.pvals = np.append(self.pvals, u)
            else:
                self.pvals[row] = min(self.pvals[row], u)
        # Lower: point-based α-vector backup at b.
        best, best_v, best_a = None, -np.inf, 0
        for a, (p, nb) in enumerate(succ):
            alpha = self.R[:, a].copy()
            for o in range(self.O):
                if p[o] <= 0:
                    continue
                k = int(np.argmax(self.alphas @ nb[o]))
                alpha += self.g * self._tz(a, o) @ self.alphas[k]
            v = float(alpha @ b)
            if v > best_v:
                best, best_v, best_a = alpha, v, a
        if best_v > self.lower(b) + 1e-12:
            self.alphas = np.vstack([self.alphas, best])
            self.alpha_act = np.append(self.alpha_act, best_a)

    def explore(self, b: np.ndarray, eps: float, depth: int, max_depth: int) -> None:
        if depth >= max_depth or self.upper(b) - self.lower(b) <= eps * self.g ** (-depth):
            return
        succ = self.successors(b)
        qu = [float(self.R[:, a] @ b) + self.g * sum(p[o] * self.upper(nb[o]) for o in range(self.O) if p[o] > 0)
              for a, (p, nb) in enumerate(succ)]
        a = int(np.argmax(qu))
        p, nb = succ[a]
        thresh = eps * self.g ** (-(depth + 1))
        excess = [p[o] * (self.upper(nb[o]) - self.lower(nb[o]) - thresh) if p[o] > 0 else -np.inf
                  for o in range(self.O)]
        o = int(np.argmax(excess))
        if excess[o] > 0:
            self.explore(nb[o], eps, depth + 1, max_depth)
        self.backup(b, self.successors(b))
        self.backups += 1
        self.path.append(b)

    def prune(self) -> None:
        """Drop α-vectors that are not the best at any stored belief point (b0 kept via pts)."""
        if len(self.alphas) < 50 or not len(self.pts):
            return
        keep = np.unique(np.argmax(self.pts @ self.alphas.T, axis=1))
        keep = np.union1d(keep, np.arange(self.A))
        self.alphas, self.alpha_act = self.alphas[keep], self.alpha_act[keep]


def solve_pomdp(T: np.ndarray, Z: np.ndarray, R: np.ndarray, gamma: float, b0: np.ndarray,
                time_limit: float = 10.0, epsilon: float = 1e-3, max_depth: int = 60,
                sweeps: int = 3) -> PomdpSolution:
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
    sv.backups, trials = 0, 0
    while time.perf_counter() - t0 < time_limit:
        if sv.upper(b0) - sv.lower(b0) <= epsilon:
            break
        sv.path = []
        sv.explore(b0, epsilon, 0, max_depth)
        # Re-back-up the trial's beliefs, deepest first, a few times: values flow around the
        # cycles a trial went through (e.g. Tiger's open -> uniform belief) in one trial.
        for _ in range(sweeps):
            for b in sv.path:
                sv.backup(b, sv.successors(b))
                sv.backups += 1
        trials += 1
        if trials % 20 == 0:
            sv.prune()
    return PomdpSolution(lower_bound=sv.lower(b0), upper_bound=sv.upper(b0), alphas=sv.alphas,
                         alpha_actions=sv.alpha_act, solve_time=time.perf_counter() - t0, trials=trials,
                         backups=sv.backups)
