"""dan.sim.batch: stepping many worlds at once equals stepping each alone."""

import numpy as np
import pytest

from dan.rng import make_rng
from dan.sim import NavBatch, NavPOMDP
from dan.worldgen import GRID, WorldConfig, world_for


def test_batched_step_matches_single():
    pomdps = [NavPOMDP.from_world(world_for("train", i)) for i in range(12)]
    batch = NavBatch(pomdps)
    rng = make_rng(1)
    states = np.array([rng.choice(np.flatnonzero(p.start_states)) for p in pomdps])
    for _ in range(30):
        actions = rng.integers(0, 4, len(pomdps))
        res = batch.step(states, actions)
        for e, p in enumerate(pomdps):
            assert res.state[e] == p.next_state[states[e], actions[e]]
            assert res.reward[e] == p.reward[states[e], actions[e]]
            assert res.collided[e] == p.collision[states[e], actions[e]]
            assert res.done[e] == p.is_goal[res.state[e]]
        assert np.array_equal(batch.bits(res.state), np.stack([p.bits_all[s] for p, s in zip(pomdps, res.state)]))
        assert np.array_equal(batch.obs(res.state, "walls"), [p.obs("walls")[s] for p, s in zip(pomdps, res.state)])
        states = res.state


def test_batch_refuses_empty_and_mixed_sizes():
    with pytest.raises(ValueError):
        NavBatch([])
    small = NavPOMDP.from_world(world_for("train", 0, config=WorldConfig(size=GRID - 8)))
    with pytest.raises(ValueError):
        NavBatch([small, NavPOMDP.from_world(world_for("train", 0))])
