"""The reference rows of ``danctl eval``: expert, optimal, stay and random, as Policies (the
protocol of TRAINING-DESIGN.md: reset(ctx) -> state, step(state, obs, prev_action) -> (action
values (B, 4), state); argmax acts).

TEMPORARY: ``EpisodeContext``, ``StayPolicy`` and ``ExpertPolicy`` here mirror those of
``dan/training/policy.py``, which is not on main yet; when it lands, eval imports them from
there and these three go (one copy only).

- ``expert``: the dataset's clairvoyant expert (``dan.expert.expert_trajectory`` for the task's
  trajectory kind, gen's solver config), exactly as ``danctl gen`` ran it: T and Z are
  deterministic, so its actions are a function of the observation history; traced once at reset
  from the privileged episode and replayed, checking each bits/state observation against the plan.
- ``stay``: always stay.
- ``optimal`` (here): the fully observed MDP policy, exact value iteration on the true full map
  acting on the true state, for every task: the "fully observed optimum" of SPEC §6. It is
  privileged (reads ``ctx.episodes``); transitions are deterministic, so its path from the true
  start is traced once at reset (``dan.expert``'s Task A expert) and replayed.
- ``random`` (here): uniform random actions, episode (env, k) drawing from its own stream
  ``(seed, env, k)``, so what it does does not depend on eval's batching or workers.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import Tensor

from dan.errors import DanError
from dan.rng import make_rng
from dan.sim import MAX_STEPS, N_ACTIONS, STAY, task_spec

REFERENCE_POLICIES = ("expert", "optimal", "stay", "random")


@dataclass(frozen=True)
class EpisodeContext:
    """What the robot is given at the start of B episodes (the fields of dan.training.policy's)."""

    map: Tensor                          # (B, n, n) bool: the task's map (full; walls only in Task D)
    goal: Tensor                         # (B, 2) long (x, y)
    init_belief: Tensor                  # (B, 4, n, n) float, rows sum to 1
    env_ids: Tensor | None = None        # (B,) long
    task: str | None = None
    episodes: tuple | None = None        # privileged: dan.sim.Episode per row (reference policies only)

    @property
    def batch(self) -> int:
        return int(self.map.shape[0])


class StayPolicy:
    """Always stay."""

    def reset(self, ctx) -> int:
        return ctx.batch

    def step(self, state: int, obs: Tensor, prev_action: Tensor) -> tuple[Tensor, int]:
        return torch.nn.functional.one_hot(torch.full((state,), STAY), N_ACTIONS).float(), state


@dataclass(frozen=True)
class ExpertState:
    plans: tuple[np.ndarray, ...]              # per row: the expert's actions
    expected: tuple[np.ndarray | None, ...]    # per row: the observation each action was planned under
    t: int = 0


class ExpertPolicy:
    """The dataset's clairvoyant expert for ``task`` (privileged: reads ``ctx.episodes``)."""

    def __init__(self, task: str):
        from dan.datasets.config import GenConfig
        self.task, self.gen = task, GenConfig()

    def reset(self, ctx) -> ExpertState:
        from dan.expert import ExpertCache, expert_trajectory
        if not ctx.episodes:
            raise DanError("the expert policy is clairvoyant: its context needs the episodes (true worlds, starts)")
        spec = task_spec(self.task)
        caches: dict[int, ExpertCache] = {}
        plans, expected = [], []
        for ep in ctx.episodes:
            cache = caches.setdefault(id(ep.world), ExpertCache(ep.world))
            tr = expert_trajectory(ep.world, spec.traj_kind, ep.belief, ep.start, expert=self.gen.expert,
                                   max_steps=self.gen.max_steps, config=self.gen.solver, bounds=False, cache=cache)
            plans.append(tr.actions)
            s = tr.states[:-1]
            expected.append(s if spec.observation == "state" else
                            ep.pomdp.bits(spec.bits_variant)[s] if spec.observation == "bits" else None)
        return ExpertState(tuple(plans), tuple(expected))

    def step(self, state: ExpertState, obs: Tensor, prev_action: Tensor) -> tuple[Tensor, ExpertState]:
        o, t, out = obs.cpu().numpy(), state.t, []
        for b, (plan, exp) in enumerate(zip(state.plans, state.expected)):
            if t >= len(plan):
                out.append(STAY)
                continue
            if exp is not None and not np.array_equal(np.asarray(o[b]).astype(np.int64), np.asarray(exp[t]).astype(np.int64)):
                raise RuntimeError(f"row {b}, step {t}: the observation left the expert's own path")
            out.append(int(plan[t]))
        return torch.nn.functional.one_hot(torch.tensor(out), N_ACTIONS).float(), replace(state, t=t + 1)


def _episode_number(ep) -> int:
    return int(ep.name.rsplit(" ", 1)[-1])        # dan.sim.Episode.name: "test500[3] episode 2"


@dataclass(frozen=True)
class RandomState:
    rngs: tuple[np.random.Generator, ...]


class RandomPolicy:
    """Uniform random action values, one generator per episode (seed, env, episode)."""

    def __init__(self, seed: int = 0):
        self.seed = int(seed)

    def reset(self, ctx) -> RandomState:
        if not ctx.episodes:
            raise DanError("the random reference policy needs the episodes (env, episode) in its context")
        return RandomState(tuple(make_rng([self.seed, int(ep.index), _episode_number(ep)]) for ep in ctx.episodes))

    def step(self, state: RandomState, obs: Tensor, prev_action: Tensor) -> tuple[Tensor, RandomState]:
        return torch.as_tensor(np.stack([r.random(N_ACTIONS) for r in state.rngs]), dtype=torch.float32), state


@dataclass(frozen=True)
class PlanState:
    plans: tuple[np.ndarray, ...]     # per row: the actions of its traced path
    t: int = 0


class OptimalPolicy:
    """The fully observed MDP policy (privileged: reads the true worlds and starts)."""

    def reset(self, ctx) -> PlanState:
        from dan.expert import ExpertCache, expert_trajectory
        if not ctx.episodes:
            raise DanError("the optimal policy is fully observed: its context needs the episodes (true worlds, starts)")
        caches: dict[int, ExpertCache] = {}
        plans = []
        for ep in ctx.episodes:
            cache = caches.setdefault(id(ep.world), ExpertCache(ep.world))
            plans.append(expert_trajectory(ep.world, "A", ep.belief, ep.start, max_steps=MAX_STEPS, cache=cache).actions)
        return PlanState(tuple(plans))

    def step(self, state: PlanState, obs: Tensor, prev_action: Tensor) -> tuple[Tensor, PlanState]:
        a = [int(p[state.t]) if state.t < len(p) else STAY for p in state.plans]
        return torch.nn.functional.one_hot(torch.tensor(a), N_ACTIONS).float(), replace(state, t=state.t + 1)


def reference_policy(name: str, task: str, seed: int = 0):
    """A reference policy by name for ``task``."""
    if name == "expert":
        return ExpertPolicy(task)
    if name == "stay":
        return StayPolicy()
    if name == "optimal":
        return OptimalPolicy()
    if name == "random":
        return RandomPolicy(seed)
    raise DanError(f"unknown policy {name!r}; choose one of {', '.join(REFERENCE_POLICIES)}")
