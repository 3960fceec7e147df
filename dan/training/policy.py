"""The one policy interface (TRAINING-DESIGN.md): everything that acts — a built DAN, the expert,
always-stay, random — starts from an :class:`EpisodeContext` and steps on observations, so
evaluation (and training) drive all of them one way.

Step t: the robot is at s_t and observes o_t there; the policy updates with (a_{t-1}, o_t)
(``prev_action`` = -1 at t = 0: no prediction, correction only) and returns the action values
(B, 4) for a_t (argmax acts). Observations: the state (B,) long (Task A), bits (B, 3) — or
(B, H, 3) with one row per vision head, ``("walls", "all")`` in Task D — or the image
(B, 40, 80, 3) uint8. :meth:`Policy.rollout` runs a whole segment (obs with an extra L axis
after B, ``prev_actions`` (B, L)) and equals L calls of :meth:`Policy.step`.

All recurrent state lives in the returned state objects (dataclasses), never in the policy.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any, Protocol

import numpy as np
import torch
from torch import Tensor

from dan.errors import DanError
from dan.sim import N_ACTIONS, STAY, task_spec
from dan.worldgen import World

Observation = Tensor
PolicyState = Any


@dataclass(frozen=True)
class EpisodeContext:
    """What the robot is given at the start of B episodes (one row each)."""

    map: Tensor                          # (B, n, n) bool/float: the map of its task (full; walls only in Task D)
    goal: Tensor                         # (B, 2) long (x, y)
    init_belief: Tensor                  # (B, 4, n, n) float, each row sums to 1
    env_ids: Tensor | None = None        # (B,) long: rows with one id share map and goal (Q computed once per id)
    episode_ids: Tensor | None = None    # (B,) long: the episode number within its env (random draws key on it)
    task: str | None = None              # checked against the policy's task when given
    episodes: tuple | None = None        # privileged (the expert only): dan.sim.Episode per row (world, true start)

    @property
    def batch(self) -> int:
        return int(self.map.shape[0])

    @classmethod
    def from_batch(cls, batch: dict[str, Tensor], task: str | None = None, certain: bool = False) -> "EpisodeContext":
        """From a ``dan.datasets.loaders.TrajectorySegments`` batch (its ``map`` is the task's).
        ``certain``: the initial belief one-hot at the true start (curriculum stage 1)."""
        B, n = batch["map"].shape[0], batch["map"].shape[-1]
        mask = batch["init_belief"].reshape(B, 4, n, n)
        if certain:
            mask = torch.zeros(B, 4 * n * n).scatter_(1, batch["state"][:, :1].long(), 1.0).view(B, 4, n, n)
        return cls(map=batch["map"].bool(), goal=batch["goal"].long(), init_belief=normalise_belief(mask),
                   env_ids=batch["env"].long(), episode_ids=batch["traj"].long(), task=task)


def normalise_belief(mask: Tensor) -> Tensor:
    """A set (bool) or weights over states -> a float belief summing to 1 per row."""
    b = mask.float()
    return b / b.flatten(1).sum(1).clamp_min(1e-12).view(-1, *([1] * (b.dim() - 1)))


def observations(seg: dict[str, Tensor], task: str, kind: str | None = None) -> Tensor:
    """The observation sequence of a batch or segment for ``task``: ``kind`` "state" (B, L),
    "bits" (B, L, H, 3) float with one row per vision head of the task, or "image"
    (B, L, 40, 80, 3). Default: what the task observes (curriculum stages pick "bits")."""
    kind = kind or task_spec(task).observation
    if kind == "state":
        return seg["state"].long()
    if kind == "bits":
        return torch.stack([seg[f"bits_{h}"] for h in bit_heads(task)], -2).float()
    if kind == "image":
        if "image" not in seg:
            raise DanError(f"task {task} observes images but this batch has none")
        return seg["image"]
    raise DanError(f"unknown observation kind {kind!r}; choose state, bits or image")


def bit_heads(task: str) -> tuple[str, ...]:
    """The bit variants a task's robot reads, in vision-head order: the filter's variant first
    when it differs from the all-obstacles bits that control uses (Task D: walls, all)."""
    v = task_spec(task).bits_variant
    return ("all",) if v == "all" else (v, "all")


def shift_actions(actions: Tensor) -> Tensor:
    """(B, T) actions of whole trajectories -> (B, T) previous actions (-1 at t = 0)."""
    return torch.cat([torch.full_like(actions[:, :1], -1), actions[:, :-1]], 1).long()


class Policy(Protocol):
    def reset(self, ctx: EpisodeContext) -> PolicyState: ...

    def step(self, state: PolicyState, obs: Observation, prev_action: Tensor) -> tuple[Tensor, PolicyState]: ...

    def rollout(self, state: PolicyState, obs_seq: Observation, prev_actions: Tensor) -> tuple[Tensor, PolicyState]: ...


class Stepwise:
    """rollout as repeated step, for policies with nothing to batch over time."""

    def rollout(self, state, obs_seq: Tensor, prev_actions: Tensor):
        out = []
        for t in range(prev_actions.shape[1]):
            v, state = self.step(state, obs_seq[:, t], prev_actions[:, t])
            out.append(v)
        return torch.stack(out, 1), state


# --- trivial policies ----------------------------------------------------------------------------
@dataclass(frozen=True)
class TrivialState:
    batch: int
    t: int = 0
    keys: tuple[tuple[int, int], ...] = ()   # (env id, episode id) per row (RandomPolicy)


class StayPolicy(Stepwise):
    """Always stay: action values one-hot at STAY."""

    def reset(self, ctx: EpisodeContext) -> TrivialState:
        return TrivialState(ctx.batch)

    def step(self, state: TrivialState, obs: Tensor, prev_action: Tensor) -> tuple[Tensor, TrivialState]:
        v = torch.zeros(state.batch, N_ACTIONS)
        v[:, STAY] = 1.0
        return v, replace(state, t=state.t + 1)


class RandomPolicy(Stepwise):
    """Uniformly random actions. Row i's values at step t are a pure function of (seed, env id,
    episode id, t), so an episode's actions do not depend on which batch it runs in (rows without
    ids use their row index) and a policy state replays exactly."""

    def __init__(self, seed: int = 0):
        self.seed = int(seed)

    def reset(self, ctx: EpisodeContext) -> TrivialState:
        B = ctx.batch
        env = ctx.env_ids.tolist() if ctx.env_ids is not None else list(range(B))
        ep = ctx.episode_ids.tolist() if ctx.episode_ids is not None else [0] * B
        return TrivialState(B, 0, tuple(zip(env, ep)))

    def step(self, state: TrivialState, obs: Tensor, prev_action: Tensor) -> tuple[Tensor, TrivialState]:
        v = np.stack([np.random.default_rng([self.seed, e, k, state.t]).random(N_ACTIONS) for e, k in state.keys])
        return torch.from_numpy(v.astype(np.float32)), replace(state, t=state.t + 1)


# --- the expert ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ExpertState:
    t: int
    q: tuple[np.ndarray, ...] | None          # Task A: the MDP's Q (S, A) per row
    best: tuple[np.ndarray, ...] | None       # Task A: the expert's action per state (S,)
    plans: tuple | None                       # Tasks B-D: the expert's trajectory per row
    bits: tuple[np.ndarray, ...] | None       # Tasks B-D: the all-obstacle bits (S, 3) of each row's world


def _lift(values: np.ndarray, action: int) -> np.ndarray:
    """The expert's own action values with its action strictly on top: the expert breaks ties
    (``dan.expert.TIE_TOL``) its own way, argmax must pick the same action."""
    v = np.asarray(values, np.float64).copy()
    others = np.delete(v, action)
    if v[action] <= others.max():
        v[action] = others.max() + 1e-6 * max(1.0, abs(others.max()))
    return v


class ExpertPolicy(Stepwise):
    """The dataset's clairvoyant expert behind the policy interface.

    Task A: the exact MDP's Q at the observed state (its greedy action on top). Tasks B-D: the
    expert's episode from the context's true world, initial belief and start
    (``dan.expert.expert_trajectory``, the same configuration as ``danctl gen``), replayed step
    by step; in closed loop the simulator is deterministic, so the episode is what the expert
    does. It checks the bits it is given against its own path and refuses to continue if they
    diverge (it cannot replan a path it did not take). Needs ``ctx.episodes`` (world, belief set
    and true start of each row: ``dan.sim.Episode`` or anything with those attributes).
    """

    def __init__(self, task: str, expert: str = "pomdp", config=None):
        from dan.datasets import GenConfig
        self.task, self.kind = task, task_spec(task).traj_kind
        self.expert = expert
        self.config = config if config is not None else GenConfig().solver

    def reset(self, ctx: EpisodeContext) -> ExpertState:
        from dan.expert import ExpertCache, expert_trajectory
        if ctx.episodes is None:
            raise DanError("the expert policy is clairvoyant: its episode context needs the episodes (true worlds, starts)")
        if len(ctx.episodes) != ctx.batch:
            raise DanError(f"{len(ctx.episodes)} episodes for a batch of {ctx.batch}")
        caches: dict[int, ExpertCache] = {}
        q, best, plans, bits = [], [], [], []
        for ep in ctx.episodes:
            cache = caches.setdefault(id(ep.world), ExpertCache(ep.world))
            if self.kind == "A":
                q.append(cache.mdp.Q)
                best.append(cache.mdp.best)
                continue
            plans.append(expert_trajectory(ep.world, self.kind, np.asarray(ep.belief, bool), int(ep.start), self.expert,
                                           config=self.config, bounds=False, cache=cache))
            bits.append(cache.pomdp.bits_all)
        if self.kind == "A":
            return ExpertState(0, tuple(q), tuple(best), None, None)
        return ExpertState(0, None, None, tuple(plans), tuple(bits))

    def step(self, state: ExpertState, obs: Tensor, prev_action: Tensor) -> tuple[Tensor, ExpertState]:
        t = state.t
        if state.q is not None:
            s = obs.long().cpu().numpy()
            v = [_lift(q[si], int(b[si])) for q, b, si in zip(state.q, state.best, s)]
            return torch.tensor(np.stack(v), dtype=torch.float32), replace(state, t=t + 1)
        out = []
        for i, plan in enumerate(state.plans):
            if t >= plan.length:                       # its episode is over (goal or step limit): stay
                v = np.zeros(N_ACTIONS)
                v[STAY] = 1.0
                out.append(v)
                continue
            if obs.dtype != torch.uint8:               # bits can be checked; images cannot
                got = obs[i].reshape(-1, 3)[-1].cpu().numpy()   # the all-obstacles row
                if not np.array_equal(got > 0.5, state.bits[i][plan.states[t]] > 0):
                    raise DanError(f"row {i}, step {t}: the observation left the expert's own path")
            out.append(_lift(plan.action_values[t], int(plan.actions[t])))
        return torch.tensor(np.stack(out), dtype=torch.float32), replace(state, t=t + 1)


__all__ = ["EpisodeContext", "Policy", "StayPolicy", "RandomPolicy", "ExpertPolicy", "ExpertState", "TrivialState",
           "observations", "bit_heads", "normalise_belief", "shift_actions", "Observation", "PolicyState"]
