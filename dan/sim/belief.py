"""Initial beliefs: uniform over a set of states that contains the true start (SPEC §1)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dan.errors import DanError
from dan.sim.pomdp import NavPOMDP


@dataclass(frozen=True)
class BeliefConfig:
    """The all/subset mix of initial beliefs. Defaults are ours (the paper gives none)."""

    p_all: float = 0.5          # probability that the set is every valid non-goal state
    subset_min: int = 2         # subset size is uniform in [subset_min, subset_max_frac * n_start]
    subset_max_frac: float = 0.25

    def validate(self) -> None:
        if not 0.0 <= self.p_all <= 1.0:
            raise DanError(f"p_all must be in [0, 1], got {self.p_all}")
        if self.subset_min < 1:
            raise DanError(f"subset_min must be >= 1, got {self.subset_min}")
        if not 0.0 < self.subset_max_frac <= 1.0:
            raise DanError(f"subset_max_frac must be in (0, 1], got {self.subset_max_frac}")


def sample_initial_belief(rng: np.random.Generator, pomdp: NavPOMDP, config: BeliefConfig = BeliefConfig(),
                          kind: str | None = None) -> tuple[np.ndarray, int]:
    """(mask (S,) bool, true start state). ``kind`` forces "all" or "subset"; None draws it."""
    config.validate()
    candidates = np.flatnonzero(pomdp.start_states)
    if kind is None:
        kind = "all" if rng.random() < config.p_all else "subset"
    start = int(candidates[rng.integers(len(candidates))])
    mask = np.zeros(pomdp.n_states, dtype=bool)
    if kind == "all":
        mask[candidates] = True
    elif kind == "subset":
        hi = max(config.subset_min, int(config.subset_max_frac * len(candidates)))
        k = min(len(candidates), int(rng.integers(config.subset_min, hi + 1)))
        others = candidates[candidates != start]
        mask[rng.choice(others, size=k - 1, replace=False)] = True
        mask[start] = True
    else:
        raise DanError(f"unknown belief kind {kind!r}; choose all or subset")
    return mask, start
