"""A generic point-based POMDP solver for finite POMDPs with stochastic, sparse T and Z (rows
B1/C1 run it on learned models; ``.pomdp`` files let us compare it with other solvers).

Method (named techniques, in the SARSOP / HSVI2 / PBVI family):
- **Belief tree with merged nodes** (SARSOP): beliefs reached from b0 are nodes, identical
  beliefs (rounded to 1e-10) are one node, so cycles such as Tiger's open -> b0 are closed.
  A node's successors τ(b, a, o) and their probabilities are computed once, sparse.
- **Sampling near the optimally reachable belief space** (HSVI2 trials, as SARSOP samples):
  trials descend from b0 taking the action greedy in the upper bound and the observation with
  the largest weighted excess gap over ε γ^-t, and back both bounds up on the way back. (ours)
  Adaptive precision: each trial's ε is ζ x the current gap at b0, so trials are as deep as
  the gap needs, ζ = max(``zeta`` (0.9), γ^``trial_horizon`` (30)): a node as uncertain as b0
  ends a trial within ~30 steps even at γ ~ 1 (ζ = 0.9 alone means ~105 at γ = 0.999);
  a trial that would re-enter a node on its own path stops there.
- **Lower bound**: α-vectors, started from the blind policies' values (iterated, then shifted to
  their level by MacQueen's bound, up or down), improved by
  point-based backups at the nodes (one α per backup, for the action that the node's cached
  successor values say is best); every few trials a **PBVI-style sweep** backs up every node
  of the tree, deepest first, which carries rewards back over long horizons (γ = 0.99).
- **Upper bound**: the **sawtooth** interpolation over the backed-up nodes, its corners the
  **fast informed bound (FIB)**, never looser than QMDP; evaluated exactly, but each point is
  first screened by its top state (ratio <= b(m)/p(m)) so few pairs are computed in full.
  (ours, LP-free) The rest of a belief, b - r b_j, is bounded by the FIB planes,
  max_a (b - r b_j).Q_a, instead of the corners, (b - r b_j).max_a Q_a: never looser, and
  tighter where a belief mixes states whose best actions differ.
  A node's bound starts at the FIB value of its own belief, max_a b·Q_FIB(·, a), not at the
  corners' interpolation Σ_s b(s) max_a Q_FIB(s, a) (the min of two valid bounds is one; the
  first is tighter wherever b mixes states whose best actions differ). At a one-state b0 the
  FIB is exact for one step, so only this lets backups a few steps deep pull the bound at b0
  below its FIB value.
- **Lazy upper Q** (ours): the successors' cached upper bounds only fall, so a stale Q(b, a) is
  an upper bound of the fresh one; a trial step or backup refreshes (sawtooth) the successors of
  the action of largest Q until the largest is fresh, usually one action of A: the argmax and
  max are exact, the other actions keep valid, looser values.
- **The sawtooth in C** (ours): ``sawtooth.c`` through ctypes (``dan.expert.native``; the numpy
  ``_sawtooth`` is the fallback and the reference, the same bounds): on small models a trial step
  would otherwise be mostly the overhead of many small numpy calls.
- **Incremental bounds**: α-vectors and sawtooth points are append-only logs; each node
  remembers how much of each log it has seen and folds in only what is new, batched over a
  node's successors with numpy, instead of recomputing each belief's bounds from scratch.
- **Policy-graph evaluation** (the evaluation step of Hansen's policy iteration, used by
  point-based policy iteration, PBPI): α-vectors point to older ones only, so the lower bound is
  a finite plan ending in a blind policy, which costs a lot when γ ~ 1 and the blind policies
  are poor. Each round re-points the root's controller to the α's best now at its beliefs'
  successors (cycles allowed), evaluates it (exactly by a linear solve when small, else by
  MacQueen-certified value iteration), backs up its beliefs and evaluates again; rounds share
  the trials' time and back off while they gain little.
- **α-vector pruning at collected beliefs** (as the solve goes and at the end): only the
  α-vectors that are best at some node of the tree are kept, with every α they continue with
  (so the kept set stays closed and its greedy policy is worth at least its bound).

Both bounds are valid at every moment (every α ever made is the value of a policy; every
sawtooth point is a backed-up upper bound), so an interrupted solve reports a correct bracket,
and the returned policy, executed with the exact filter, is worth at least the lower bound.
Time limits count wall seconds by default or process CPU seconds (``clock="cpu"``); numpy's
BLAS may use several threads, so compare single-threaded (OMP/OPENBLAS/MKL_NUM_THREADS=1).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Callable, Literal

import numpy as np

from dan.errors import DanError
from dan.expert.native import library as native_library
from dan.expert.pomdp_io import validate_model


@dataclass
class PomdpSolution:
    """Bounds at b0 and the lower-bound policy (α-vectors, each with its action)."""

    lower_bound: float
    upper_bound: float
    alphas: np.ndarray        # (K, S)
    alpha_actions: np.ndarray  # (K,)
    solve_time: float          # wall seconds
    trials: int
    backups: int
    cpu_time: float = float("nan")   # process CPU seconds (all threads)
    nodes: int = 0                   # belief-tree nodes
    # (n, 4) rows (wall s, cpu s, lower, upper) at b0, recorded as the solve went
    trace: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    time_limit: float = float("nan")  # the limit it ran under, in seconds of ``clock``
    clock: str = "wall"
    # the initial bounds: how far each got before the deadline ("upper": rmax / mdp / mdp
    # converged / fib / fib converged; iteration counts) and when the setup ended (wall_s, cpu_s)
    setup: dict = field(default_factory=dict)
    sweeps: int = 0                  # PBVI sweeps run (a sweep cut by the clock and resumed counts twice)
    graph_rounds: int = 0            # policy-graph rounds run (improve_graph) and their value iterations
    graph_iterations: int = 0

    def action(self, belief: np.ndarray) -> int:
        """The lower-bound policy's action at ``belief``."""
        return int(self.alpha_actions[np.argmax(self.alphas @ np.asarray(belief, float))])

    def value(self, belief: np.ndarray) -> float:
        return float(np.max(self.alphas @ np.asarray(belief, float)))

    def bounds_at(self, seconds: float, clock: Literal["wall", "cpu"] = "cpu") -> tuple[float, float]:
        """(lower, upper) at b0 as they stood after ``seconds`` of the solve (NaN before the first
        record); the trace is what the benchmark's 1 / 10 / 60 s columns read."""
        col = 0 if clock == "wall" else 1
        rows = self.trace[self.trace[:, col] <= seconds]
        return (float(rows[-1, 2]), float(rows[-1, 3])) if len(rows) else (float("nan"), float("nan"))


