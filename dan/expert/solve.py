"""One environment's expert solve, and its export as a standard ``.pomdp`` file (for the CLI)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from dan.expert.pomdp_io import PomdpModel, write_pomdp
from dan.expert.trajectory import Expert, ExpertCache, SolverConfig, expert_trajectory
from dan.sim import ACTION_NAMES, GAMMA, N_ACTIONS, N_OBS, Episode, NavPOMDP, state_xyt
from dan.worldgen import HEADINGS


@dataclass(frozen=True)
class SolveReport:
    split: str
    index: int
    episode: str             # which episode, e.g. "test500[3] episode 0" (dan.sim.episodes)
    start: int               # its true start state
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


def solve_env(ep: Episode, expert: Expert = "pomdp", config: SolverConfig = SolverConfig()) -> SolveReport:
    """Solve the Task B/C expert at the episode's b0 and roll it out from its true start."""
    world, mask, start = ep.world, ep.belief, ep.start
    cache = ExpertCache(world)
    tr = expert_trajectory(world, "BC", mask, start, expert, config=config, cache=cache)
    lb, ub = tr.lower_bound, tr.upper_bound
    return SolveReport(split=ep.split, index=ep.index, episode=ep.name, start=start, expert=expert,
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
    names = [f"x{a}y{b}{HEADINGS[c]}" for a, b, c in zip(x, y, t)]
    names += [f"pre_{names[pos[s]]}" for s in members]
    return PomdpModel(T=T, Z=Z, R=R, gamma=GAMMA, b0=b0, states=tuple(names),
                      actions=ACTION_NAMES,
                      observations=tuple(f"o{o}" for o in range(N_OBS)))


def export_pomdp(ep: Episode, out: Path) -> tuple[int, int]:
    """Write the POMDP and b0 of episode ``ep`` (what :func:`solve_env` solves); returns (states, belief size)."""
    mask = ep.belief
    model = nav_pomdp_model(ep.pomdp, mask)
    write_pomdp(out, model, comment=f"danctl navigation POMDP: {ep.name}\n"
                f"value at start = {GAMMA} x danctl's value at b0 (one 'pre' step observes first)")
    return model.T.shape[1], int(mask.sum())
