"""The point-based solver's upper bound between its corners: the sawtooth interpolation over the
backed-up beliefs (points), each point's rest bounded by the FIB planes (ours; LP-free). The
numpy :meth:`Sawtooth.bound_numpy` is the reference; :meth:`Sawtooth.bound_native` is the same
bound in C (``dan/expert/sawtooth.c`` through ``dan.expert.native``), without the overhead of
many small numpy calls (on small models most of a trial step otherwise)."""

from __future__ import annotations

import numpy as np

from dan.expert.pointbased.logs import Grow


class Sawtooth:
    """The sawtooth points, append-only logs: each point's dense belief, its corner value, its
    FIB plane values b_j . Q_FIB(., a), its value, support size, top state and that state's mass;
    ``ulog`` the ids of the points added or lowered, in order (what a node has not yet seen)."""

    def __init__(self, Qup: np.ndarray, lib=None):
        self.S, self.A = Qup.shape
        self.Qup, self.lib = Qup, lib                    # Q_FIB (S, A); the C kernel or None (numpy)
        self.pts = Grow(self.S)
        self.pbase = Grow(None)
        self.pq = Grow(self.A)
        self.pval = Grow(None)
        self.pnsup = Grow(None, np.int64)
        self.pmax, self.pmaxv = Grow(None, np.int64), Grow(None)
        self.ulog = Grow(None, np.int64)
        self._qup_c = np.ascontiguousarray(Qup)              # (S, A) for the C kernel
        self._col_of = np.full(self.S, -1, np.int64)         # its scratch: state -> column of Uc
        self._qup_ptr, self._col_ptr, self._ptr_of = self._qup_c.ctypes.data, self._col_of.ctypes.data, None

    def add(self, idx: np.ndarray, p: np.ndarray, base: float, value: float) -> int:
        """A new point: the belief p over states idx, its corner value ``base``, its value."""
        dense = np.zeros(self.S)
        dense[idx] = p
        pt = self.pts.add(dense)
        self.pbase.add(base)
        self.pq.add(p @ self.Qup[idx])
        self.pval.add(value)
        self.pnsup.add(len(idx))
        top = int(np.argmax(p))
        self.pmax.add(idx[top])
        self.pmaxv.add(p[top])
        self.ulog.add(pt)
        return pt

    def lower_value(self, pt: int, value: float) -> None:
        self.pval.a[pt] = value
        self.ulog.add(pt)

    def lower(self, B: np.ndarray, Uc: np.ndarray, base: np.ndarray, pid: np.ndarray, best: np.ndarray) -> np.ndarray:
        """``best`` (the beliefs' upper bounds, rows of B over the states Uc; a copy, lowered in
        place by the C kernel) lowered by the points ``pid`` that can bound them."""
        if self.lib is not None:
            self.bound_native(B, Uc, pid, best)
            return best
        pid, sub, pos = self.usable(pid, Uc)
        return np.minimum(best, self.bound_numpy(B, base, pid, sub, pos, Uc)) if len(pid) else best

    def usable(self, pid: np.ndarray, Uc: np.ndarray):
        """The points of ``pid`` that bound beliefs over Uc (their top state and their whole
        support inside Uc), their beliefs over Uc and where those are positive."""
        col = np.searchsorted(Uc, self.pmax.a[pid])
        col = np.minimum(col, len(Uc) - 1)
        pid = pid[Uc[col] == self.pmax.a[pid]]               # a point's top state must be in Uc
        if not len(pid):
            return pid, None, None
        sub = self.pts.a[pid][:, Uc]
        pos = sub > 0
        inside = pos.sum(1) == self.pnsup.a[pid]          # ... and its whole support
        return pid[inside], sub[inside], pos[inside]

    def bound_native(self, B: np.ndarray, Uc: np.ndarray, pid: np.ndarray, best: np.ndarray) -> None:
        """``bound_numpy`` in C (``sawtooth.c``; the same bound, without the numpy calls' overhead),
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

    def bound_numpy(self, B, base, pid, sub, pos, Uc) -> np.ndarray:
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


__all__ = ["Sawtooth"]
