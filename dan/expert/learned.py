"""Rows B1/C1: plan with the generic point-based solver on one world's T, Z, R (learned, or the
true ones to check the path), and execute the policy with its own Bayes filter.

The robot observes before each action, including the first (our convention, as the experts
do), while a standard POMDP acts and then observes. :func:`observe_first_model` bridges the
two as ``danctl expert export-pomdp`` does: each member of b0 gets a "pre" state that any
action moves, with reward 0, to its real state, where the first observation is made. One solve
at b0 then serves every start in it; its bounds are γ times the robot's values (the
:class:`BeliefPolicy` reports the robot's).

Learned tensors are distributions up to float error (softmax outputs): rows are renormalised;
negative, non-finite or all-zero rows are refused (``DanError``). While executing, an
observation that the model deems impossible (a learned model can be wrong) leaves the belief
at its prediction rather than failing: the robot keeps acting.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from dan.errors import DanError
from dan.expert.pointbased import PomdpSolution, solve_pomdp
from dan.expert.pomdp_io import PomdpModel
from dan.sim import GAMMA, MAX_STEPS, NavPOMDP


def _rows(x: np.ndarray, name: str) -> np.ndarray:
    x = np.asarray(x, np.float64)
    if not np.isfinite(x).all() or (x < 0).any():
        raise DanError(f"{name} must be finite and non-negative")
    sums = x.sum(-1, keepdims=True)
    if (sums <= 0).any():
        raise DanError(f"{name} has a row of zeros (no distribution)")
    return x / sums


def observe_first_model(T: np.ndarray, Z: np.ndarray, R: np.ndarray, b0: np.ndarray,
                        gamma: float = GAMMA) -> PomdpModel:
    """The act-then-observe model whose value at its start is γ x the observe-first value at b0.

    T (A, S, S) = P(s'|s,a); Z (S, O) = P(o|s) or (A, S, O) = P(o|s',a); R (S, A); b0 (S,).
    States 0..S-1 are the real ones; S.. are the pre states of b0's members, in order.
    """
    T = _rows(T, "T")
    if T.ndim != 3 or T.shape[1] != T.shape[2]:
        raise DanError(f"T must be (A, S, S), got {T.shape}")
    A, S, _ = T.shape
    Z = _rows(Z, "Z")
    if Z.ndim == 2:
        Z = np.broadcast_to(Z, (A,) + Z.shape)
    if Z.shape[:2] != (A, S):
        raise DanError(f"Z must be (S={S}, O) or (A={A}, S={S}, O), got {Z.shape}")
    R = np.asarray(R, np.float64)
    if R.shape != (S, A) or not np.isfinite(R).all():
        raise DanError(f"R must be finite, (S={S}, A={A}), got {R.shape}")
    b0 = np.asarray(b0, np.float64)
    if b0.shape != (S,) or not np.isfinite(b0).all() or (b0 < 0).any() or b0.sum() <= 0:
        raise DanError(f"b0 must be a non-negative, non-zero vector of {S} entries")
    members = np.flatnonzero(b0)
    n = len(members)
    O = Z.shape[2]
    Ta = np.zeros((A, S + n, S + n))
    Ta[:, :S, :S] = T
    Ta[:, S + np.arange(n), members] = 1.0
    Za = np.zeros((A, S + n, O))
    Za[:, :S] = Z
    Za[:, S:, 0] = 1.0                       # never entered: any fixed observation
    Ra = np.zeros((S + n, A))
    Ra[:S] = R
    ba = np.zeros(S + n)
    ba[S:] = b0[members] / b0[members].sum()
    return PomdpModel(T=Ta, Z=Za, R=Ra, gamma=gamma, b0=ba)


@dataclass
class BeliefPolicy:
    """The solver's policy with its own exact Bayes filter over ``model``'s states.

    ``reset(o0)`` takes the first observation (at the true start) of an observe-first model,
    ``reset()`` starts a standard one at b0; then alternate ``act()`` and ``update(action, obs)``. ``real`` are the model indices of the real states (the rest are pre
    states); ``belief`` is over all model states.
    """

    model: PomdpModel
    solution: PomdpSolution
    real: np.ndarray
    belief: np.ndarray | None = None
    stats: dict = field(default_factory=dict)   # from solve_world: the limit, the time used, the bounds

    @property
    def lower_bound(self) -> float:
        """The robot's value at b0 guaranteed by this policy (observe-first convention)."""
        return self.solution.lower_bound / self.model.gamma

    @property
    def upper_bound(self) -> float:
        return self.solution.upper_bound / self.model.gamma

    def reset(self, first_obs: int | None = None) -> None:
        self.belief = self.model.b0.copy()
        if first_obs is not None:
            self.update(0, first_obs)        # the pre step: every action moves pre -> real

    def act(self) -> int:
        if self.belief is None:
            raise DanError("call reset(first observation) before act()")
        idx = np.flatnonzero(self.belief)
        sol = self.solution
        return int(sol.alpha_actions[np.argmax(sol.alphas[:, idx] @ self.belief[idx])])

    def update(self, action: int, obs: int) -> None:
        idx = np.flatnonzero(self.belief)                   # beliefs are sparse: filter on the support
        prior = self.belief[idx] @ self.model.T[action][idx]
        post = prior * self.model.Z[action][:, obs]
        total = post.sum()
        # An observation the model deems impossible: keep the prediction (see the module doc).
        self.belief = post / total if total > 0 else prior / prior.sum()


