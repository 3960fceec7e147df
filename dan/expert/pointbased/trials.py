"""Where the point-based solver backs up: HSVI2 trials near the optimally reachable belief
space (as SARSOP samples) and PBVI-style sweeps over the whole tree."""

from __future__ import annotations

import numpy as np

from dan.expert.pointbased.tree import PointBasedSolver


def trial(sv: PointBasedSolver, root: int, eps: float, max_depth: int, limit: float = np.inf,
          clock=lambda: 0.0) -> None:
    """One HSVI2 trial from the root: upper-bound-greedy action, the observation of largest
    weighted excess gap over eps * γ^-t, among the successors not already on its path (merged
    beliefs make cycles); both bounds backed up on the way back. At the
    clock's ``limit`` it stops descending and backing up (what was backed up stays valid)."""
    path, on_path = [], set()
    nid, t = root, 0
    while t < max_depth and nid not in on_path and clock() < limit:
        nd = sv.nodes[nid]
        if nd.kids is None:
            sv.expand(nd)
        if sv.nU.a[nid] - sv.nL.a[nid] <= eps * sv.g ** (-t):
            break
        path.append(nid)
        on_path.add(nid)
        a = int(np.argmax(sv.upper_q(nd)))
        sel = slice(nd.kst[a], nd.kst[a + 1])
        sv.refresh(nd.kids[sel], nd.CB[sel], nd.Uc, nd.cbase[sel], upper=False)
        kids = nd.kids[sel]
        excess = nd.kP[sel] * (sv.nU.a[kids] - sv.nL.a[kids] - eps * sv.g ** (-(t + 1)))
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
        sv.backup(nid)


class Sweeps:
    """PBVI-style lower-bound backups of every expanded node, deepest first; a sweep cut short
    by the clock resumes where it stopped (so shallow nodes get their turn)."""

    def __init__(self, sv: PointBasedSolver):
        self.sv = sv
        self.order: list[int] = []
        self.pos = 0

    def sweep(self, limit: float, clock, max_backups: int | None = None) -> bool:
        """Back up until the clock reaches ``limit`` (or ``max_backups`` backups are done); True
        when a whole pass is done."""
        sv = self.sv
        if not self.order:
            self.order = [nd.id for nd in sorted((nd for nd in sv.nodes if nd.kids is not None),
                                                 key=lambda nd: -nd.depth)]
            self.pos = 0
        done = 0
        while self.pos < len(self.order):
            if clock() >= limit or (max_backups is not None and done >= max_backups):
                return False
            done += 1
            sv.backup(self.order[self.pos], upper=False)
            self.pos += 1
        self.order = []
        return True


__all__ = ["trial", "Sweeps"]
