"""Expert trajectories: the datasets contract, Tasks A, B/C and D, determinism, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from dan.errors import DanError
from dan.expert import ExpertCache, expert_trajectory
from dan.rng import make_rng
from dan.sim import GAMMA, MAX_STEPS, sample_initial_belief
from dan.worldgen import world_for


def _check_consistent(tr, cache):
    p = cache.pomdp
    T = tr.length
    assert tr.states.shape == (T + 1,) and tr.actions.shape == (T,)
    assert tr.rewards.dtype == np.float32 and tr.action_values.shape == (T, 4)
    assert tr.unexpected.shape == (T,) and tr.collided.shape == (T,)
    np.testing.assert_array_equal(p.next_state[tr.states[:-1], tr.actions], tr.states[1:])
    np.testing.assert_allclose(tr.rewards, p.reward[tr.states[:-1], tr.actions])
    assert tr.discounted_return == pytest.approx(float((GAMMA ** np.arange(T) * p.reward[tr.states[:-1], tr.actions]).sum()))
    assert T <= MAX_STEPS
    assert tr.success == bool(p.is_goal[tr.states[-1]])
    assert not p.is_goal[tr.states[:-1]].any()           # the episode ends at the goal


def _sample(i, kind, seed=3):
    w = world_for("test500", i)
    cache = ExpertCache(w)
    mask, start = sample_initial_belief(make_rng([i, seed]), cache.pomdp, kind=kind)
    return w, cache, mask, start


@pytest.mark.parametrize("kind", ["all", "subset"])
def test_tasks_a_bc_d(kind):
    for i in (0, 1):
        w, cache, mask, start = _sample(i, kind)
        a = expert_trajectory(w, "A", mask, start, cache=cache)
        bc = expert_trajectory(w, "BC", mask, start, cache=cache)
        d = expert_trajectory(w, "D", mask, start, cache=cache)
        for tr in (a, bc, d):
            _check_consistent(tr, cache)
            assert tr.success and not tr.collided.any()
        # Task A is the optimum from a known start; the others can only take longer.
        assert a.lower_bound == a.upper_bound == pytest.approx(a.discounted_return)
        assert bc.length >= a.length and d.length >= a.length
        assert not bc.unexpected.any()
        assert bc.lower_bound <= bc.upper_bound
        # Action values: with the state known the chosen action is the best one.
        assert np.isfinite(bc.action_values).all()
        for tr in (a,):
            best = tr.action_values.max(1)
            chosen = tr.action_values[np.arange(tr.length), tr.actions]
            np.testing.assert_allclose(chosen, best, rtol=1e-5, atol=1e-4)


def test_task_d_sees_unexpected_obstacles_and_full_map_option():
    found = 0
    for i in range(4):
        w, cache, mask, start = _sample(i, "subset", seed=5)
        d = expert_trajectory(w, "D", mask, start, cache=cache, bounds=False)
        _check_consistent(d, cache)
        assert d.success and not d.collided.any()
        assert np.isnan(d.lower_bound)
        found += int(d.unexpected.sum())
        full = expert_trajectory(w, "D", mask, start, cache=cache, full_map=True)
        bc = expert_trajectory(w, "BC", mask, start, cache=cache)
        np.testing.assert_array_equal(full.actions, bc.actions)
        assert not full.unexpected.any()
    assert found > 0


@pytest.mark.parametrize("i,kind", [(2, "subset"), (5, "subset"), (0, "all")])
def test_task_d_reaches_goal_from_every_start(i, kind):
    w, cache, mask, _ = _sample(i, kind, seed=9)
    starts = np.flatnonzero(mask)
    collisions = unexpected = 0
    for s in starts:
        d = expert_trajectory(w, "D", mask, int(s), cache=cache, bounds=False)
        assert d.success, int(s)
        collisions += int(d.collided.sum())
        unexpected += int(d.unexpected.sum())
    print(f"Task D expert, env {i}: {len(starts)} starts, {collisions} collisions, {unexpected} unexpected steps")
    assert collisions == 0


def test_qmdp_expert_waits_and_deterministic():
    w, cache, mask, start = _sample(0, "all")
    q = expert_trajectory(w, "BC", mask, start, expert="qmdp", cache=cache)
    _check_consistent(q, cache)
    assert not q.success and (q.actions == 3).any()      # QMDP stops and waits
    t1 = expert_trajectory(w, "BC", mask, start)
    t2 = expert_trajectory(w, "BC", mask, start)
    for f in ("states", "actions", "rewards", "action_values"):
        np.testing.assert_array_equal(getattr(t1, f), getattr(t2, f))


def test_bad_input():
    w, cache, mask, start = _sample(0, "subset")
    with pytest.raises(DanError, match="unknown task"):
        expert_trajectory(w, "E", mask, start)
    with pytest.raises(DanError, match="unknown expert"):
        expert_trajectory(w, "BC", mask, start, expert="sarsop")
    with pytest.raises(DanError, match="not in the initial belief"):
        expert_trajectory(w, "BC", mask, int(np.flatnonzero(cache.pomdp.start_states & ~mask)[0]))
    with pytest.raises(DanError, match="max_steps"):
        expert_trajectory(w, "BC", mask, start, max_steps=0)


@pytest.mark.parametrize("i,kind", [(0, "subset"), (3, "subset"), (1, "all")])
def test_search_expert_from_every_start(i, kind):
    """Every member of b0 reaches the goal without collisions, and the mean of their discounted
    returns is exactly the reported lower bound (the value of the policy the expert runs)."""
    w, cache, mask, _ = _sample(i, kind, seed=7)
    returns = []
    for s in np.flatnonzero(mask):
        tr = expert_trajectory(w, "BC", mask, int(s), cache=cache)
        assert tr.success and not tr.collided.any(), int(s)
        assert np.isfinite(tr.action_values).all()
        returns.append(tr.discounted_return)
    assert np.mean(returns) == pytest.approx(tr.lower_bound, abs=1e-6)
    assert tr.lower_bound <= tr.upper_bound <= tr.lower_bound + 0.011 * abs(tr.lower_bound)
    print(f"env {i} {kind}: {len(returns)} starts, value {tr.lower_bound:.4f} <= {tr.upper_bound:.4f}")
