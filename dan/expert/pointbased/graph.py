"""Policy-graph evaluation (the evaluation step of Hansen's policy iteration, used by
point-based policy iteration, PBPI) on the point-based solver's α-vectors.

α-vectors point to older ones only, so the lower bound is a finite plan ending in a blind
policy, which costs a lot when γ ~ 1 and the blind policies are poor. Each round re-points the
root's controller to the α's best now at its beliefs' successors (cycles allowed), evaluates it
(exactly by a linear solve when small, else by MacQueen-certified value iteration), backs up its
beliefs and evaluates again; the driver gives the rounds the trials' time and backs them off
while they gain little.
"""

from __future__ import annotations

import numpy as np

from dan.expert.pointbased.tree import PointBasedSolver


class PolicyGraph:
    """The policy-graph rounds on one solver's α log: the beliefs of the root's controller,
    the rounds run and their value iterations."""

    def __init__(self, sv: PointBasedSolver):
        self.sv = sv
        self.nodes = np.zeros(0, np.int64)      # the beliefs of the root's controller (improve)
        self.rounds = self.iterations = 0
        self._tzd: np.ndarray | None | bool = False   # False: not built yet

    def _tz_dense(self):
        """T∘Z per action as dense (O S, S) blocks, [a][o S + s', s] = T(s'|s,a) Z(o|s',a), when
        they fit in 8 M entries in all (else None: the sparse entries are used)."""
        if self._tzd is False:
            m = self.sv.m
            A, S, O = m.A, m.S, m.O
            self._tzd = None
            if A * S * O * S <= 8_000_000:
                tz = np.zeros((A, O * S, S))
                a = m.e_row // S
                tz[a, m.e_obs * S + m.e_col, m.e_row % S] = m.e_w
                self._tzd = tz
        return self._tzd

    def evaluate(self, root: int, limit: float, clock, max_size: int | None = None, tol: float = 1e-9,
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
        sv, m = self.sv, self.sv.m
        S, O = m.S, m.O
        if max_size is None:
            # (ours) ~2e8 multiply-adds per value iteration at most (MIT, Pentagon: ~170 α's; the
            # rounds cost more than they gained there with 2000), never more than 2000 α's.
            max_size = int(min(2000, max(50, 2e8 // (O * S * S))))
        k0 = int(sv.nLk.a[root])
        pos = {k0: 0}
        members, succ = [k0], []
        i = 0
        while i < len(members):
            k = members[i]
            i += 1
            nxt = sv.alpha_succ.a[k].copy()
            nid = int(sv.alpha_node.a[k])
            if nid >= 0 and sv.nodes[nid].kids is not None:
                nd = sv.nodes[nid]
                sel = nd.ka == sv.alpha_act.a[k]
                nxt[nd.ko[sel]] = sv.nLk.a[nd.kids[sel]]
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
        nodes = sv.alpha_node.a[members]
        self.nodes = nodes[nodes >= 0][::-1]     # for the improvement step, leaves first
        succ = np.array(succ)
        outside = np.unique(-1 - succ[succ < 0])
        V = np.concatenate([sv.alphas.a[members], sv.alphas.a[outside]])
        ref = np.where(succ >= 0, succ, K + np.searchsorted(outside, -1 - succ))
        act = sv.alpha_act.a[members]
        groups = [(a, np.flatnonzero(act == a)) for a in np.unique(act)]
        dense = self._tz_dense()

        def H(v):
            out = np.empty((K, S))
            for a, rows in groups:
                if dense is not None:                          # BLAS: (k_a, O S) @ (O S, S)
                    out[rows] = m.R[:, a] + m.g * (v[ref[rows]].reshape(len(rows), O * S) @ dense[a])
                    continue
                lo, hi = m.a_lo[a], m.a_hi[a]
                c, o, w = m.e_col[lo:hi], m.e_obs[lo:hi], m.e_w[lo:hi]
                starts = m.indptr[a * S:(a + 1) * S] - lo
                out[rows] = m.R[:, a] + m.g * np.add.reduceat(v[ref[rows][:, o], c] * w, starts, axis=1)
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
            rhs = m.R[:, act].T.copy()
            for a, rows in groups:
                lo, hi = m.a_lo[a], m.a_hi[a]
                r, c, o, w = m.e_row[lo:hi] - a * S, m.e_col[lo:hi], m.e_obs[lo:hi], m.e_w[lo:hi]
                j = ref[rows][:, o]                                    # (k_a, entries)
                inner = j < K
                kk = np.broadcast_to(rows[:, None], j.shape)
                rr, cc = np.broadcast_to(r, j.shape), np.broadcast_to(c, j.shape)
                ww = np.broadcast_to(w, j.shape)
                np.add.at(M, (kk[inner] * S + rr[inner], j[inner] * S + cc[inner]), m.g * ww[inner])
                np.add.at(rhs, (kk[~inner], rr[~inner]), m.g * ww[~inner] * V[j[~inner], cc[~inner]])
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
            if (d.max() - d.min()) * m.g / (1 - m.g) < tol:
                break
        d = hv - V[:K]
        w = hv + m.g * min(float(d.min()), 0.0) / (1 - m.g)
        rb = sv.nodes[root]
        before = float(sv.nL.a[root])
        if float(w[0][rb.idx] @ rb.p) <= before + 1e-9 * max(1.0, abs(before)):
            return False
        base = sv.alphas.n
        new_ref = np.where(succ >= 0, base + succ, -1 - succ)
        sv.alphas.extend(w)
        sv.alpha_act.extend(act)
        sv.alpha_succ.extend(new_ref)
        sv.alpha_node.extend(sv.alpha_node.a[members])
        self.iterations += it
        return True

    def improve(self, root: int, limit: float, clock, max_iter: int) -> None:
        """One round of point-based policy iteration on the root's controller: evaluate it, back
        up (lower bound) the beliefs its α-vectors were made at, leaves first, with the
        evaluated vectors in the set, and evaluate the improved controller again."""
        sv = self.sv
        self.rounds += 1
        self.evaluate(root, limit, clock, max_iter=max_iter)
        for nid in self.nodes:
            if clock() >= limit:
                break
            sv.backup(int(nid), upper=False)
        sv.refresh_self(root, upper=False)
        self.evaluate(root, limit, clock, max_iter=max_iter)
        sv.refresh_self(root, upper=False)


__all__ = ["PolicyGraph"]
