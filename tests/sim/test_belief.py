"""dan.sim.belief: initial beliefs, uniform over a set holding the true start."""

import numpy as np
import pytest

from dan.errors import DanError
from dan.rng import make_rng
from dan.sim import BeliefConfig, NavPOMDP, sample_initial_belief
from dan.worldgen import world_for


def test_initial_belief():
    p = NavPOMDP.from_world(world_for("train", 0))
    for k in range(50):
        mask, start = sample_initial_belief(make_rng([7, k]), p)
        assert mask[start] and not (mask & ~p.start_states).any()
    full, _ = sample_initial_belief(make_rng(0), p, kind="all")
    assert np.array_equal(full, p.start_states)
    sub, start = sample_initial_belief(make_rng(0), p, BeliefConfig(subset_min=3, subset_max_frac=0.01), kind="subset")
    assert 3 <= sub.sum() <= max(3, int(0.01 * p.start_states.sum())) and sub[start]
    a = sample_initial_belief(make_rng(5), p)
    b = sample_initial_belief(make_rng(5), p)
    assert np.array_equal(a[0], b[0]) and a[1] == b[1]
    with pytest.raises(DanError):
        sample_initial_belief(make_rng(0), p, BeliefConfig(p_all=2.0))
    with pytest.raises(DanError, match="unknown belief kind"):
        sample_initial_belief(make_rng(0), p, kind="most")


def test_mix_of_all_and_subset_follows_p_all():
    p = NavPOMDP.from_world(world_for("train", 1))
    n_all = sum(sample_initial_belief(make_rng([3, k]), p, BeliefConfig(p_all=0.25))[0].sum() == p.start_states.sum()
                for k in range(400))
    assert 60 <= n_all <= 140
