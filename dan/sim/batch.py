"""Stepping many environments at once (numpy, vectorised), for experts and evaluation."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dan.sim.pomdp import NavPOMDP, ObsVariant, pack_bits


@dataclass(frozen=True)
class StepResult:
    state: np.ndarray      # (E,) next states
    reward: np.ndarray     # (E,) float64; 0 for environments already done
    collided: np.ndarray   # (E,) bool
    done: np.ndarray       # (E,) bool: at the goal after this step


class NavBatch:
    """Tables of E worlds stacked on a leading axis; all worlds must share the grid size."""

    def __init__(self, pomdps: Sequence[NavPOMDP]):
        if not pomdps:
            raise ValueError("NavBatch needs at least one POMDP")
        if len({p.n for p in pomdps}) != 1:
            raise ValueError("all worlds of a batch must have the same grid size")
        self.pomdps = tuple(pomdps)
        self.next_state = np.stack([p.next_state for p in pomdps])   # (E, S, A)
        self.reward = np.stack([p.reward for p in pomdps])
        self.collision = np.stack([p.collision for p in pomdps])
        self.is_goal = np.stack([p.is_goal for p in pomdps])         # (E, S)
        self.bits_all = np.stack([p.bits_all for p in pomdps])       # (E, S, 3)
        self.bits_walls = np.stack([p.bits_walls for p in pomdps])
        self._rows = np.arange(len(pomdps))

    def __len__(self) -> int:
        return len(self.pomdps)

    def step(self, states: np.ndarray, actions: np.ndarray) -> StepResult:
        """One step of every environment; an environment at its goal stays there with reward 0."""
        states, actions = np.asarray(states), np.asarray(actions)
        nxt = self.next_state[self._rows, states, actions]
        return StepResult(state=nxt, reward=self.reward[self._rows, states, actions],
                          collided=self.collision[self._rows, states, actions],
                          done=self.is_goal[self._rows, nxt])

    def bits(self, states: np.ndarray, variant: ObsVariant = "all") -> np.ndarray:
        """(E, 3) observation bits of each environment's state."""
        table = self.bits_all if variant == "all" else self.bits_walls
        return table[self._rows, np.asarray(states)]

    def obs(self, states: np.ndarray, variant: ObsVariant = "all") -> np.ndarray:
        return pack_bits(self.bits(states, variant))