class _Grow:
    """An append-only float/int array with amortised doubling (rows of a fixed width)."""

    def __init__(self, width: int | None, dtype=float, fill=0):
        self.n, self.width, self.fill = 0, width, fill
        self.a = np.full((64,) if width is None else (64, width), fill, dtype)

    def add(self, row) -> int:
        if self.n == len(self.a):
            new = np.full((2 * len(self.a),) + self.a.shape[1:], self.fill, self.a.dtype)
            new[:self.n] = self.a
            self.a = new
        self.a[self.n] = row
        self.n += 1
        return self.n - 1

    def extend(self, rows) -> None:
        rows = np.asarray(rows, self.a.dtype)
        need = self.n + len(rows)
        if need > len(self.a):
            new = np.full((max(need, 2 * len(self.a)),) + self.a.shape[1:], self.fill, self.a.dtype)
            new[:self.n] = self.a[:self.n]
            self.a = new
        self.a[self.n:need] = rows
        self.n = need

    @property
    def v(self) -> np.ndarray:
        return self.a[:self.n]


class _BackOff:
    """Skip 1, 3, 7, ... occasions (at most ``cap``) after each step that gained too little, none
    after one that gained: for the solver's optional steps (sweeps, policy-graph rounds)."""

    def __init__(self, cap: int):
        self.cap, self.skip, self.wait = cap, 0, 0

    def due(self) -> bool:
        if self.wait > 0:
            self.wait -= 1
            return False
        return True

    def record(self, gained: bool) -> None:
        self.skip = 0 if gained else min(2 * self.skip + 1, self.cap)
        self.wait = self.skip


class _Node:
    __slots__ = ("id", "idx", "p", "Rb", "depth", "kids", "ka", "ko", "kP", "CB", "Uc", "cbase", "kst")

    def __init__(self, nid: int, idx: np.ndarray, p: np.ndarray, Rb: np.ndarray, depth: int):
        self.id, self.idx, self.p, self.Rb, self.depth = nid, idx, p, Rb, depth
        self.kids = None     # successor node ids (n,), their action ka, observation ko, probability kP
        self.ka = self.ko = self.kP = self.CB = self.Uc = self.cbase = self.kst = None


