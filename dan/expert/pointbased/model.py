"""A finite POMDP as the point-based solver reads it: T∘Z as sparse entries, sorted so that a
belief's successors, an α backup and the FIB backup are each a few vectorised numpy calls."""

from __future__ import annotations

import numpy as np


class SparseModel:
    """T (A, S, S), Z (A, S, O), R (S, A) and γ; T∘Z as CSR over rows (a, s): entries
    (s', o, T(s'|s,a) Z(o|s',a)), sorted by (row, o); T alone as (row, s', p) triples."""

    def __init__(self, T: np.ndarray, Z: np.ndarray, R: np.ndarray, gamma: float):
        self.A, self.S, _ = T.shape
        self.O = Z.shape[2]
        self.R, self.g = R, gamma
        A, S, O = self.A, self.S, self.O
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

    def tv(self, a: int, v: np.ndarray) -> np.ndarray:
        """T_a v: the expected next value of every state under action a."""
        lo, hi = np.searchsorted(self.t_row, [a * self.S, (a + 1) * self.S])
        return np.bincount(self.t_row[lo:hi] - a * self.S, weights=self.t_p[lo:hi] * v[self.t_col[lo:hi]],
                           minlength=self.S)


__all__ = ["SparseModel"]
