"""Bounded best-first search (AO*-style) over set-beliefs: the Task B/C expert, near-optimal
with a proven bound gap.

The rollout expert of :mod:`dan.expert.setbelief` is near-optimal, but its upper bound (QMDP
tightened along evaluated trees) stays loose wherever members disagree. This search grows an
explicit AND-OR tree from b0: each round it takes the tips of the upper-bound-greedy partial
policy with the largest discounted gap γ^depth (U - L), expands them all at once (children of
F, L, R only: stay and a blocked forward lead back to B, worth -c|B| + γ V*(B) < V*(B) since
V*(B) >= W_pi0(B) > -10|B|, so the max over the other three is exact), evaluates every
new child exactly under the base policy pi0 in one batched call (its exact value is the child's
lower bound, its backed-up tree bound the upper), and backs both bounds up to the root:
U(B) = min(U(B), max_a [R + γ sum_o U(B_ao)]), L(B) = max(W_pi0(B), max_a [R + γ sum_o L(B_ao)]).
Bounds are functions of the set, and one set recurs along many histories (left then right,
transpositions): each distinct set is evaluated once, and an upper bound found for a set is
given to every node holding it (then backed up from there), which halves the work twice over.
It stops when the gap at b0 is below ``epsilon`` (relative) or the tree holds ``max_nodes``
nodes (deterministic budgets, so the expert stays a pure function of its inputs; an optional
wall-clock ``time_limit`` exists for interactive use); both bounds are valid at every moment.
The policy it returns is the lower-bound-greedy one in the tree and pi0 outside it, and the
lower bound is exactly its value (tested: the mean return over every start equals it).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from dan.expert.setbelief import SetModel, base_chooser, evaluate
from dan.sim import FORWARD, STAY

_GAP_TOL = 1e-9


@dataclass
class Tree:
    """The search tree; node 0..R-1 are the root classes (b0 split by the first observation)."""

    m: SetModel
    members: list[np.ndarray] = field(default_factory=list)
    L: list[float] = field(default_factory=list)
    U: list[float] = field(default_factory=list)
    L0: list[float] = field(default_factory=list)      # the base policy's exact value
    depth: list[int] = field(default_factory=list)
    parent: list[int] = field(default_factory=list)
    kids: list[dict | None] = field(default_factory=list)  # a -> (reward sum, [child ids])
    best: list[int] = field(default_factory=list)          # the upper-bound-greedy action
    n_roots: int = 0
    keys: list[bytes] = field(default_factory=list)
    cache: dict = field(default_factory=dict)        # set -> (W_pi0, its backed-up upper bound)
    best_u: dict = field(default_factory=dict)       # set -> the lowest upper bound found for it
    by_key: dict = field(default_factory=dict)       # set -> the nodes holding it

    def add(self, members: np.ndarray, L: float, U: float, depth: int, parent: int, key: bytes | None = None) -> int:
        key = members.tobytes() if key is None else key
        self.keys.append(key)
        self.by_key.setdefault(key, []).append(len(self.members))
        self.members.append(members)
        self.L.append(L)
        self.U.append(U)
        self.L0.append(L)
        self.depth.append(depth)
        self.parent.append(parent)
        self.kids.append(None)
        self.best.append(-1)
        return len(self.members) - 1

    def q(self, i: int, a: int, bound: list[float]) -> float:
        r, ch = self.kids[i][a]
        return r + self.m.gamma * sum(bound[c] for c in ch)

    def child(self, i: int, a: int, obs: int) -> int:
        """The child of node i after action a where the robot observes ``obs``."""
        for c in self.kids[i][a][1]:
            if self.m.obs[self.members[c][0]] == obs:
                return c
        raise KeyError(obs)

    def root(self, state: int) -> int:
        o = self.m.obs[state]
        return next(r for r in range(self.n_roots) if self.m.obs[self.members[r][0]] == o)

    def action(self, i: int) -> int | None:
        """The returned policy at node i: an action, or None for "pi0 from here on"."""
        if self.kids[i] is None:
            return None
        a = max(self.kids[i], key=lambda a: (self.q(i, a, self.L), -a))
        return a if self.q(i, a, self.L) >= self.L0[i] - _GAP_TOL else None


def _eval_batch(m: SetModel, sets: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    states = np.concatenate(sets)
    cls = np.repeat(np.arange(len(sets)), [len(s) for s in sets])
    return evaluate(m, states, cls, base_chooser, len(sets))


def build_tree(m: SetModel, members: np.ndarray) -> Tree:
    tree = Tree(m)
    obs = m.obs[members]
    roots = [np.sort(members[obs == o]) for o in np.unique(obs)]
    L, U = _eval_batch(m, roots)
    for r, l, u in zip(roots, L, U):
        tree.add(r, float(l), float(u), 0, -1)
    tree.n_roots = len(roots)
    return tree


def _tips(tree: Tree) -> list[tuple[float, int]]:
    out, stack = [], list(range(tree.n_roots))
    g = tree.m.gamma
    while stack:
        i = stack.pop()
        gap = tree.U[i] - tree.L[i]
        if gap <= _GAP_TOL * max(1.0, abs(tree.U[i])) or len(tree.members[i]) == 1:
            continue
        if tree.kids[i] is None:
            out.append((g ** tree.depth[i] * gap, i))
        else:
            stack.extend(tree.kids[i][tree.best[i]][1])
    return out


def _expand(tree: Tree, tips: list[int]) -> None:
    """Children of F, L, R for every tip at once (one vectorised pass, one batched evaluation)."""
    m = tree.m
    sizes = np.array([len(tree.members[i]) for i in tips])
    b = np.concatenate([tree.members[i] for i in tips])
    owner = np.repeat(np.arange(len(tips)), sizes)
    first = np.r_[0, np.cumsum(sizes)[:-1]]
    blocked = m.next_state[b[first], FORWARD] == b[first]
    acts = np.repeat(np.arange(STAY), len(b))
    bb, oo = np.tile(b, STAY), np.tile(owner, STAY)
    keep = ~((acts == FORWARD) & blocked[oo])
    acts, bb, oo = acts[keep], bb[keep], oo[keep]
    pair = oo * STAY + acts
    rsum = np.bincount(pair, weights=m.reward[bb, acts], minlength=len(tips) * STAY)
    s2 = m.next_state[bb, acts]
    alive = ~m.is_goal[s2]
    s2, pair = s2[alive], pair[alive]
    key = pair * 8 + m.obs[s2]
    order = np.lexsort((s2, key))
    s2, key = s2[order], key[order]
    cut = np.r_[0, np.flatnonzero(key[1:] != key[:-1]) + 1] if len(key) else np.zeros(0, np.int64)
    sets = np.split(s2, cut[1:]) if len(key) else []
    for j, i in enumerate(tips):
        tree.kids[i] = {}
        for a in range(STAY):
            if not (a == FORWARD and blocked[j]):
                tree.kids[i][a] = (float(rsum[j * STAY + a]), [])
    if not sets:
        return
    # Bounds are functions of the set, and the same set recurs along many histories (turn left
    # then right, transpositions): evaluate each distinct set once.
    keys = [x.tobytes() for x in sets]
    fresh: dict[bytes, int] = {}
    for j, k in enumerate(keys):
        if k not in tree.cache and k not in fresh:
            fresh[k] = j
    if fresh:
        todo = [sets[j] for j in fresh.values()]
        L, U = evaluate(m, np.concatenate(todo), np.repeat(np.arange(len(todo)), [len(x) for x in todo]),
                        base_chooser, len(todo))
        for k, l, u in zip(fresh, L, U):
            tree.cache[k] = (float(l), float(u))
    for c, kset, k in zip(key[cut] // 8, sets, keys):
        i, a = tips[c // STAY], int(c % STAY)
        l0, u0 = tree.cache[k]
        tree.kids[i][a][1].append(tree.add(kset, l0, min(u0, tree.best_u.get(k, np.inf)), tree.depth[i] + 1, i, k))


def _backup(tree: Tree, tips: list[int]) -> None:
    """Re-back-up the expanded tips, then each ancestor whose child changed, deepest first."""
    g, L, U = tree.m.gamma, tree.L, tree.U
    get_u, get_l, inf = U.__getitem__, L.__getitem__, float("inf")
    by_depth: dict[int, set[int]] = {}
    for i in tips:
        by_depth.setdefault(tree.depth[i], set()).add(i)
    while by_depth:
        d = max(by_depth)
        for i in sorted(by_depth.pop(d)):
            best_a, best_u, best_l = -1, -inf, -inf
            for a, (r, ch) in tree.kids[i].items():
                qu = r + g * sum(map(get_u, ch))
                if qu > best_u:
                    best_a, best_u = a, qu
                ql = r + g * sum(map(get_l, ch))
                if ql > best_l:
                    best_l = ql
            tree.best[i] = best_a
            u, l = min(U[i], best_u), max(tree.L0[i], best_l)
            if u != U[i] or l != L[i]:
                U[i], L[i] = u, l
                k = tree.keys[i]
                if u < tree.best_u.get(k, inf):
                    tree.best_u[k] = u
                    # The same set elsewhere in the tree gets the tighter bound too.
                    for j in tree.by_key.get(k, ()):
                        if U[j] > u:
                            U[j] = u
                            pj = tree.parent[j]
                            if pj >= 0:
                                by_depth.setdefault(tree.depth[pj], set()).add(pj)
                p = tree.parent[i]
                if p >= 0:
                    by_depth.setdefault(d - 1, set()).add(p)


@dataclass(frozen=True)
class SearchResult:
    tree: Tree
    lower: float      # sums over b0's members
    upper: float
    rounds: int
    nodes: int
    seconds: float


def search(m: SetModel, members: np.ndarray, epsilon: float = 1e-3, max_nodes: int = 60_000,
           batch: int = 64, time_limit: float | None = None, share: float = 0.0) -> SearchResult:
    """Grow the tree until (U - L) <= epsilon |L| at b0, or ``max_nodes`` (or ``time_limit`` s)."""
    t0 = time.perf_counter()
    tree = build_tree(m, members)
    rounds = 0
    thr = share * epsilon * abs(sum(tree.L[:tree.n_roots]))
    while True:
        lo = sum(tree.L[:tree.n_roots])
        hi = sum(tree.U[:tree.n_roots])
        out_of_time = time_limit is not None and time.perf_counter() - t0 > time_limit
        if hi - lo <= epsilon * abs(lo) or out_of_time or len(tree.members) >= max_nodes:
            break
        tips = _tips(tree)
        if not tips:
            break
        tips.sort(reverse=True)
        # Only tips whose discounted gap is a visible share of the target are worth a round;
        # lower the bar when none is left but the gap at b0 is still too wide.
        while tips[0][0] < thr:
            thr /= 4
        chosen = [i for g, i in tips[:batch] if g >= thr]
        _expand(tree, chosen)
        _backup(tree, chosen)
        rounds += 1
    return SearchResult(tree, sum(tree.L[:tree.n_roots]), sum(tree.U[:tree.n_roots]), rounds,
                        len(tree.members), time.perf_counter() - t0)