class PointBasedSolver:
    """The solver's state: the belief tree, both bounds' logs (α-vectors, sawtooth points) and
    the trial, sweep and backup steps on them. :func:`solve_pomdp` drives one; it is public for
    tests that check a step against its reference (e.g. the C sawtooth against numpy's)."""

    def __init__(self, T: np.ndarray, Z: np.ndarray, R: np.ndarray, gamma: float,
                 stop: Callable[[], bool] = lambda: False, tol: float = 1e-7, use_native: bool = True):
        self.A, self.S, _ = T.shape
        self.O = Z.shape[2]
        self.R, self.g = R, gamma
        A, S, O = self.A, self.S, self.O
        # T ∘ Z as CSR over rows (a, s): entries (s', o, T(s'|s,a) Z(o|s',a)), sorted by (row, o).
        rows, cols, obs, w, t_rows, t_cols, t_p = [], [], [], [], [], [], []
        for a in range(A):
            r, c = np.nonzero(T[a])
            p = T[a][r, c]
            t_rows.append(a * S + r)
            t_cols.append(c)
            t_p.append(p)
            zr, zo = np.nonzero(Z[a][c])
            rows.append(a * S + r[zr])
            cols.append(c[zr])
            obs.append(zo)
            w.append(p[zr] * Z[a][c[zr], zo])
        self.t_row, self.t_col, self.t_p = map(np.concatenate, (t_rows, t_cols, t_p))
        rows, cols, obs, w = map(np.concatenate, (rows, cols, obs, w))
        order = np.lexsort((obs, rows))
        self.e_row, self.e_col, self.e_obs, self.e_w = rows[order], cols[order], obs[order], w[order]
        self.indptr = np.concatenate(([0], np.cumsum(np.bincount(self.e_row, minlength=A * S))))
        # Per action slices of the entries (for α backups over every state).
        self.a_lo = self.indptr[np.arange(A) * S]
        self.a_hi = self.indptr[(np.arange(A) + 1) * S]
        # (row, o) groups of the entries, for the FIB backup: start of each group, its row.
        key = self.e_row * O + self.e_obs
        self.g_start = np.flatnonzero(np.concatenate(([True], key[1:] != key[:-1]))) if len(key) else np.zeros(0, np.int64)
        self.g_row = self.e_row[self.g_start]

        self.alphas = _Grow(S)
        self.alpha_act = _Grow(None, np.int64)
        self.alpha_succ = _Grow(O, np.int64)     # the α each observation continues with
        self.alpha_node = _Grow(None, np.int64, -1)   # the node it was backed up at (-1: none)
        # Initial bounds, anytime: each loop below stops when ``stop()`` says the setup's share of
        # the time limit is spent, and what it has then is a valid (looser) bound; see _blind, _fib.
        self.setup = {}
        for a in range(A):
            self.alphas.add(self._blind(a, stop, tol))
            self.alpha_act.add(a)
            self.alpha_succ.add(np.full(O, a))
            self.alpha_node.add(-1)
        self.corner = self._fib(stop, tol)
        self.lib = native_library() if use_native else None
        self._qup_c = np.ascontiguousarray(self.Qup)         # (S, A) for the C kernel
        self._col_of = np.full(self.S, -1, np.int64)         # its scratch: state -> column of Uc
        self._qup_ptr, self._col_ptr, self._ptr_of = self._qup_c.ctypes.data, self._col_of.ctypes.data, None
        self.alive_at = A                   # α count after the last compaction
        self._aT, self._aT_n = np.empty((S, 64)), 0     # the α log transposed (see _alphas_t)
        # Sawtooth points: dense beliefs, their corner value, their value; ulog = point ids changed.
        self.pts = _Grow(S)
        self.pbase = _Grow(None)
        self.pq = _Grow(self.A)              # each point's FIB plane values b_j . Q_FIB(., a)
        self.pval = _Grow(None)
        self.pnsup = _Grow(None, np.int64)
        self.pmax, self.pmaxv = _Grow(None, np.int64), _Grow(None)   # each point's top state, its mass
        self.ulog = _Grow(None, np.int64)
        # Per node: bounds, best α, how much of each log it has folded in, its point id.
        self.nL, self.nU = _Grow(None), _Grow(None)
        self.nLk = _Grow(None, np.int64)
        self.nlv, self.nuv = _Grow(None, np.int64), _Grow(None, np.int64)
        self.npt = _Grow(None, np.int64, -1)
        self.nodes: list[_Node] = []
        self.index: dict[bytes, int] = {}
        self.backups = 0
        self.sweep_order: list[int] = []
        self.sweep_pos = 0
        self.pg_nodes = np.zeros(0, np.int64)      # the beliefs of the root's controller (improve_graph)
        self.pg_rounds = self.pg_iterations = 0

    # --- initial bounds ----------------------------------------------------------------
    # Each operator H below (fixed-action, MDP and FIB backups) is monotone, a γ-contraction and
    # shifts with constants (H(v + c) = Hv + γc). Hence, for any v and d = Hv - v,
    #     Hv + γ min(d) / (1-γ)  <=  v*  <=  Hv + γ max(d) / (1-γ)        (MacQueen's bounds)
    # whatever v was: a loop may stop at any iteration (the deadline) and certify its iterate;
    # it stops early, too, once the bracket is narrower than ``tol``.
    def _tv(self, a: int, v: np.ndarray) -> np.ndarray:
        lo, hi = np.searchsorted(self.t_row, [a * self.S, (a + 1) * self.S])
        return np.bincount(self.t_row[lo:hi] - a * self.S, weights=self.t_p[lo:hi] * v[self.t_col[lo:hi]],
                           minlength=self.S)

    def _blind(self, a: int, stop: Callable[[], bool], tol: float) -> np.ndarray:
        """A valid α-vector for always taking a: the blind policy's value iterated from below, then
        shifted by MacQueen's lower bound, w = v + min(d) / (1-γ) with d = H_a v - v, up or down:
        H_a w - w = d - min(d) >= 0, so α <= R_a + γ T_a α holds exactly (what makes the greedy
        policy of an α set worth its bound). The shift up matters at γ ~ 1: the loop stops once d's
        span is small, which can be long before the iterate's level is (aloha.10: 126.7 at b0
        unshifted, 518.4 shifted, the blind policy's value)."""
        g, r = self.g, self.R[:, a]
        v = np.full(self.S, r.min() / (1 - g))
        for _ in range(100_000):
            nv = r + g * self._tv(a, v)
            d = nv - v
            v = nv
            if (d.max() - d.min()) * g / (1 - g) < tol or stop():
                break
        d = r + g * self._tv(a, v) - v
        return v + float(d.min()) / (1 - g)

    def _mdp_backup(self, V: np.ndarray) -> np.ndarray:
        tv = np.bincount(self.t_row, weights=self.t_p * V[self.t_col], minlength=self.A * self.S)
        return (self.R.T + self.g * tv.reshape(self.A, self.S)).max(0)

    def _fib_backup(self, Q: np.ndarray) -> np.ndarray:
        """Q(s,a) <- R(s,a) + γ Σ_o max_a' Σ_s' T(s'|s,a) Z(o|s',a) Q(s',a'), all (s, a) at once."""
        per = np.add.reduceat(self.e_w[:, None] * Q[self.e_col], self.g_start, axis=0) if len(self.g_start) else \
            np.zeros((0, self.A))
        back = np.bincount(self.g_row, weights=per.max(1), minlength=self.A * self.S).reshape(self.A, self.S)
        return self.R + self.g * back.T

    def _fib(self, stop: Callable[[], bool], tol: float, max_iter: int = 2000) -> np.ndarray:
        """Corner values of the sawtooth bound, anytime: R_max / (1-γ); then MDP value iteration
        (QMDP's bound) certified by MacQueen's upper bound; then FIB sweeps from it, each
        certified the same way and kept where it improves. Every stage's result is a valid upper
        bound, so the deadline may cut any of them; ``self.setup`` says how far it got."""
        g = self.g
        V, it, done = self._certified(self._mdp_backup, np.full(self.S, self.R.max() / (1 - g)), stop, tol, 100_000)
        stage = "mdp converged" if done else ("mdp" if it else "rmax")
        self.setup.update(mdp_iterations=it)
        Q = (self.R + g * np.bincount(self.t_row, weights=self.t_p * V[self.t_col],
                                      minlength=self.A * self.S).reshape(self.A, self.S).T)
        it = 0
        if done:
            Q, it, fib_done = self._certified(self._fib_backup, Q, stop, tol, max_iter)
            stage = "fib converged" if fib_done else ("fib" if it else stage)
        self.setup.update(fib_iterations=it, upper=stage)
        self.Qup = Q
        return Q.max(1)

    def _certified(self, backup: Callable[[np.ndarray], np.ndarray], X: np.ndarray, stop: Callable[[], bool],
                   tol: float, max_iter: int) -> tuple[np.ndarray, int, bool]:
        """Iterate an upper-bound ``backup`` from the upper bound ``X``, each iterate certified by
        MacQueen's bound (so it stays an upper bound wherever ``stop`` cuts it); returns (bound,
        iterations, converged to ``tol``)."""
        g, it = self.g, 0
        while it < max_iter and not stop():
            nX = backup(X)
            d = nX - X
            X = np.minimum(X, nX + g * d.max() / (1 - g))
            it += 1
            if (d.max() - d.min()) * g / (1 - g) < tol:
                return X, it, True
        return X, it, False

    # --- nodes -------------------------------------------------------------------------
    def node(self, idx: np.ndarray, p: np.ndarray, depth: int) -> int:
        key = idx.tobytes() + np.round(p, 10).tobytes()
        nid = self.index.get(key)
        if nid is not None:
            return nid
        nid = len(self.nodes)
        self.index[key] = nid
        self.nodes.append(_Node(nid, idx, p, p @ self.R[idx], depth))
        self.nL.add(-np.inf)
        self.nU.add(min(float(p @ self.corner[idx]), float((p @ self.Qup[idx]).max())))
        self.nLk.add(0)
        self.nlv.add(0)
        self.nuv.add(0)
        self.npt.add(-1)
        return nid

    def expand(self, nd: _Node) -> None:
        """Successors of a node: for every (a, o) of positive probability, the next belief."""
        S, O = self.S, self.O
        rows = (np.arange(self.A)[:, None] * S + nd.idx[None, :]).ravel()
        pw = np.tile(nd.p, self.A)
        lo, hi = self.indptr[rows], self.indptr[rows + 1]
        cnt = hi - lo
        pos = np.repeat(lo - np.concatenate(([0], np.cumsum(cnt)[:-1])), cnt) + np.arange(cnt.sum())
        a_e = np.repeat(rows // S, cnt)
        val = np.repeat(pw, cnt) * self.e_w[pos]
        key = (a_e * O + self.e_obs[pos]) * S + self.e_col[pos]
        # One sort of the entries' (a, o, s') keys; the rest from its runs (np.unique three times
        # was ~40 % of an expansion, ~half of the solve on MIT and Pentagon).
        order = np.argsort(key, kind="stable")
        ks = key[order]
        first = np.flatnonzero(np.concatenate(([True], ks[1:] != ks[:-1])))
        mass = np.add.reduceat(val[order], first)
        keep = mass > 0
        ukey, mass = ks[first][keep], mass[keep]
        ao, st = ukey // S, ukey % S
        seen = np.zeros(S, bool)
        seen[st] = True
        Uc = np.flatnonzero(seen)
        col = (np.cumsum(seen) - 1)[st]
        starts = np.flatnonzero(np.concatenate(([True], ao[1:] != ao[:-1])))
        uao = ao[starts]
        row = np.zeros(len(ao), np.int64)
        row[starts[1:]] = 1
        row = np.cumsum(row)
        P = np.add.reduceat(mass, starts)
        v = mass / P[row]                                  # the successors' beliefs, entry by entry
        CB = np.zeros((len(uao), len(Uc)))
        CB[row, col] = v
        # Children looked up (merged) or created in one batch: keys sliced from two byte strings
        # of all entries (states, values rounded once), the per-node arrays extended once (most
        # children of a node are new and never visited); a child's belief is a view of v.
        bst, bv = st.tobytes(), np.round(v, 10).tobytes()
        Rb = CB @ self.R[Uc]
        base = CB @ self.corner[Uc]
        # (FIB at the belief) max_a b.Q_a, never looser than the corners' interpolation b.max_a Q
        # and strictly tighter where b mixes states whose best actions differ.
        start = np.minimum(base, (CB @ self.Qup[Uc]).max(1))
        n = len(uao)
        kids = np.empty(n, np.int64)
        ends = np.append(starts[1:], len(ao)).tolist()
        new = []
        index, nodes, depth = self.index, self.nodes, nd.depth + 1
        for i, (a0, a1) in enumerate(zip(starts.tolist(), ends)):
            key = bst[8 * a0:8 * a1] + bv[8 * a0:8 * a1]
            nid = index.get(key)
            if nid is None:
                nid = len(nodes)
                index[key] = nid
                nodes.append(_Node(nid, st[a0:a1], v[a0:a1], Rb[i], depth))
                new.append(i)
            kids[i] = nid
        k = len(new)
        if k:
            self.nL.extend(np.full(k, -np.inf))
            self.nU.extend(start[new])
            for g in (self.nLk, self.nlv, self.nuv):
                g.extend(np.zeros(k, np.int64))
            self.npt.extend(np.full(k, -1))
        nd.kids, nd.ka, nd.ko, nd.kP, nd.CB, nd.Uc = kids, uao // O, uao % O, P, CB, Uc
        nd.cbase = base
        nd.kst = np.searchsorted(nd.ka, np.arange(self.A + 1))      # kids sorted by action: a's slice

    # --- incremental bounds ---------------------------------------------------------------
    def refresh(self, ids: np.ndarray, B: np.ndarray, Uc: np.ndarray, base: np.ndarray, upper: bool = True) -> None:
        """Fold the α-vectors and sawtooth points added since each node last looked into the
        bounds of nodes ``ids``, whose beliefs are the rows of B over the states Uc."""
        nA = self.alphas.n
        lv = self.nlv.a[ids]
        v0 = int(lv.min())
        if v0 < nA:
            vals = B @ self._alphas_t(nA)[Uc, v0:nA]
            k = vals.argmax(1)
            mx = vals[np.arange(len(ids)), k]
            better = mx > self.nL.a[ids]
            self.nL.a[ids[better]] = mx[better]
            self.nLk.a[ids[better]] = k[better] + v0
            self.nlv.a[ids] = nA
            if nA > max(1000, 3 * self.alive_at):
                self.compact()
        if upper:
            self.refresh_upper(ids, B, Uc, base)

    def _alphas_t(self, n: int) -> np.ndarray:
        """The α-vectors as columns (S, K), synced up to ``n``: a node's refresh reads the rows
        of its states, contiguous here, instead of a strided column gather of the (K, S) log
        (~25 % of the refresh's product and gather at MIT's sizes)."""
        if self._aT.shape[1] < n:
            new = np.empty((self.S, max(n, 2 * self._aT.shape[1])))
            new[:, :self._aT_n] = self._aT[:, :self._aT_n]
            self._aT = new
        if self._aT_n < n:
            self._aT[:, self._aT_n:n] = self.alphas.a[self._aT_n:n].T
            self._aT_n = n
        return self._aT

    def refresh_upper(self, ids: np.ndarray, B: np.ndarray, Uc: np.ndarray, base: np.ndarray) -> None:
        """The upper half of ``refresh``: the sawtooth points added or lowered since."""
        nlog = self.ulog.n
        u0 = int(self.nuv.a[ids].min())
        if u0 < nlog:
            pid = np.unique(self.ulog.a[u0:nlog])
            if self.lib is not None:
                best = self.nU.a[ids]                  # a copy; nU <= base always (nodes start at min(base, FIB))
                self._sawtooth_native(B, Uc, pid, best)
                self.nU.a[ids] = best
                self.nuv.a[ids] = nlog
                return
            col = np.searchsorted(Uc, self.pmax.a[pid])
            col = np.minimum(col, len(Uc) - 1)
            pid = pid[Uc[col] == self.pmax.a[pid]]               # a point's top state must be in Uc
            if len(pid):
                sub = self.pts.a[pid][:, Uc]
                pos = sub > 0
                inside = pos.sum(1) == self.pnsup.a[pid]          # ... and its whole support
                pid, sub, pos = pid[inside], sub[inside], pos[inside]
            if len(pid):
                self.nU.a[ids] = np.minimum(self.nU.a[ids], self._sawtooth(B, base, pid, sub, pos, Uc))
            self.nuv.a[ids] = nlog

    def _sawtooth_native(self, B: np.ndarray, Uc: np.ndarray, pid: np.ndarray, best: np.ndarray) -> None:
        """``_sawtooth`` in C (``sawtooth.c``; the same bound, without the numpy calls' overhead),
        the points' usability checks (top state and support inside Uc) included; lowers ``best``."""
        B = np.ascontiguousarray(B, float)
        Uc = np.ascontiguousarray(Uc, np.int64)
        logs = (self.pts.a, self.pval.a, self.pq.a, self.pmax.a, self.pmaxv.a, self.pnsup.a)
        if self._ptr_of is None or any(x is not y for x, y in zip(logs, self._ptr_of[0])):
            # the point logs' addresses, looked up again only when one has grown (~1 us each a call)
            self._ptr_of = (logs, [x.ctypes.data for x in logs])
        pts, pval, pq, pmax, pmaxv, pnsup = self._ptr_of[1]
        if self.lib.dan_sawtooth(len(B), len(Uc), len(pid), self.A, self.S, B.ctypes.data, Uc.ctypes.data,
                                 self._qup_ptr, pid.ctypes.data, pts, pval, pq, pmax, pmaxv, pnsup, self._col_ptr,
                                 best.ctypes.data):
            raise MemoryError("sawtooth kernel: out of memory")

    def _sawtooth(self, B, base, pid, sub, pos, Uc) -> np.ndarray:
        """The sawtooth bound over the FIB planes (ours; LP-free), for each row b of B: min over
        points j of r v_j + max_a (b - r b_j) . Q_FIB(., a), r = min_{s in supp b_j} b(s) / b_j(s).
        Why it holds: b = r b_j + (1 - r) b' with b' a belief, V* is convex, so V*(b) <= r v_j +
        (1 - r) V*(b'), and (1 - r) V*(b') <= max_a (1 - r) b' . Q_a (the FIB bound at b'). The
        classic sawtooth bounds (1 - r) V*(b') by the corners, (b - r b_j) . max_a Q_a, which is
        never lower (the max of a sum of nonnegative weights): this is never looser, and tighter
        where b and b_j mix states whose best FIB actions differ. Exact, but screened: since
        max_a (x_a - r y_a) >= max_a x_a - r max_a y_a, a pair is worth at least FIB(b) + r
        (v_j - FIB(b_j)), and r is at most b(m_j) / b_j(m_j) at b_j's top state m_j, so only
        pairs whose screened term could beat the best found are computed in full."""
        BQ = B @ self.Qup[Uc]                                            # (n, A): b . Q_a
        fib = BQ.max(1)
        pq, pv = self.pq.a[pid], self.pval.a[pid]
        coef = np.minimum(pv - pq.max(1), 0.0)                           # v_j - FIB(b_j) <= 0
        top = np.searchsorted(Uc, self.pmax.a[pid])
        r_ub = B[:, top] / self.pmaxv.a[pid][None, :]                    # (n, k)
        t_lb = fib[:, None] + coef[None, :] * r_ub
        # 1 / p(s) on the support; p(s) floored at 1e-300 so the reciprocal never overflows (an inf
        # there would make 0 x inf = NaN, which fmin skips, and overstate the ratio; the floor can
        # only understate it, which keeps the bound valid).
        inv = np.where(pos, 1.0 / np.maximum(np.where(pos, sub, 1.0), 1e-300), np.inf)       # (k, u)

        def exact(rows, cols):
            with np.errstate(invalid="ignore"):
                if cols.ndim == 2:
                    r = np.fmin.reduce(B[rows][:, None, :] * inv[cols], axis=-1)          # (n, m)
                    return r * pv[cols] + (BQ[rows][:, None, :] - r[..., None] * pq[cols]).max(-1)
                r = np.fmin.reduce(B[rows] * inv[cols], axis=-1)
                return r * pv[cols] + (BQ[rows] - r[:, None] * pq[cols]).max(-1)

        m = min(4, len(pid))
        first = np.argpartition(t_lb, m - 1, axis=1)[:, :m] if m < len(pid) else np.tile(np.arange(len(pid)), (len(B), 1))
        best = np.minimum(np.minimum(base, fib), exact(np.arange(len(B)), first).min(1))
        rows, cols = np.nonzero(t_lb < best[:, None] - 1e-12)
        if len(rows):
            vals = exact(rows, cols)
            np.minimum.at(best, rows, vals)
        return best

    def closure(self, seeds: np.ndarray) -> np.ndarray:
        """The α-vectors in ``seeds`` and every α they continue with, recursively (as a mask). A
        set closed this way keeps the lower bound the value of its greedy policy: each α is
        R_a + γ Σ_o T Z α_o with every α_o in the set."""
        keep = np.zeros(self.alphas.n, bool)
        keep[:self.A] = True
        front = np.unique(seeds)
        while len(front):
            keep[front] = True
            nxt = np.unique(self.alpha_succ.a[front])
            front = nxt[~keep[nxt]]
        return keep

    def compact(self) -> None:
        """α-vector pruning at collected beliefs: keep the α-vectors that are some node's best,
        closed under continuation (see ``closure``); every cached node bound stays achievable.
        Indices are remapped; each node's log position moves to the first survivor it has not seen."""
        n_nodes = len(self.nodes)
        keep = self.closure(self.nLk.a[:n_nodes])
        new_of = np.cumsum(keep) - 1
        seen = np.concatenate(([0], np.cumsum(keep)))          # survivors before each old index
        self.nLk.a[:n_nodes] = new_of[self.nLk.a[:n_nodes]]
        self.nlv.a[:n_nodes] = seen[self.nlv.a[:n_nodes]]
        kept = np.flatnonzero(keep)
        self.alphas.a[:len(kept)] = self.alphas.a[kept]
        self.alpha_act.a[:len(kept)] = self.alpha_act.a[kept]
        self.alpha_succ.a[:len(kept)] = new_of[self.alpha_succ.a[kept]]
        self.alpha_node.a[:len(kept)] = self.alpha_node.a[kept]
        self.alphas.n = self.alpha_act.n = self.alpha_succ.n = self.alpha_node.n = len(kept)
        self._aT_n = 0                                         # re-synced from the log on next use
        self.alive_at = len(kept)

    def refresh_kids(self, nd: _Node, upper: bool = True) -> None:
        self.refresh(nd.kids, nd.CB, nd.Uc, nd.cbase, upper)

    def refresh_self(self, nid: int, upper: bool = True) -> None:
        nd = self.nodes[nid]
        self.refresh(np.array([nid]), nd.p[None, :], nd.idx, np.array([float(nd.p @ self.corner[nd.idx])]), upper)

    def upper_q(self, nd: _Node) -> np.ndarray:
        """Upper Q(b, a) from the successors' bounds, exact at its argmax, lazily (ours): the
        successors' cached upper bounds only fall as points are added, so a stale Q is an upper
        bound of the fresh one; the action of largest Q has its successors refreshed, until the
        largest is fresh. The other actions keep valid, looser values. Typically one action of
        A is refreshed (MIT, Pentagon: one of 4), the sawtooth being most of a trial's cost."""
        if len(nd.kids) <= 64:
            # Few successors (network, shuttle: a handful): one refresh of all of them costs less
            # than the per-call overhead of refreshing action by action.
            self.refresh_upper(nd.kids, nd.CB, nd.Uc, nd.cbase)
            return nd.Rb + self.g * np.bincount(nd.ka, weights=nd.kP * self.nU.a[nd.kids], minlength=self.A)
        qu = nd.Rb + self.g * np.bincount(nd.ka, weights=nd.kP * self.nU.a[nd.kids], minlength=self.A)
        fresh = np.zeros(self.A, bool)
        fresh[nd.kst[1:] == nd.kst[:-1]] = True             # no successors: Q is R(b, a)
        while True:
            a = int(np.argmax(qu))
            if fresh[a]:
                return qu
            sl = slice(nd.kst[a], nd.kst[a + 1])
            self.refresh_upper(nd.kids[sl], nd.CB[sl], nd.Uc, nd.cbase[sl])
            qu[a] = nd.Rb[a] + self.g * float(nd.kP[sl] @ self.nU.a[nd.kids[sl]])
            fresh[a] = True

    def backup(self, nid: int, upper: bool = True) -> None:
        """HSVI2 backup of both bounds at a node (expanding it if needed); the lower one only
        with ``upper=False``."""
        nd = self.nodes[nid]
        if nd.kids is None:
            self.expand(nd)
        self.refresh_kids(nd, upper=False)
        self.refresh_self(nid, upper)
        ql = nd.Rb + self.g * np.bincount(nd.ka, weights=nd.kP * self.nL.a[nd.kids], minlength=self.A)
        self.backups += 1
        u = float(self.upper_q(nd).max()) if upper else np.inf
        if upper and u < self.nU.a[nid] - 1e-12:
            self.nU.a[nid] = u
            pt = int(self.npt.a[nid])
            if pt < 0:
                dense = np.zeros(self.S)
                dense[nd.idx] = nd.p
                pt = self.pts.add(dense)
                self.pbase.add(float(nd.p @ self.corner[nd.idx]))
                self.pq.add(nd.p @ self.Qup[nd.idx])
                self.pval.add(u)
                self.pnsup.add(len(nd.idx))
                top = int(np.argmax(nd.p))
                self.pmax.add(nd.idx[top])
                self.pmaxv.add(nd.p[top])
                self.npt.a[nid] = pt
            else:
                self.pval.a[pt] = u
            self.ulog.add(pt)
        a = int(np.argmax(ql))
        if ql[a] > self.nL.a[nid] + 1e-9 * max(1.0, abs(ql[a])):     # a real gain: fewer, closed α chains
            self.nL.a[nid] = self._alpha(nd, a)

    def _alpha(self, nd: _Node, a: int) -> float:
        """Point-based α backup at the node for action a: each observation's successor keeps its
        best α (impossible observations take the node's own best); appended, its value at b returned."""
        best = np.empty(self.O, np.int64)
        best.fill(int(self.nLk.a[nd.id]))
        sel = nd.ka == a
        best[nd.ko[sel]] = self.nLk.a[nd.kids[sel]]
        lo, hi = self.a_lo[a], self.a_hi[a]
        c, o, w = self.e_col[lo:hi], self.e_obs[lo:hi], self.e_w[lo:hi]
        r = self.e_row[lo:hi] - a * self.S
        alpha = self.R[:, a] + self.g * np.bincount(r, weights=w * self.alphas.a[best[o], c], minlength=self.S)
        k = self.alphas.add(alpha)
        self.alpha_act.add(a)
        self.alpha_succ.add(best)
        self.alpha_node.add(nd.id)
        self.nLk.a[nd.id] = k
        return float(alpha[nd.idx] @ nd.p)

    # --- policy-graph evaluation -----------------------------------------------------------
    def _tz_dense(self):
        """T∘Z per action as dense (O S, S) blocks, [a][o S + s', s] = T(s'|s,a) Z(o|s',a), when
        they fit in 8 M entries in all (else None: the sparse entries are used)."""
        if not hasattr(self, "_tzd"):
            A, S, O = self.A, self.S, self.O
            self._tzd = None
            if A * S * O * S <= 8_000_000:
                tz = np.zeros((A, O * S, S))
                a = self.e_row // S
                tz[a, self.e_obs * S + self.e_col, self.e_row % S] = self.e_w
                self._tzd = tz
        return self._tzd

    def evaluate_graph(self, root: int, limit: float, clock, max_size: int | None = None, tol: float = 1e-9,
                       max_iter: int = 100_000, exact_size: int = 800) -> bool:
        """Policy-graph evaluation (the evaluation step of Hansen's policy iteration, as PBPI does
        it on point-based α-vectors): the α-vectors form a finite-state controller (each has an
        action and, per observation, the α it continues with). Their pointers always go to older
        α's, so the controller is a finite plan that ends in a blind policy -- at γ = 0.999 that
        tail costs a lot. Here each α backed up at a node is re-pointed to the α that is best
        *now* at that node's successors (which may close cycles), the controller reachable from
        the root's best α (at most ``max_size`` of them; pointers leaving it stay fixed) is
        evaluated (exactly, by a linear solve, when it has at most ``exact_size`` unknowns; else by
        value iteration until the clock's ``limit``), and its value, certified by
        MacQueen's lower bound (so that each vector w satisfies w <= R + γ T Z w_next, what keeps
        the greedy policy worth its bound), is appended as new α-vectors. True if it helped at
        the root."""
        S, O = self.S, self.O
        if max_size is None:
            # (ours) ~2e8 multiply-adds per value iteration at most (MIT, Pentagon: ~170 α's; the
            # rounds cost more than they gained there with 2000), never more than 2000 α's.
            max_size = int(min(2000, max(50, 2e8 // (O * S * S))))
        k0 = int(self.nLk.a[root])
        pos = {k0: 0}
        members, succ = [k0], []
        i = 0
        while i < len(members):
            k = members[i]
            i += 1
            nxt = self.alpha_succ.a[k].copy()
            nid = int(self.alpha_node.a[k])
            if nid >= 0 and self.nodes[nid].kids is not None:
                nd = self.nodes[nid]
                sel = nd.ka == self.alpha_act.a[k]
                nxt[nd.ko[sel]] = self.nLk.a[nd.kids[sel]]
            row = np.empty(O, np.int64)
            for o in range(O):
                j = int(nxt[o])
                p = pos.get(j)
                if p is None and len(members) < max_size:
                    p = pos[j] = len(members)
                    members.append(j)
                row[o] = p if p is not None else -1 - j          # < 0: a fixed α outside
            succ.append(row)
        K = len(members)
        members = np.array(members)
        nodes = self.alpha_node.a[members]
        self.pg_nodes = nodes[nodes >= 0][::-1]     # for the improvement step, leaves first
        succ = np.array(succ)
        outside = np.unique(-1 - succ[succ < 0])
        V = np.concatenate([self.alphas.a[members], self.alphas.a[outside]])
        ref = np.where(succ >= 0, succ, K + np.searchsorted(outside, -1 - succ))
        act = self.alpha_act.a[members]
        groups = [(a, np.flatnonzero(act == a)) for a in np.unique(act)]
        dense = self._tz_dense()

        def H(v):
            out = np.empty((K, S))
            for a, rows in groups:
                if dense is not None:                          # BLAS: (k_a, O S) @ (O S, S)
                    out[rows] = self.R[:, a] + self.g * (v[ref[rows]].reshape(len(rows), O * S) @ dense[a])
                    continue
                lo, hi = self.a_lo[a], self.a_hi[a]
                c, o, w = self.e_col[lo:hi], self.e_obs[lo:hi], self.e_w[lo:hi]
                starts = self.indptr[a * S:(a + 1) * S] - lo
                out[rows] = self.R[:, a] + self.g * np.add.reduceat(v[ref[rows][:, o], c] * w, starts, axis=1)
            return out

        if clock() >= limit:
            return False
        it = 0
        if K * S <= exact_size:
            # Exact policy evaluation (Hansen's): solve V = R + γ (T∘Z) V_next for the members,
            # the outside vectors fixed. Value iteration cannot replace it at γ ~ 1: components
            # the controller's value lies below (states its beliefs never hold) fall by only
            # (1-γ) per iteration, and MacQueen's shift by their fall costs the whole gain.
            n = K * S
            M = np.zeros((n, n))
            rhs = self.R[:, act].T.copy()
            for a, rows in groups:
                lo, hi = self.a_lo[a], self.a_hi[a]
                r, c, o, w = self.e_row[lo:hi] - a * S, self.e_col[lo:hi], self.e_obs[lo:hi], self.e_w[lo:hi]
                j = ref[rows][:, o]                                    # (k_a, entries)
                inner = j < K
                kk = np.broadcast_to(rows[:, None], j.shape)
                rr, cc = np.broadcast_to(r, j.shape), np.broadcast_to(c, j.shape)
                ww = np.broadcast_to(w, j.shape)
                np.add.at(M, (kk[inner] * S + rr[inner], j[inner] * S + cc[inner]), self.g * ww[inner])
                np.add.at(rhs, (kk[~inner], rr[~inner]), self.g * ww[~inner] * V[j[~inner], cc[~inner]])
            V[:K] = np.linalg.solve(np.eye(n) - M, rhs.ravel()).reshape(K, S)
            it = 1
        # Value iteration on the controller from its current vectors (warm: the vectors of an
        # earlier evaluation are the next one's start), until the clock's limit or converged.
        hv = H(V)
        while K * S > exact_size and clock() < limit and it < max_iter:
            d = hv - V[:K]
            V[:K] = hv
            hv = H(V)
            it += 1
            if (d.max() - d.min()) * self.g / (1 - self.g) < tol:
                break
        d = hv - V[:K]
        w = hv + self.g * min(float(d.min()), 0.0) / (1 - self.g)
        rb = self.nodes[root]
        before = float(self.nL.a[root])
        if float(w[0][rb.idx] @ rb.p) <= before + 1e-9 * max(1.0, abs(before)):
            return False
        base = self.alphas.n
        new_ref = np.where(succ >= 0, base + succ, -1 - succ)
        self.alphas.extend(w)
        self.alpha_act.extend(act)
        self.alpha_succ.extend(new_ref)
        self.alpha_node.extend(self.alpha_node.a[members])
        self.pg_iterations += it
        return True

    def improve_graph(self, root: int, limit: float, clock, max_iter: int) -> None:
        """One round of point-based policy iteration on the root's controller: evaluate it, back
        up (lower bound) the beliefs its α-vectors were made at, leaves first, with the
        evaluated vectors in the set, and evaluate the improved controller again."""
        self.pg_rounds += 1
        self.evaluate_graph(root, limit, clock, max_iter=max_iter)
        for nid in self.pg_nodes:
            if clock() >= limit:
                break
            self.backup(int(nid), upper=False)
        self.refresh_self(root, upper=False)
        self.evaluate_graph(root, limit, clock, max_iter=max_iter)
        self.refresh_self(root, upper=False)

    # --- search ------------------------------------------------------------------------
    def trial(self, root: int, eps: float, max_depth: int, limit: float = np.inf, clock=lambda: 0.0) -> None:
        """One HSVI2 trial from the root: upper-bound-greedy action, the observation of largest
        weighted excess gap over eps * γ^-t, among the successors not already on its path (merged
        beliefs make cycles); both bounds backed up on the way back. At the
        clock's ``limit`` it stops descending and backing up (what was backed up stays valid)."""
        path, on_path = [], set()
        nid, t = root, 0
        while t < max_depth and nid not in on_path and clock() < limit:
            nd = self.nodes[nid]
            if nd.kids is None:
                self.expand(nd)
            if self.nU.a[nid] - self.nL.a[nid] <= eps * self.g ** (-t):
                break
            path.append(nid)
            on_path.add(nid)
            a = int(np.argmax(self.upper_q(nd)))
            sel = slice(nd.kst[a], nd.kst[a + 1])
            self.refresh(nd.kids[sel], nd.CB[sel], nd.Uc, nd.cbase[sel], upper=False)
            kids = nd.kids[sel]
            excess = nd.kP[sel] * (self.nU.a[kids] - self.nL.a[kids] - eps * self.g ** (-(t + 1)))
            # (ours) Never the way back onto the path (a self-loop or cycle of merged beliefs):
            # those nodes are backed up on the way back anyway, and always re-entering them
            # starved their other successors (e.g. aloha.10 stalled at its blind bound).
            excess[np.isin(kids, path)] = -np.inf
            j = int(np.argmax(excess))
            if excess[j] <= 0:
                break
            nid, t = int(kids[j]), t + 1
        for nid in reversed(path):
            if clock() >= limit:
                return
            self.backup(nid)

    def sweep(self, limit: float, clock) -> bool:
        """PBVI-style lower-bound backups of every expanded node, deepest first, until the clock
        reaches ``limit``; a sweep cut short resumes where it stopped (so shallow nodes get their
        turn). True when a whole pass is done."""
        if not self.sweep_order:
            self.sweep_order = [nd.id for nd in sorted((nd for nd in self.nodes if nd.kids is not None),
                                                        key=lambda nd: -nd.depth)]
            self.sweep_pos = 0
        while self.sweep_pos < len(self.sweep_order):
            if clock() >= limit:
                return False
            self.backup(self.sweep_order[self.sweep_pos], upper=False)
            self.sweep_pos += 1
        self.sweep_order = []
        return True

    def policy(self, b0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The returned policy: the α-vectors best at some node or at b0, closed under continuation."""
        k0 = int(np.argmax(self.alphas.v @ b0))
        keep = self.closure(np.append(self.nLk.a[:len(self.nodes)], k0))
        return self.alphas.v[keep].copy(), self.alpha_act.v[keep].copy()


@dataclass(frozen=True)
class SolverOptions:
    """How :func:`solve_pomdp` spends its budget (each field as its docstring describes)."""

    time_limit: float = 10.0                     # seconds of ``clock`` for the whole call
    epsilon: float = 1e-3                        # stop at this gap at b0
    max_depth: int = 40                          # (ours) cap on a trial's depth
    clock: Literal["wall", "cpu"] = "wall"
    max_trials: int | None = None                # a budget independent of machine speed
    sweep_every: int = 25                        # a PBVI sweep every this many trials
    zeta: float = 0.9                            # each trial's aimed gap shrink
    trial_horizon: int = 30
    max_nodes: int = 300_000                     # the belief tree's size cap (memory)
    setup_share: float = 0.5                     # share of the time limit the initial bounds may take
    sweep_seconds: float = 0.5                   # under a time limit, a sweep at least this often
    graph: bool | None = None                    # policy-graph rounds; None: where 1 / (1 - γ) > 200
    graph_iterations: int = 50
    native: bool = True                          # the C sawtooth kernel where it loads
    deep_every: int = 32                         # every this many trials aims deeper (0: never)
    deep_zeta: float = 0.5


def solve_pomdp(T: np.ndarray, Z: np.ndarray, R: np.ndarray, gamma: float, b0: np.ndarray,
                options: SolverOptions | None = None, **fields) -> PomdpSolution:
    """Point-based solve of a finite POMDP (belief tree, HSVI2 trials and backups, PBVI sweeps,
    sawtooth/FIB upper bound; see the module doc). T (A, S, S) = P(s'|s,a); Z (A, S, O) = P(o|s',a), or (S, O)
    shared by all actions; R (S, A); b0 (S,). Stops at gap <= ``epsilon`` at b0, after
    ``time_limit`` seconds of ``clock`` ("wall" or process "cpu" time) or after ``max_trials``
    trials (a budget that makes the result independent of machine speed), or once the belief
    tree holds ``max_nodes`` nodes (memory: a node keeps its sparse belief, an expanded one its
    successors'; dense beliefs of noisy learned models cost up to ~S x 16 bytes each). Every
    ``sweep_every`` trials (and, under a time limit, every ``sweep_seconds`` of trials) a PBVI
    sweep backs up all nodes.

    The time limit bounds the whole call, checks and setup included: the initial bounds
    (blind-policy α-vectors, the MDP and FIB upper bounds) stop after ``setup_share`` of it
    with what they have (valid, looser bounds; ``solution.setup`` says how far they got), and a
    trial or sweep in progress at the limit finishes its current backup only.
    Each trial aims to shrink the gap at b0 by a factor ζ = max(``zeta``, γ^``trial_horizon``).
    ``graph`` turns the policy-graph rounds on (each after a sweep; ``graph_iterations`` value
    iterations per evaluation under ``max_trials``, else the time the trials took); by default
    (None) they run where the horizon 1 / (1 - γ) exceeds 200 steps (aloha.10, γ = 0.999);
    elsewhere they cost more trials than they gained (MIT, Pentagon at γ = 0.99: 0.804 / 0.667
    with them at 10 s of CPU, 0.832 / 0.689 without, trials then up to 200 deep).
    ``deep_every`` (32; 0 turns it off) makes every ``deep_every``-th trial aim at ζ = ``deep_zeta``:
    at 60 s of CPU it lowers Tiger-Grid's upper bound from 2.532 to 2.512 and Hallway2's from 0.848
    to 0.843, and costs network's upper bound ~1 at 1 s (benchmarks/README.md).
    ``max_depth`` (40; ours) caps a trial: at γ = 0.99 trials ran ~50-90 steps deep on MIT and
    Pentagon, expanding ~100 successors a step, and the sweeps carry values back over the tree
    anyway (10 s of CPU: MIT 0.847, Pentagon 0.747 with the cap, 0.811, 0.669 without).

    The settings are a :class:`SolverOptions` (``options``), each field also accepted by name
    (``time_limit=5.0``), a name given winning over ``options``."""
    try:
        o = dataclasses.replace(options or SolverOptions(), **fields)
    except TypeError:
        unknown = sorted(set(fields) - {f.name for f in dataclasses.fields(SolverOptions)})
        raise DanError(f"unknown solver option(s) {', '.join(unknown)}") from None
    time_limit, epsilon, max_depth, clock, max_trials = o.time_limit, o.epsilon, o.max_depth, o.clock, o.max_trials
    sweep_every, zeta, trial_horizon, max_nodes, setup_share = (o.sweep_every, o.zeta, o.trial_horizon, o.max_nodes,
                                                                o.setup_share)
    sweep_seconds, graph, graph_iterations, native = o.sweep_seconds, o.graph, o.graph_iterations, o.native
    deep_every, deep_zeta = o.deep_every, o.deep_zeta
    w0, c0 = time.perf_counter(), time.process_time()
    now = (lambda: time.perf_counter() - w0) if clock == "wall" else (lambda: time.process_time() - c0)
    if clock not in ("wall", "cpu"):
        raise DanError(f"clock must be wall or cpu, got {clock!r}")
    if not time_limit > 0:
        raise DanError(f"time_limit must be positive, got {time_limit}")
    if not 0 < setup_share <= 1:
        raise DanError(f"setup_share must be in (0, 1], got {setup_share}")
    if max_trials is not None and max_trials < 0:
        raise DanError(f"max_trials must be >= 0, got {max_trials}")
    T = np.asarray(T, float)
    Z = np.asarray(Z, float)
    if Z.ndim == 2:
        Z = np.broadcast_to(Z, (T.shape[0],) + Z.shape)
    R, b0 = np.asarray(R, float), np.asarray(b0, float)
    validate_model(T, Z, R, gamma, b0)
    if gamma >= 1:
        raise DanError("the point-based solver needs a discount below 1")
    if graph is None:
        graph = 1.0 / (1.0 - gamma) > 200
    setup_end = setup_share * time_limit
    sv = PointBasedSolver(T, Z, R, gamma, stop=lambda: now() >= setup_end, use_native=native)
    idx = np.flatnonzero(b0 > 0)
    p = b0[idx] / b0[idx].sum()
    root = sv.node(idx, p, 0)
    sv.refresh_self(root)
    trace = []

    def record() -> None:
        trace.append((time.perf_counter() - w0, time.process_time() - c0, sv.nL.a[root], sv.nU.a[root]))

    record()
    setup = dict(sv.setup, wall_s=trace[0][0], cpu_s=trace[0][1])
    trials, trial_time = 0, 0.0
    graph_backoff, sweep_backoff, sweeps = _BackOff(31), _BackOff(15), 0
    pass_low = sv.nL.a[root]
    # Adaptive precision (ours): each trial aims to shrink the gap at b0 by (1 - zeta); at
    # γ ~ 1 by less, so that it ends within ~trial_horizon steps where the gap stays as wide
    # as at b0 (aloha.10 at 5 s of CPU: 535.2 / 545.4 with ζ = 0.97, 534.6 / 545.9 with 0.9).
    zeta = max(zeta, gamma ** trial_horizon)
    while now() < time_limit and (max_trials is None or trials < max_trials) and len(sv.nodes) < max_nodes:
        if sv.nU.a[root] - sv.nL.a[root] <= epsilon:
            break
        t0 = now()
        # (ours) Every ``deep_every``-th trial aims deeper (ζ = ``deep_zeta``):
        # the short trials leave the bounds of beliefs far from b0 where they are, where
        # Tiger-Grid's and Hallway2's upper bounds stall; it costs network's upper bound.
        z = deep_zeta if deep_every and trials % deep_every == deep_every - 1 else zeta
        sv.trial(root, max(epsilon, z * (sv.nU.a[root] - sv.nL.a[root])), max_depth,
                 time_limit if max_trials is None else np.inf, now)
        trial_time += now() - t0
        trials += 1
        if trials % sweep_every == 0 or (max_trials is None and trial_time >= sweep_seconds):
            # (ours) Sweeps get at most the time the trials since the last one took, so on a
            # large tree they never starve the trials (a cut sweep resumes next time); under a
            # time limit they also come every ``sweep_seconds`` of trials (long trials, γ ~ 1).
            if sweep_backoff.due():
                # (ours) Sweeps back off (1, 3, 7, 15 occasions skipped) while the bound at b0 rose
                # by under 0.01 % of the gap since the last whole pass: where the lower bound has
                # converged (network) they only took time from the trials that lower the upper one.
                if max_trials is None:
                    done = sv.sweep(min(time_limit, now() + trial_time), now)
                else:
                    while not sv.sweep(np.inf, now):
                        pass
                    done = True
                sweeps += 1
                if done:
                    sv.refresh_self(root, upper=False)
                    low = sv.nL.a[root]
                    sweep_backoff.record(low - pass_low >= 1e-4 * (sv.nU.a[root] - low))
                    pass_low = low
            if graph and graph_backoff.due():
                # (ours) Policy-graph rounds get the trials' time too, and back off (1, 3, 7, ...
                # rounds skipped) while they raise the bound at b0 by under 2 % of the gap.
                before, gap = sv.nL.a[root], sv.nU.a[root] - sv.nL.a[root]
                lim, clk, cap = (min(time_limit, now() + trial_time), now, 100_000) if max_trials is None else \
                    (np.inf, lambda: 0.0, graph_iterations)
                sv.improve_graph(root, lim, clk, cap)
                graph_backoff.record(sv.nL.a[root] - before >= 0.02 * gap)
            sv.refresh_self(root)
            trial_time = 0.0
        if trace[-1][0] + 0.05 <= time.perf_counter() - w0:
            record()
    sv.refresh_self(root)
    alphas, acts = sv.policy(b0)
    lower = float(np.max(alphas @ b0))
    upper = float(sv.nU.a[root])
    trace.append((time.perf_counter() - w0, time.process_time() - c0, lower, upper))
    return PomdpSolution(lower_bound=lower, upper_bound=upper, alphas=alphas, alpha_actions=acts,
                         solve_time=time.perf_counter() - w0, trials=trials, backups=sv.backups,
                         cpu_time=time.process_time() - c0, nodes=len(sv.nodes), trace=np.array(trace),
                         time_limit=float(time_limit), clock=clock, setup=setup,
                         graph_rounds=sv.pg_rounds, graph_iterations=sv.pg_iterations, sweeps=sweeps)