def solve_world(T: np.ndarray, Z: np.ndarray, R: np.ndarray, b0: np.ndarray, time_limit: float,
                gamma: float = GAMMA, *, clock: Literal["wall", "cpu"] = "cpu", epsilon: float = 1e-3,
                spent: float = 0.0, **solver_options) -> BeliefPolicy:
    """B1/C1: solve one world's dense T (A,S,S), Z (S,O) or (A,S,O), R (S,A) from b0 within
    ``time_limit`` seconds of ``clock`` and return the policy, ready to ``reset``.

    The limit bounds the whole path: ``spent`` seconds the caller already used (converting its
    tensors), building the observe-first model and the solve itself (its setup included); the
    solver gets what is left (at least 1 ms: it then returns its blind-policy bounds).
    ``policy.stats`` records the limit and the time each part used."""
    if not time_limit > 0:
        raise DanError(f"time_limit must be positive, got {time_limit}")
    if clock not in ("wall", "cpu"):
        raise DanError(f"clock must be wall or cpu, got {clock!r}")
    tick = time.process_time if clock == "cpu" else time.perf_counter
    t0 = tick()
    model = observe_first_model(T, Z, R, b0, gamma)
    build = tick() - t0
    sol = solve_pomdp(model.T, model.Z, model.R, model.gamma, model.b0,
                      time_limit=max(time_limit - spent - build, 1e-3), epsilon=epsilon, clock=clock, **solver_options)
    used = spent + (tick() - t0)
    max_trials = solver_options.get("max_trials")
    stats = {"time_limit": float(time_limit), "max_trials": max_trials, "clock": clock, "used_s": used,
             # the budget was the trials but the time bound ended the solve: the plan depends on the machine
             "time_bound_hit": bool(max_trials is not None and sol.trials < max_trials and used >= time_limit
                                    and sol.upper_bound - sol.lower_bound > epsilon),
             "convert_s": spent + build,
             "setup_s": sol.setup["cpu_s" if clock == "cpu" else "wall_s"], "upper_init": sol.setup["upper"],
             "solve_cpu_s": sol.cpu_time, "solve_wall_s": sol.solve_time, "trials": sol.trials,
             "backups": sol.backups, "nodes": sol.nodes, "alphas": int(len(sol.alphas)),
             "lower_bound": sol.lower_bound / model.gamma, "upper_bound": sol.upper_bound / model.gamma}
    return BeliefPolicy(model=model, solution=sol, real=np.arange(np.asarray(R).shape[0]), stats=stats)


@dataclass(frozen=True)
class Rollout:
    success: bool
    steps: int
    discounted_return: float
    collisions: int


def rollout(policy: BeliefPolicy, pomdp: NavPOMDP, start: int, max_steps: int = MAX_STEPS,
            variant: Literal["all", "walls"] = "all") -> Rollout:
    """Run the policy in the true navigation POMDP from ``start``: it observes the true bits of
    ``variant`` before each action and filters with its own model (the model's state indices
    need not be the simulator's: only observations pass between them)."""
    obs = pomdp.obs(variant)
    s = int(start)
    policy.reset(int(obs[s]))
    ret, disc, coll = 0.0, 1.0, 0
    for t in range(max_steps):
        a = policy.act()
        ret += disc * float(pomdp.reward[s, a])
        coll += int(pomdp.collision[s, a])
        disc *= policy.model.gamma
        s = int(pomdp.next_state[s, a])
        if pomdp.is_goal[s]:
            return Rollout(True, t + 1, ret, coll)
        policy.update(a, int(obs[s]))
    return Rollout(False, max_steps, ret, coll)


__all__ = ["observe_first_model", "BeliefPolicy", "solve_world", "Rollout", "rollout"]
