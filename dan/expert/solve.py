"""One environment's expert solve, and its export as a standard ``.pomdp`` file (for the CLI)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from dan.errors import DanError
from dan.expert.pomdp_io import PomdpModel, write_pomdp
from dan.expert.trajectory import Expert, ExpertCache, SolverConfig, expert_trajectory
from dan.rng import make_rng
from dan.sim import GAMMA, N_ACTIONS, N_OBS, BeliefConfig, NavPOMDP, sample_initial_belief, state_xyt
from dan.worldgen import World, split_seed, world_for

BeliefKind = Literal["full", "subset"]
_KIND_CODE = {"full": 0, "subset": 1}
_EXPERT_STREAM = 4  # sub-stream of a world's seed for the CLI's episode (ours)


def episode(split: str, index: int, belief: BeliefKind = "full", root_seed: int = 0) -> tuple[World, np.ndarray, int]:
    """The world, initial-belief mask and true start that ``danctl expert`` uses: a pure function
    of (split, index, belief kind); "full" is every free non-goal state."""
    if belief not in _KIND_CODE:
        raise DanError(f"unknown belief kind {belief!r}; choose full or subset")
    world = world_for(split, index, root_seed)
    rng = make_rng([*split_seed(split, index, root_seed), _EXPERT_STREAM, _KIND_CODE[belief]])
    mask, start = sample_initial_belief(rng, NavPOMDP.from_world(world), BeliefConfig(),
                                        "all" if belief == "full" else "subset")
    return world, mask, start


@dataclass(frozen=True)
class SolveReport:
    split: str
    index: int
    belief: str
    expert: str
    solver: str
    belief_size: int
    lower_bound: float
    upper_bound: float
    gap: float               # (upper - lower) / |lower|
    qmdp_bound: float        # the plain QMDP upper bound, for reference
    solve_time: float
    success: bool            # of the roll-out from the episode's true start
    steps: int
    discounted_return: float
    collisions: int

    def as_dict(self) -> dict:
        return asdict(self)


def solve_env(split: str, index: int, belief: BeliefKind = "full", expert: Expert = "pomdp",
              config: SolverConfig = SolverConfig()) -> SolveReport:
    """Solve the Task B/C expert at the episode's b0 and roll it out from the true start."""
    world, mask, start = episode(split, index, belief)
    cache = ExpertCache(world)
    tr = expert_trajectory(world, "BC", mask, start, expert, config=config, cache=cache)
    lb, ub = tr.lower_bound, tr.upper_bound
    return SolveReport(split=split, index=index, belief=belief, expert=expert,
                       solver=config.solver if expert == "pomdp" else "qmdp", belief_size=int(mask.sum()),
                       lower_bound=lb, upper_bound=ub, gap=(ub - lb) / max(abs(lb), 1e-12),
                       qmdp_bound=float(cache.mdp.V[mask].mean()), solve_time=tr.solve_time,
                       success=tr.success, steps=tr.length, discounted_return=tr.discounted_return,
                       collisions=int(tr.collided.sum()))


def nav_pomdp_model(pomdp: NavPOMDP, belief: np.ndarray) -> PomdpModel:
    """The navigation POMDP at initial belief ``belief`` in the standard (act, then observe) form.

    Our robot observes *before* acting, so each member of b0 gets a "pre" copy: any action moves
    it, with reward 0, to its real state, where it observes its bits. The file's value at its
    start is therefore exactly γ times our value at b0. Only valid states are kept.
    """
    members = np.flatnonzero(belief)
    valid = np.flatnonzero(pomdp.valid)
    pos = np.full(pomdp.n_states, -1)
    pos[valid] = np.arange(len(valid))
    nv, nb = len(valid), len(members)
    S = nv + nb
    T = np.zeros((N_ACTIONS, S, S))
    a_idx = np.arange(N_ACTIONS)[:, None]
    T[a_idx, np.arange(nv)[None, :], pos[pomdp.next_state[valid].T]] = 1.0
    T[a_idx, nv + np.arange(nb)[None, :], pos[members][None, :]] = 1.0
    Z = np.zeros((N_ACTIONS, S, N_OBS))
    Z[:, np.arange(nv), pomdp.obs("all")[valid]] = 1.0
    Z[:, nv:, 0] = 1.0                                   # never entered: any fixed observation
    R = np.zeros((S, N_ACTIONS))
    R[:nv] = pomdp.reward[valid]
    b0 = np.zeros(S)
    b0[nv:] = 1.0 / nb
    x, y, t = state_xyt(valid, pomdp.n)
    names = [f"x{a}y{b}{'ENWS'[c]}" for a, b, c in zip(x, y, t)]
    names += [f"pre_{names[pos[s]]}" for s in members]
    return PomdpModel(T=T, Z=Z, R=R, gamma=GAMMA, b0=b0, states=tuple(names),
                      actions=("forward", "left", "right", "stay"),
                      observations=tuple(f"o{o}" for o in range(N_OBS)))


def export_pomdp(split: str, index: int, belief: BeliefKind, out: Path) -> tuple[int, int]:
    """Write the POMDP and b0 that :func:`solve_env` uses; returns (states, belief size)."""
    world, mask, _ = episode(split, index, belief)
    model = nav_pomdp_model(NavPOMDP.from_world(world), mask)
    write_pomdp(out, model, comment=f"danctl navigation POMDP: {split} index {index}, belief {belief}\n"
                f"value at start = {GAMMA} x danctl's value at b0 (one 'pre' step observes first)")
    return model.T.shape[1], int(mask.sum())
