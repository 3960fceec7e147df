"""Append-only logs of the point-based solver (α-vectors, sawtooth points, per-node bounds):
numpy arrays that grow by amortised doubling, so a row's index never changes."""

from __future__ import annotations

import numpy as np


class Grow:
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


__all__ = ["Grow"]
