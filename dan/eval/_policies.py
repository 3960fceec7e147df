"""Reference policies against the Policy protocol of dan.training (TRAINING-DESIGN.md).

PRIVATE and temporary: the protocol's dataclasses and the stay / random / expert / optimal
policies live here until ``dan/training/policy.py`` lands; then eval imports those and this
module goes (one copy only).

Step t: the robot is at s_t and observes o_t; ``step`` returns action values (B, 4) for a_t
(argmax acts). ``prev_action`` is -1 at t = 0.

The expert and optimal policies are *privileged*: they read ``ctx.episodes`` (world, true start),
which eval fills and a learned policy never reads.
- ``expert``: the dataset's clairvoyant expert (``dan.expert.expert_trajectory`` for the task's
  trajectory kind, gen's default solver config), exactly as ``danctl gen`` ran it. T and Z are
  deterministic, so its action sequence is a function of the observation history; it is traced
  once at reset and replayed, and where the robot observes bits or the state each step checks
  that the observation is the one the plan was traced under.
- ``optimal``: the fully observed MDP policy (exact value iteration on the true full map, acting
  on the true state): the "fully observed optimum" of SPEC §6, for every task.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch
from torch import Tensor

from dan.datasets.config import GenConfig
from dan.errors import DanError
from dan.expert import ExpertCache, expert_trajectory
from dan.rng import make_rng
from dan.sim import STAY, task_spec


@dataclass
class EpisodeContext:
    """What the robot is given at reset, batched (B episodes)."""

    task: str
    map: Tensor            # (B, n, n) float32: the task's map (full, or walls only for D)
    goal: Tensor           # (B, 2) long (x, y)
    belief: Tensor         # (B, 4, n, n) float32: the initial belief
    env_ids: Tensor        # (B,) long: episodes of one env share its map (dedupe per-map work)
    episode_ids: Tensor    # (B,) long: which fixed episode of its env
    episodes: tuple[Any, ...] = ()   # dan.sim.Episode per row: privileged (reference policies only)


class Policy(Protocol):
    def reset(self, ctx: EpisodeContext) -> Any: ...

    def step(self, state: Any, obs: Tensor, prev_action: Tensor) -> tuple[Tensor, Any]: ...


def _one_hot(actions: np.ndarray) -> Tensor:
    v = torch.zeros(len(actions), 4)
    v[torch.arange(len(actions)), torch.as_tensor(actions, dtype=torch.long)] = 1.0
    return v


class StayPolicy:
    """Always stay (action 3)."""

    def reset(self, ctx: EpisodeContext) -> int:
        return len(ctx.env_ids)

    def step(self, state: int, obs: Tensor, prev_action: Tensor) -> tuple[Tensor, int]:
        return _one_hot(np.full(state, STAY)), state


@dataclass
class RandomState:
    rngs: list[np.random.Generator]


class RandomPolicy:
    """Uniform random actions; episode (env, k) draws from its own generator (seed, env, k), so
    what it does does not depend on batching or workers."""

    def __init__(self, seed: int = 0):
        self.seed = seed

    def reset(self, ctx: EpisodeContext) -> RandomState:
        return RandomState([make_rng([self.seed, int(e), int(k)]) for e, k in zip(ctx.env_ids, ctx.episode_ids)])

    def step(self, state: RandomState, obs: Tensor, prev_action: Tensor) -> tuple[Tensor, RandomState]:
        return torch.as_tensor(np.stack([r.random(4) for r in state.rngs]), dtype=torch.float32), state


@dataclass
class PlanState:
    actions: list[np.ndarray]              # per row: the planned actions
    expected: list[np.ndarray | None]      # per row: the observation each step was planned under
    t: np.ndarray                          # (B,) steps taken
    info: list[dict] = field(default_factory=list)


class PlanPolicy:
    """A privileged policy traced at reset (``kind``: "expert" or "optimal")."""

    def __init__(self, kind: str, gen: GenConfig = GenConfig()):
        if kind not in ("expert", "optimal"):
            raise ValueError(kind)
        self.kind, self.gen = kind, gen

    def reset(self, ctx: EpisodeContext) -> PlanState:
        if len(ctx.episodes) != len(ctx.env_ids):
            raise DanError(f"the {self.kind} policy needs the privileged episodes in its context")
        spec = task_spec(ctx.task)
        traj_kind = "A" if self.kind == "optimal" else spec.traj_kind
        caches: dict[int, ExpertCache] = {}
        acts, expected, info = [], [], []
        for ep in ctx.episodes:
            cache = caches.setdefault(id(ep.world), ExpertCache(ep.world))
            tr = expert_trajectory(ep.world, traj_kind, ep.belief, ep.start, expert=self.gen.expert,
                                   max_steps=self.gen.max_steps, config=self.gen.solver, bounds=False, cache=cache)
            acts.append(tr.actions)
            s = tr.states[:-1]
            if spec.observation == "state":
                expected.append(s)
            elif spec.observation == "bits":
                expected.append(ep.pomdp.bits(spec.bits_variant)[s])
            else:
                expected.append(None)
            info.append({"n_unexpected": int(tr.unexpected.sum()), "discounted_return": tr.discounted_return})
        return PlanState(acts, expected, np.zeros(len(acts), np.int64), info)

    def step(self, state: PlanState, obs: Tensor, prev_action: Tensor) -> tuple[Tensor, PlanState]:
        out = np.full(len(state.actions), STAY)
        o = obs.cpu().numpy()
        for b, (plan, exp) in enumerate(zip(state.actions, state.expected)):
            t = state.t[b]
            if t < len(plan):
                if exp is not None and not np.array_equal(np.asarray(o[b]).astype(np.int64), np.asarray(exp[t]).astype(np.int64)):
                    raise RuntimeError(f"the {self.kind} plan of row {b} was traced under another observation at t={t}")
                out[b] = plan[t]
        state.t = state.t + 1
        return _one_hot(out), state


REFERENCE_POLICIES = ("expert", "optimal", "stay", "random")


def reference_policy(name: str, seed: int = 0):
    """A reference policy by name (``expert``, ``optimal``, ``stay``, ``random``)."""
    if name == "stay":
        return StayPolicy()
    if name == "random":
        return RandomPolicy(seed)
    if name in ("expert", "optimal"):
        return PlanPolicy(name)
    raise DanError(f"unknown policy {name!r}; choose one of {', '.join(REFERENCE_POLICIES)}")
