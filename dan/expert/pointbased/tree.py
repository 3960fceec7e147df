"""The point-based solver's state: the belief tree and both bounds on it.

- **Belief tree with merged nodes** (SARSOP): beliefs reached from b0 are nodes, identical
  beliefs (rounded to 1e-10) are one node, so cycles such as Tiger's open -> b0 are closed.
  A node's successors τ(b, a, o) and their probabilities are computed once, sparse.
- **Lower bound**: an append-only log of α-vectors, each with its action, the α each
  observation continues with and the node it was backed up at; a point-based backup at a node
  appends one. Pruned at the collected beliefs (:meth:`PointBasedSolver.compact`).
- **Upper bound**: each node's bound, lowered by backups, whose backed-up beliefs become the
  sawtooth's points (``dan.expert.pointbased.sawtooth``).
- **Incremental bounds**: each node remembers how much of each log it has seen and folds in
  only what is new (:meth:`PointBasedSolver.refresh`), batched over a node's successors.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from dan.expert.native import library as native_library
from dan.expert.pointbased.bounds import blind_alpha, fib_upper
from dan.expert.pointbased.logs import Grow
from dan.expert.pointbased.model import SparseModel
from dan.expert.pointbased.sawtooth import Sawtooth


class Node:
    __slots__ = ("id", "idx", "p", "Rb", "depth", "kids", "ka", "ko", "kP", "CB", "Uc", "cbase", "kst")

    def __init__(self, nid: int, idx: np.ndarray, p: np.ndarray, Rb: np.ndarray, depth: int):
        self.id, self.idx, self.p, self.Rb, self.depth = nid, idx, p, Rb, depth
        self.kids = None     # successor node ids (n,), their action ka, observation ko, probability kP
        self.ka = self.ko = self.kP = self.CB = self.Uc = self.cbase = self.kst = None


class PointBasedSolver:
    """The belief tree, both bounds' logs (α-vectors, sawtooth points) and the backup steps on
    them. :func:`~dan.expert.pointbased.solve_pomdp` drives one; it is public for tests that check
    a step against its reference (e.g. the C sawtooth against numpy's)."""

    def __init__(self, T: np.ndarray, Z: np.ndarray, R: np.ndarray, gamma: float,
                 stop: Callable[[], bool] = lambda: False, tol: float = 1e-7, use_native: bool = True):
        self.m = m = SparseModel(T, Z, R, gamma)
        self.A, self.S, self.O, self.R, self.g = m.A, m.S, m.O, m.R, m.g
        A, S, O = self.A, self.S, self.O
        self.alphas = Grow(S)
        self.alpha_act = Grow(None, np.int64)
        self.alpha_succ = Grow(O, np.int64)     # the α each observation continues with
        self.alpha_node = Grow(None, np.int64, -1)   # the node it was backed up at (-1: none)
        # Initial bounds, anytime: each loop stops when ``stop()`` says the setup's share of the
        # time limit is spent, and what it has then is a valid (looser) bound (``bounds``).
        self.setup = {}
        for a in range(A):
            self.alphas.add(blind_alpha(m, a, stop, tol))
            self.alpha_act.add(a)
            self.alpha_succ.add(np.full(O, a))
            self.alpha_node.add(-1)
        self.Qup = fib_upper(m, stop, tol, self.setup)
        self.corner = self.Qup.max(1)
        self.saw = Sawtooth(self.Qup, native_library() if use_native else None)
        self.alive_at = A                   # α count after the last compaction
        self._aT, self._aT_n = np.empty((S, 64)), 0     # the α log transposed (see _alphas_t)
        # Per node: bounds, best α, how much of each log it has folded in, its point id.
        self.nL, self.nU = Grow(None), Grow(None)
        self.nLk = Grow(None, np.int64)
        self.nlv, self.nuv = Grow(None, np.int64), Grow(None, np.int64)
        self.npt = Grow(None, np.int64, -1)
        self.nodes: list[Node] = []
        self.index: dict[bytes, int] = {}
        self.backups = 0

    # --- nodes -------------------------------------------------------------------------
    def node(self, idx: np.ndarray, p: np.ndarray, depth: int) -> int:
        key = idx.tobytes() + np.round(p, 10).tobytes()
        nid = self.index.get(key)
        if nid is not None:
            return nid
        nid = len(self.nodes)
        self.index[key] = nid
        self.nodes.append(Node(nid, idx, p, p @ self.R[idx], depth))
        self.nL.add(-np.inf)
        self.nU.add(min(float(p @ self.corner[idx]), float((p @ self.Qup[idx]).max())))
        self.nLk.add(0)
        self.nlv.add(0)
        self.nuv.add(0)
        self.npt.add(-1)
        return nid

    def expand(self, nd: Node) -> None:
        """Successors of a node: for every (a, o) of positive probability, the next belief."""
        S, O, m = self.S, self.O, self.m
        rows = (np.arange(self.A)[:, None] * S + nd.idx[None, :]).ravel()
        pw = np.tile(nd.p, self.A)
        lo, hi = m.indptr[rows], m.indptr[rows + 1]
        cnt = hi - lo
        pos = np.repeat(lo - np.concatenate(([0], np.cumsum(cnt)[:-1])), cnt) + np.arange(cnt.sum())
        a_e = np.repeat(rows // S, cnt)
        val = np.repeat(pw, cnt) * m.e_w[pos]
        key = (a_e * O + m.e_obs[pos]) * S + m.e_col[pos]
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
                nodes.append(Node(nid, st[a0:a1], v[a0:a1], Rb[i], depth))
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
        """The upper half of ``refresh``: the sawtooth points added or lowered since (nU <= base
        always: nodes start at min(base, FIB))."""
        nlog = self.saw.ulog.n
        u0 = int(self.nuv.a[ids].min())
        if u0 < nlog:
            pid = np.unique(self.saw.ulog.a[u0:nlog])
            self.nU.a[ids] = self.saw.lower(B, Uc, base, pid, self.nU.a[ids])
            self.nuv.a[ids] = nlog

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

    def refresh_kids(self, nd: Node, upper: bool = True) -> None:
        self.refresh(nd.kids, nd.CB, nd.Uc, nd.cbase, upper)

    def refresh_self(self, nid: int, upper: bool = True) -> None:
        nd = self.nodes[nid]
        self.refresh(np.array([nid]), nd.p[None, :], nd.idx, np.array([float(nd.p @ self.corner[nd.idx])]), upper)

    # --- backups ---------------------------------------------------------------------------
    def upper_q(self, nd: Node) -> np.ndarray:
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
                self.npt.a[nid] = self.saw.add(nd.idx, nd.p, float(nd.p @ self.corner[nd.idx]), u)
            else:
                self.saw.lower_value(pt, u)
        a = int(np.argmax(ql))
        if ql[a] > self.nL.a[nid] + 1e-9 * max(1.0, abs(ql[a])):     # a real gain: fewer, closed α chains
            self.nL.a[nid] = self._alpha(nd, a)

    def _alpha(self, nd: Node, a: int) -> float:
        """Point-based α backup at the node for action a: each observation's successor keeps its
        best α (impossible observations take the node's own best); appended, its value at b returned."""
        m = self.m
        best = np.empty(self.O, np.int64)
        best.fill(int(self.nLk.a[nd.id]))
        sel = nd.ka == a
        best[nd.ko[sel]] = self.nLk.a[nd.kids[sel]]
        lo, hi = m.a_lo[a], m.a_hi[a]
        c, o, w = m.e_col[lo:hi], m.e_obs[lo:hi], m.e_w[lo:hi]
        r = m.e_row[lo:hi] - a * self.S
        alpha = self.R[:, a] + self.g * np.bincount(r, weights=w * self.alphas.a[best[o], c], minlength=self.S)
        k = self.alphas.add(alpha)
        self.alpha_act.add(a)
        self.alpha_succ.add(best)
        self.alpha_node.add(nd.id)
        self.nLk.a[nd.id] = k
        return float(alpha[nd.idx] @ nd.p)

    def policy(self, b0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The returned policy: the α-vectors best at some node or at b0, closed under continuation."""
        k0 = int(np.argmax(self.alphas.v @ b0))
        keep = self.closure(np.append(self.nLk.a[:len(self.nodes)], k0))
        return self.alphas.v[keep].copy(), self.alpha_act.v[keep].copy()


__all__ = ["Node", "PointBasedSolver"]
