"""The B1/C1 path: dense T, Z, R of one world -> point-based solve -> policy with its own filter.
Measured here on the true models, where it must match the expert's success."""

from __future__ import annotations

import numpy as np
import pytest

from dan.errors import DanError
from dan.expert.learned import observe_first_model, rollout, solve_world
from dan.expert.solve import solve_env
from dan.sim import NavPOMDP, probe_episode


def _true_models(index: int, kind: str):
    ep = probe_episode("test500", index, kind)
    world, mask, start = ep.world, ep.belief, ep.start
    p = NavPOMDP.from_world(world)
    return p, mask, p.transition_dense(), p.observation_dense(), p.reward_dense()


@pytest.mark.parametrize("index", [4, pytest.param(0, marks=pytest.mark.slow)])
def test_true_models_match_the_expert_from_every_start(index):
    p, mask, T, Z, R = _true_models(index, "subset")
    policy = solve_world(T, Z, R, mask.astype(float), time_limit=30)       # 30 s of CPU at most
    expert = solve_env(probe_episode("test500", index, "subset"))
    runs = [rollout(policy, p, int(s)) for s in np.flatnonzero(mask)]
    assert all(r.success for r in runs) and expert.success                   # the expert's 100 %
    assert sum(r.collisions for r in runs) == 0
    value = np.mean([r.discounted_return for r in runs])                     # exact: deterministic model
    assert value >= policy.lower_bound - 1e-6
    assert policy.lower_bound >= expert.lower_bound - 0.01 * abs(expert.lower_bound)
    assert policy.upper_bound >= expert.lower_bound - 1e-6


@pytest.mark.slow
def test_noisy_learned_like_models_still_reach_the_goal():
    """A learned model is never exact: with T softened (5 % of each move fails: the state stays)
    and Z softened (5 % spread over all observations), the policy still reaches the goal in the
    true world. (Measured: 100 % of 20 starts after 20 s of CPU, though the lower bound is loose.)"""
    p, mask, T, Z, R = _true_models(2, "subset")
    Tn = 0.95 * T + 0.05 * np.eye(T.shape[1], dtype=T.dtype)[None]
    Zn = 0.95 * Z + 0.05 / Z.shape[1]
    policy = solve_world(Tn.astype(np.float32), Zn.astype(np.float32), R, mask.astype(float), time_limit=20)
    runs = [rollout(policy, p, int(s)) for s in np.flatnonzero(mask)[:20]]
    assert np.mean([r.success for r in runs]) >= 0.9


def test_observe_first_model_and_impossible_observations():
    T = np.stack([np.eye(2), np.eye(2)])
    Z = np.array([[1.0, 0.0], [0.0, 1.0]])
    R = np.array([[0.0, 1.0], [0.0, -1.0]])
    m = observe_first_model(T, Z, R, np.array([0.5, 0.5]), gamma=0.9)
    assert m.T.shape == (2, 4, 4) and m.b0.tolist() == [0, 0, 0.5, 0.5]
    policy = solve_world(T, Z, R, np.array([0.5, 0.5]), time_limit=5, gamma=0.9)
    assert policy.lower_bound == pytest.approx(0.5 * 1 / (1 - 0.9) + 0.5 * 0, abs=1e-2)
    policy.reset(0)
    np.testing.assert_allclose(policy.belief[:2], [1, 0])
    assert policy.act() == 1
    policy.update(1, 1)                       # impossible under the model: keep the prediction
    np.testing.assert_allclose(policy.belief[:2], [1, 0])


@pytest.mark.parametrize("bad,needle", [
    (dict(T=-np.ones((2, 2, 2))), "T must be finite and non-negative"),
    (dict(T=np.zeros((2, 2, 2))), "T has a row of zeros"),
    (dict(Z=np.full((3, 2), 0.5)), "Z must be"),
    (dict(R=np.zeros((2, 3))), "R must be"),
    (dict(b0=np.zeros(2)), "b0 must be"),
    (dict(b0=np.array([np.nan, 1.0])), "b0 must be"),
])
def test_bad_tensors(bad, needle):
    args = dict(T=np.stack([np.eye(2)] * 2), Z=np.eye(2), R=np.zeros((2, 2)), b0=np.array([0.5, 0.5]))
    args.update(bad)
    with pytest.raises(DanError, match=needle):
        solve_world(args["T"], args["Z"], args["R"], args["b0"], time_limit=1)
    with pytest.raises(DanError, match="reset"):
        solve_world(np.stack([np.eye(2)] * 2), np.eye(2), np.zeros((2, 2)), np.array([1.0, 0]), 1).act()
