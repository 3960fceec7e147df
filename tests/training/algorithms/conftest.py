"""Real worlds and their exact model tensors, shared by the algorithm tests."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
import torch

from dan.expert import MDPSolution, solve_mdp
from dan.sim import NavPOMDP
from dan.sim.kernels import terminal_map, true_kernels, true_reward_map
from dan.worldgen import World, world_for

WORLDS = [("train", 0), ("train", 5), ("val", 2), ("test500", 3)]


@dataclass
class Case:
    world: World
    pomdp: NavPOMDP
    mdp: MDPSolution
    K: torch.Tensor         # (A, 4, n, n, 4, 3, 3) float64 true kernels
    R: torch.Tensor         # (A, 4, n, n)
    goal: torch.Tensor      # (4, n, n) bool
    Z: torch.Tensor         # (O, 4, n, n) float64: Z[o] = likelihood of observation o at each state


def make_case(split: str, index: int) -> Case:
    world = world_for(split, index)
    pomdp = NavPOMDP.from_world(world)
    obs = pomdp.obs("all").reshape(4, pomdp.n, pomdp.n)
    Z = torch.stack([torch.from_numpy(obs == o) for o in range(8)]).double()
    return Case(world, pomdp, solve_mdp(pomdp), torch.from_numpy(true_kernels(pomdp)),
                torch.from_numpy(true_reward_map(pomdp)), torch.from_numpy(terminal_map(pomdp)), Z)


@pytest.fixture(scope="session")
def cases() -> list[Case]:
    return [make_case(*w) for w in WORLDS]


def random_walk(pomdp: NavPOMDP, start: int, L: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """States (L+1,) and actions (L,) of a random walk through the true tables (absorbing at the goal)."""
    s, states, actions = start, [start], []
    for _ in range(L):
        a = int(rng.choice(4, p=[0.5, 0.2, 0.2, 0.1]))
        s = int(pomdp.next_state[s, a])
        actions.append(a)
        states.append(s)
    return np.asarray(states), np.asarray(actions)
