"""dan.expert.search: the bounded AND-OR search over set-beliefs (Task B/C expert)."""

from __future__ import annotations

import numpy as np
import pytest

from dan.expert import SetModel, solve_set_belief
from dan.expert.search import search
from dan.sim import NavPOMDP, probe_episode


@pytest.fixture(scope="module")
def case():
    ep = probe_episode("test500", 4, "subset")
    m = SetModel.build(ep.pomdp)
    return m, np.flatnonzero(ep.belief)


def test_bounds_are_valid_and_tighten_with_budget(case):
    m, members = case
    n = len(members)
    base = solve_set_belief(m, members, "base")
    small = search(m, members, epsilon=1e-6, max_nodes=50)
    big = search(m, members, epsilon=1e-6, max_nodes=3000)
    # pi0's exact value <= the search's lower bound <= upper <= the QMDP bound at b0.
    for r in (small, big):
        assert base.lower_bound * n - 1e-9 <= r.lower <= r.upper + 1e-9
        assert r.upper <= base.qmdp_bound * n + 1e-9
    assert big.upper - big.lower <= small.upper - small.lower + 1e-9
    assert small.nodes <= 50 + 64 * 8  # one round may overshoot the budget by its batch's children


def test_stops_at_the_relative_gap(case):
    m, members = case
    r = search(m, members, epsilon=1e-2)
    assert r.upper - r.lower <= 1e-2 * abs(r.lower) + 1e-9 and r.rounds >= 0


def test_tree_policy_follows_observations(case):
    """The tree's policy: from each root, an action's children split the set by observation."""
    m, members = case
    tree = search(m, members, epsilon=1e-3).tree
    for i in range(tree.n_roots):
        a = tree.action(i)
        if a is None:
            continue
        _, kids = tree.kids[i][a]
        moved = m.next_state[tree.members[i], a]
        alive = moved[~m.is_goal[moved]]
        assert sorted(np.concatenate([tree.members[c] for c in kids]).tolist()) == sorted(alive.tolist())
        for c in kids:
            assert len(set(m.obs[tree.members[c]])) == 1
            assert tree.child(i, a, int(m.obs[tree.members[c][0]])) == c


def test_single_member_is_solved_exactly():
    occ = np.ones((5, 5), bool)
    occ[2, 1:4] = False
    p = NavPOMDP.from_maps(occ, occ, (3, 2))
    from dan.sim import state_index

    r = search(SetModel.build(p), np.array([state_index(1, 2, 0, 5)]))
    assert r.lower == pytest.approx(r.upper) == pytest.approx(-0.1 + 0.99 * 20.0)
