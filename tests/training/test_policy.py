"""The one policy interface: the expert replays the dataset's own trajectories in closed loop,
always-stay stays, random is reproducible per (seed, env, episode, t) whatever the batch, every
policy's rollout equals its steps, and a DAN built from the true models reaches the goal in
Task A wherever the expert does."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pytest
import torch
from torch import nn

from dan.datasets.loaders import TrajectorySegments
from dan.errors import DanError
from dan.expert import solve_mdp
from dan.sim import MAX_STEPS, STAY, NavBatch, NavPOMDP
from dan.sim.kernels import true_kernels, true_reward_map
from dan.training.dan import build
from dan.training.policy import (EpisodeContext, ExpertPolicy, RandomPolicy, StayPolicy, normalise_belief,
                                 observations, shift_actions)
from dan.worldgen import World, world_for


@dataclass(frozen=True)
class Ep:
    """What the clairvoyant expert reads of an episode (dan.sim.Episode has these fields)."""

    world: World
    belief: np.ndarray
    start: int


def _episodes(batch) -> tuple[Ep, ...]:
    worlds = {int(e): world_for("train", int(e)) for e in batch["env"]}
    return tuple(Ep(worlds[int(e)], batch["init_belief"][i].numpy().astype(bool), int(batch["state"][i, 0]))
                 for i, e in enumerate(batch["env"]))


def _obs(task: str, sim: NavBatch, s: np.ndarray) -> torch.Tensor:
    if task == "A":
        return torch.from_numpy(s)
    heads = ("walls", "all") if task == "D" else ("all",)
    return torch.from_numpy(np.stack([sim.bits(s, h) for h in heads], 1).astype(np.float32))


@pytest.mark.parametrize("task", ["A", "B", "D"])
def test_expert_policy_replays_the_stored_trajectories_in_closed_loop(toy_dataset, task):
    batch = next(iter(TrajectorySegments(toy_dataset, "train", task, batch_size=4, shuffle=False, segment_len=4)))
    eps = _episodes(batch)
    ctx = replace(EpisodeContext.from_batch(batch, task), episodes=eps)
    policy = ExpertPolicy(task)
    st = policy.reset(ctx)
    sim = NavBatch([NavPOMDP.from_world(e.world) for e in eps])
    s = np.array([e.start for e in eps])
    prev = torch.full((4,), -1)
    lengths = batch["length"].numpy()
    for t in range(int(lengths.max())):
        v, st = policy.step(st, _obs(task, sim, s), prev)
        a = v.argmax(1).numpy()
        live = t < lengths
        assert np.array_equal(a[live], batch["action"][live, t].numpy()), f"step {t}"
        s = np.where(live, sim.step(s, a).state, s)
        prev = torch.from_numpy(a)
    assert np.array_equal(s, batch["next_state"][np.arange(4), lengths - 1].numpy())


def test_expert_needs_its_episodes_and_refuses_a_foreign_path(toy_dataset):
    batch = next(iter(TrajectorySegments(toy_dataset, "train", "B", batch_size=2, shuffle=False, segment_len=4)))
    ctx = EpisodeContext.from_batch(batch, "B")
    with pytest.raises(DanError, match="clairvoyant"):
        ExpertPolicy("B").reset(ctx)
    policy = ExpertPolicy("B")
    st = policy.reset(replace(ctx, episodes=_episodes(batch)))
    wrong = 1.0 - batch["bits_all"][:, 0].float()
    with pytest.raises(DanError, match="left the expert's own path"):
        policy.step(st, wrong, torch.full((2,), -1))


def test_stay_and_random(toy_dataset):
    batch = next(iter(TrajectorySegments(toy_dataset, "train", "B", batch_size=4, shuffle=False, segment_len=4)))
    ctx = EpisodeContext.from_batch(batch, "B")
    obs, prev = observations(batch, "B")[:, :6], shift_actions(batch["action"])[:, :6]
    stay = StayPolicy()
    v, st = stay.rollout(stay.reset(ctx), obs, prev)
    assert (v.argmax(-1) == STAY).all() and st.t == 6
    rnd = RandomPolicy(seed=3)
    seq, _ = rnd.rollout(rnd.reset(ctx), obs, prev)
    st, steps = rnd.reset(ctx), []
    for t in range(6):
        x, st = rnd.step(st, obs[:, t], prev[:, t])
        steps.append(x)
    assert torch.equal(torch.stack(steps, 1), seq)
    # Row i's draws depend on its (env, episode), not on the batch it runs in.
    sub = replace(ctx, map=ctx.map[2:], goal=ctx.goal[2:], init_belief=ctx.init_belief[2:],
                  env_ids=ctx.env_ids[2:], episode_ids=ctx.episode_ids[2:])
    part, _ = rnd.rollout(rnd.reset(sub), obs[2:], prev[2:])
    assert torch.equal(part, seq[2:])
    assert not torch.equal(RandomPolicy(seed=4).rollout(rnd.reset(ctx), obs, prev)[0], seq)
    assert len(set(seq.argmax(-1).flatten().tolist())) > 1


class TrueTransition(nn.Module):
    """The exact heterogeneous kernels of each map (``dan.sim.kernels``), as a transition model."""

    def forward(self, map_: torch.Tensor) -> torch.Tensor:
        ks = [true_kernels(NavPOMDP.from_maps(m.numpy(), m.numpy(), (0, 0))) for m in map_]
        return torch.from_numpy(np.stack(ks)).float()


class TrueReward(nn.Module):
    def forward(self, map_: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        rs = [true_reward_map(NavPOMDP.from_maps(m.numpy(), m.numpy(), tuple(int(v) for v in g)))
              for m, g in zip(map_, goal)]
        return torch.from_numpy(np.stack(rs)).float()


def test_a_dan_of_the_true_models_reaches_the_goal_wherever_the_expert_does():
    world = world_for("test500", 4)
    pomdp = NavPOMDP.from_world(world)
    mdp = solve_mdp(pomdp)
    dan = build("A1")
    dan.models["transition"], dan.models["reward"] = TrueTransition(), TrueReward()
    rng = np.random.default_rng(0)
    starts = rng.choice(np.flatnonzero(pomdp.start_states), 24, replace=False)
    B = len(starts)
    ctx = EpisodeContext(map=torch.from_numpy(world.occupied)[None].expand(B, -1, -1),
                         goal=torch.tensor([world.goal] * B), init_belief=normalise_belief(torch.ones(B, 4, 19, 19)),
                         env_ids=torch.zeros(B, dtype=torch.long))
    sim = NavBatch([pomdp] * B)
    s, prev, done = starts.copy(), torch.full((B,), -1), np.zeros(B, bool)
    steps = np.zeros(B, int)
    with torch.no_grad():
        st = dan.reset(ctx)
        assert st.q.shape[0] == 1                                    # one map, one VI
        # VI* (max backup, H = 200) of the true model is the expert's exact Q.
        q = st.q[0].flatten(1).T.double().numpy()
        live = pomdp.start_states
        assert np.abs(q[live] - mdp.Q[live]).max() < 1e-3
        for _ in range(MAX_STEPS):
            v, st = dan.step(st, torch.from_numpy(s), prev)
            a = v.argmax(1).numpy()
            r = sim.step(s, a)
            s = np.where(done, s, r.state)
            steps += ~done
            done |= r.done
            prev = torch.from_numpy(a)
            if done.all():
                break
    reachable = mdp.dist[starts] >= 0
    assert np.array_equal(done, reachable)
    assert np.array_equal(steps[done], mdp.dist[starts][done])      # optimal path lengths
