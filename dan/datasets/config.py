"""``GenConfig``: everything that determines a dataset (plus where and how fast to build it)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from dan.errors import DanError
from dan.expert import SolverConfig
from dan.sim import MAX_STEPS, BeliefConfig
from dan.worldgen import SPLIT_SIZES, WorldConfig

EXPERTS = ("pomdp", "qmdp")


@dataclass(frozen=True)
class GenConfig:
    """`danctl gen`. Defaults reproduce the paper's dataset (10k envs x 5 trajectories)."""

    envs: int = 10000                      # train environments
    val: int | None = None                 # val environments (disjoint stream); None -> max(1, envs // 10)
    test: int = 500                        # first K of the 500 fixed test500 worlds
    traj_per_env: int = 5                  # trajectories per env (each stored for A, BC and D)
    out: Path = Path("data/dan")           # dataset directory
    workers: int | Literal["auto"] = "auto"  # worker processes; auto = core count (not part of the identity)
    expert: Literal["pomdp", "qmdp"] = "pomdp"  # expert for Tasks B/C and D (Task A: exact MDP)
    images: bool = True                    # render Task C/D images (--no-images skips them)
    seed: int = 0                          # root seed of train/val worlds and beliefs (test500 is fixed)
    shard_envs: int = 100                  # envs per shard (one worker's unit of work; ~0.7 GiB peak RSS)
    max_steps: int = MAX_STEPS             # step limit of a trajectory (the paper's 238)
    world: WorldConfig = field(default_factory=WorldConfig)  # how worlds are drawn
    belief: BeliefConfig = field(default_factory=BeliefConfig)  # all/subset mix of initial beliefs
    # How the B/C expert solves at b0: bounded search to a 1 % gap (the aim), cheaper than
    # the expert's own 0.1 % default; returns differ by < 0.1 % on average (README, performance).
    solver: SolverConfig = field(default_factory=lambda: SolverConfig(epsilon=1e-2))
    d_bounds: bool = False                 # Task D: also solve at b0 for bounds (~40 % of its time; training needs none)

    def validate(self) -> None:
        for name in ("envs", "traj_per_env", "shard_envs", "max_steps", "test"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise DanError(f"--{name.replace('_', '-')} must be a positive integer, got {v!r}")
        if self.val is not None and (not isinstance(self.val, int) or self.val < 1):
            raise DanError(f"--val must be a positive integer, got {self.val!r}")
        if self.test > SPLIT_SIZES["test500"]:
            raise DanError(f"--test must be at most {SPLIT_SIZES['test500']} (test500 has 500 worlds), got {self.test}")
        if self.expert not in EXPERTS:
            raise DanError(f"unknown expert {self.expert!r}; choose one of {', '.join(EXPERTS)}")
        if self.workers != "auto" and (not isinstance(self.workers, int) or self.workers < 1):
            raise DanError(f"--workers must be a positive integer or 'auto', got {self.workers!r}")
        if self.seed < 0:
            raise DanError(f"--seed must be non-negative, got {self.seed}")
        self.world.validate()
        self.belief.validate()
        self.solver.validate()

    # --- derived values (one place) --------------------------------------------------
    @property
    def n_val(self) -> int:
        return self.val if self.val is not None else max(1, self.envs // 10)

    def split_sizes(self) -> dict[str, int]:
        return {"train": self.envs, "val": self.n_val, "test500": self.test}

    def n_workers(self) -> int:
        return (os.cpu_count() or 1) if self.workers == "auto" else int(self.workers)

    def identity(self) -> dict:
        """The fields that determine the dataset's bytes (not where or how fast it is built)."""
        d = dataclasses.asdict(self)
        for k in ("out", "workers"):
            d.pop(k)
        d["val"] = self.n_val
        return d

    def identity_hash(self) -> str:
        return hashlib.sha256(json.dumps(self.identity(), sort_keys=True).encode()).hexdigest()[:16]

    @classmethod
    def from_identity(cls, d: dict, **overrides) -> "GenConfig":
        d = dict(d)
        d["world"] = WorldConfig(**d["world"])
        d["belief"] = BeliefConfig(**d["belief"])
        d["solver"] = SolverConfig(**d["solver"])
        d.update(overrides)
        return cls(**d)


def shard_plan(cfg: GenConfig) -> list[tuple[str, int, int, int]]:
    """(split, shard index, env start, env stop) of every shard, in a fixed order."""
    out = []
    for split, n in cfg.split_sizes().items():
        for i, start in enumerate(range(0, n, cfg.shard_envs)):
            out.append((split, i, start, min(n, start + cfg.shard_envs)))
    return out
